# Secured variant of docker-compose.yml: TLS with client certificates (mTLS) and zenoh access control.
#
#   docker compose -f compose/docker-compose.yml -f compose/docker-compose.secure.yml up --scale arbiter=4
#   docker compose -f compose/docker-compose.yml -f compose/docker-compose.secure.yml run --rm replay \
#       nabrt replay /data/taf-bw/.../vehicle_tracks_000.csv --run r1 --speed max --wait
#
# A one-shot `pki` service creates the CA and one certificate per role in the shared volume
# (`nabrt security init`, idempotent: a restart keeps them) and one zenoh config file per identity;
# each service gets its file through NABRT_ZENOH_CONFIG_FILE and connects over TLS. The router
# requires a client certificate of that CA and lets each role publish only its own keys (only
# arbiters verdicts, only the replay frames and run markers; `reader` may only query and subscribe
# to verdicts). All replicas of a service share its identity. See compose/MULTI_HOST.md.
# The port is published on the Docker host's loopback; publish "7447:7447" to let other hosts' routers
# join (their certificates must come from this CA: copy ca.pem and their identities, never ca.key).
#
# Not run on the build machine (no Docker engine there); the same configuration is tested with plain
# processes in tests/test_security_integration.py.

x-secure-env: &secure-env
  NABRT_ZENOH_CONNECT: "tls/router:7447"

services:
  pki:
    image: nabrt:latest
    restart: "no"
    command: ["nabrt", "security", "init", "--state-dir", "/var/lib/nabrt/pki", "--host", "router",
              "--identities", "router", "replay", "predictor", "negotiation", "arbiter", "reachability",
              "verdicts", "reader"]
    volumes:
      - nabrt-home:/var/lib/nabrt

  router:
    command: ["nabrt", "serve", "router", "-c", "/var/lib/nabrt/pki/zenoh/router.json5",
              "--listen", "tls/0.0.0.0:7447"]
    volumes:
      - nabrt-home:/var/lib/nabrt
    depends_on:
      pki: {condition: service_completed_successfully}

  reachability:
    environment:
      <<: *secure-env
      NABRT_ZENOH_CONFIG_FILE: /var/lib/nabrt/pki/zenoh/reachability.json5

  predictor:
    environment:
      <<: *secure-env
      NABRT_ZENOH_CONFIG_FILE: /var/lib/nabrt/pki/zenoh/predictor.json5

  negotiation:
    environment:
      <<: *secure-env
      NABRT_ZENOH_CONFIG_FILE: /var/lib/nabrt/pki/zenoh/negotiation.json5

  arbiter:
    environment:
      <<: *secure-env
      NABRT_ZENOH_CONFIG_FILE: /var/lib/nabrt/pki/zenoh/arbiter.json5

  verdicts:
    environment:
      <<: *secure-env
      NABRT_ZENOH_CONFIG_FILE: /var/lib/nabrt/pki/zenoh/verdicts.json5

  # `nabrt replay` runs as the replay identity; for queries only, run `nabrt verdicts ...` with
  # -e NABRT_ZENOH_CONFIG_FILE=/var/lib/nabrt/pki/zenoh/reader.json5
  replay:
    environment:
      <<: *secure-env
      NABRT_ZENOH_CONFIG_FILE: /var/lib/nabrt/pki/zenoh/replay.json5
