# nabrt stack: one Zenoh router and every service, replicated; configuration through NABRT_* env.
#
#   docker compose -f compose/docker-compose.yml up --scale arbiter=4 --scale predictor=2
#   docker compose -f compose/docker-compose.yml run --rm replay \
#       nabrt replay /data/taf-bw/recorded_trackfiles/k733_2018-05-02/vehicle_tracks_000.csv \
#       --run r1 --speed max --wait
#
# Every service is a client of the router (services never talk to each other directly): start
# order does not matter, and a router restart heals by itself. Workers of one service split the
# pairs by virtual shards (crc32, rendezvous over liveliness tokens), so `--scale` is all it takes.
# Each replica needs a distinct worker id: the default, <service>-<hostname>-<pid>, is unique per
# container. The BRT cache is built once into the shared volume (the first reachability replica
# builds it; the others wait on the cache lock) and memory-mapped by every reachability replica.
# See compose/MULTI_HOST.md for several machines (routers connected to each other), and
# compose/docker-compose.secure.yml for TLS with client certificates and access control:
#   docker compose -f compose/docker-compose.yml -f compose/docker-compose.secure.yml up

x-nabrt: &nabrt
  image: nabrt:latest
  build:
    context: ..
    dockerfile: compose/Dockerfile
  restart: unless-stopped
  environment: &env
    NABRT_ZENOH_MODE: client
    NABRT_ZENOH_CONNECT: "tcp/router:7447"
    NABRT_HOME: /var/lib/nabrt
    # the compiled BRT lookup kernel (numba) is cached here, so a restarted worker does not recompile
    NUMBA_CACHE_DIR: /var/lib/nabrt/numba
    NABRT_SERVICE_N_SHARDS: "64"
    NABRT_TIMEOUTS_PREDICTION_MS: "1000"
    NABRT_TIMEOUTS_NEGOTIATION_MS: "1000"
    NABRT_TIMEOUTS_LOOKUP_MS: "2000"
  volumes:
    - nabrt-home:/var/lib/nabrt
    - ../data:/data:ro
  depends_on: [router]

services:
  router:
    image: nabrt:latest
    build:
      context: ..
      dockerfile: compose/Dockerfile
    restart: unless-stopped
    # 0.0.0.0 inside the container is the compose network; the plain port is published on the
    # Docker host's loopback only. To reach it from other machines use TLS and access control:
    # compose/docker-compose.secure.yml and compose/MULTI_HOST.md.
    command: ["nabrt", "serve", "router", "--listen", "tcp/0.0.0.0:7447"]
    ports: ["127.0.0.1:7447:7447"]

  reachability:
    <<: *nabrt
    command: ["nabrt", "serve", "reachability"]
    deploy: {replicas: 2}

  predictor:
    <<: *nabrt
    command: ["nabrt", "serve", "predictor"]
    environment:
      <<: *env
      # map features for every log under the mounted dataset (maps/<recording>.osm beside its logs)
      NABRT_PREDICTOR_MAPS_FROM: /data/taf-bw
    deploy: {replicas: 2}

  negotiation:
    <<: *nabrt
    command: ["nabrt", "serve", "negotiation"]
    deploy: {replicas: 2}

  arbiter:
    <<: *nabrt
    command: ["nabrt", "serve", "arbiter"]
    deploy: {replicas: 2}

  verdicts:
    <<: *nabrt
    command: ["nabrt", "serve", "verdicts"]
    deploy: {replicas: 1}

  # not started by `up`: `docker compose run --rm replay nabrt replay ...` (or `nabrt verdicts ...`)
  replay:
    <<: *nabrt
    restart: "no"
    profiles: [tools]
    command: ["nabrt", "verdicts", "--help"]

volumes:
  nabrt-home: {}
