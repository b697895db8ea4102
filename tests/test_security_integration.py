"""A secured Zenoh fabric on loopback: TLS with client certificates between routers and clients, and
the routers' access control (common.security; issue 16). Real sessions: router A is a ``nabrt
router`` process, router B an in-process router joined to it over TLS."""

from __future__ import annotations

import json
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
import zenoh
from wait_helpers import wait_queryable, wait_subscribed, wait_until

from nabrt.common import keys
from nabrt.common import security as sec
from nabrt.common.config import Config, load_config
from nabrt.common.zenoh_runtime import (
    EmbeddedRouter,
    RouterUnreachable,
    free_endpoint,
    open_session,
    wait_for_router,
)

from zenoh_helpers import Proc

pytestmark = [pytest.mark.integration, pytest.mark.timeout(120)]

IDS = ["router-a", "router-b", "replay", "predictor-0", "arbiter-0", "verdicts-0", "reader"]
VERDICT = keys.verdict("r1", 3, "k1", 1, 2)
FRAMES = keys.frames("r1", "k1")
CONTROL = keys.control("r1")
QUIET_S = 0.4  # after an allowed message arrived, how long a denied one sent before it may still come


class Fabric:
    def __init__(self, root: Path, ep_a: str, ep_b: str) -> None:
        self.root, self.ep_a, self.ep_b = root, ep_a, ep_b

    def cfg(self, identity: str | None, ep: str, **extra: object) -> Config:
        overrides: dict[str, object] = {"zenoh.connect": [ep], "zenoh.retry_period_ms": 50, **extra}
        if identity is not None:
            overrides["zenoh.config_file"] = str(sec.write_zenoh_config(self.root, identity))
        return load_config(env={}, overrides=overrides)

    def session(self, identity: str, ep: str | None = None):
        return open_session(self.cfg(identity, ep or self.ep_a), "client", wait_s=10)


@pytest.fixture(scope="module")
def fabric(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Fabric]:
    root = tmp_path_factory.mktemp("sec")
    sec.init_state(root, IDS)
    ep_a, ep_b = sec.tls_endpoint(free_endpoint()), sec.tls_endpoint(free_endpoint())
    fab = Fabric(root, ep_a, ep_b)
    router_a = Proc(
        [
            sys.executable,
            "-m",
            "nabrt",
            "--log-level",
            "WARNING",
            "router",
            "-c",
            str(sec.write_zenoh_config(root, "router-a")),
            "--listen",
            ep_a,
        ]
    )
    try:
        router_a.expect("nabrt router: listening on", 60)
        b_cfg = fab.cfg("router-b", ep_a, **{"zenoh.listen": [ep_b]})
        with EmbeddedRouter(b_cfg, listen=[ep_b], connect=[ep_a]) as router_b:
            assert router_b.session is not None
            wait_until(
                lambda: list(router_b.session.info.routers_zid()), 30, "router B joined router A over TLS"
            )
            sec.init_state(root, ["arbiter-late"])  # signed by the CA after the routers started
            yield fab
    finally:
        router_a.stop()


def _collect(session: zenoh.Session, key: str) -> tuple[list[tuple[str, bytes]], zenoh.Subscriber]:
    got: list[tuple[str, bytes]] = []
    sub = session.declare_subscriber(key, lambda s: got.append((str(s.key_expr), s.payload.to_bytes())))
    return got, sub


def test_pubsub_crosses_two_routers_joined_over_mtls(fabric: Fabric) -> None:
    with fabric.session("verdicts-0", fabric.ep_b) as store, fabric.session("arbiter-0", fabric.ep_a) as arb:
        got, sub = _collect(store, keys.all_runs("verdict"))
        wait_subscribed(arb, VERDICT)
        arb.put(VERDICT, b"from-a")
        wait_until(lambda: got, 10, "the verdict crossing router A -> router B")
        assert got == [(VERDICT, b"from-a")]
        sub.undeclare()


@pytest.mark.parametrize("who", ["no-tls", "ca-only", "foreign-ca"])
def test_a_client_without_a_valid_certificate_cannot_open_a_session(
    fabric: Fabric, tmp_path: Path, who: str
) -> None:
    if who == "no-tls":
        cfg = fabric.cfg(None, fabric.ep_a)
    else:
        path = tmp_path / f"{who}.json5"
        tls: dict[str, object] = {"root_ca_certificate": str(fabric.root / "ca.pem")}
        if who == "foreign-ca":  # a well-formed certificate named like an arbiter, from another CA
            other = sec.init_state(tmp_path / "other", ["arbiter-0"])
            tls |= {
                "connect_certificate": str(other.identity("arbiter-0").cert),
                "connect_private_key": str(other.identity("arbiter-0").key),
                "enable_mtls": True,
            }
        path.write_text(json.dumps({"transport": {"link": {"tls": tls}}}))
        cfg = load_config(env={}, overrides={"zenoh.connect": [fabric.ep_a], "zenoh.config_file": str(path)})
    t0 = time.monotonic()
    with pytest.raises(RouterUnreachable), open_session(cfg, "client", wait_s=1.0):
        pass
    assert time.monotonic() - t0 < 10
    # the same endpoint with a certificate of the CA opens at once
    with fabric.session("reader") as ok:
        assert wait_for_router(ok, 5)


@pytest.mark.parametrize("forger", ["predictor-0", "reader", "replay", "arbiter-late"])
def test_only_arbiters_get_a_verdict_to_a_subscriber(fabric: Fabric, forger: str) -> None:
    with (
        fabric.session("verdicts-0", fabric.ep_b) as store,
        fabric.session(forger) as bad,
        fabric.session("arbiter-0") as arb,
    ):
        got, sub = _collect(store, keys.all_runs("verdict"))
        wait_subscribed(arb, VERDICT)
        bad.put(VERDICT, b"forged-safe")
        arb.put(VERDICT, b"honest")
        wait_until(lambda: (VERDICT, b"honest") in got, 10, "the arbiter's verdict")
        time.sleep(QUIET_S)
        bad.put(VERDICT, b"forged-after")
        arb.put(keys.verdict("r1", 3, "k1", 1, 4), b"honest-2")
        wait_until(lambda: len(got) >= 2, 10, "the arbiter's second verdict")
        time.sleep(QUIET_S)
        assert [p for _, p in got] == [b"honest", b"honest-2"]
        sub.undeclare()


def test_a_reader_queries_the_store_and_reads_verdicts_but_cannot_publish_frames_or_markers(
    fabric: Fabric,
) -> None:
    with (
        fabric.session("verdicts-0", fabric.ep_b) as store,
        fabric.session("reader") as reader,
        fabric.session("replay") as replay,
        fabric.session("predictor-0", fabric.ep_b) as pred,
        fabric.session("arbiter-0") as arb,
    ):

        def answer(query: zenoh.Query) -> None:
            with query:
                query.reply(query.key_expr, b"summary of " + str(query.key_expr).encode())

        queryable = store.declare_queryable(keys.all_runs("verdicts"), answer)
        summary = keys.verdict_store_key("r1", "summary")
        wait_queryable(reader, summary)
        replies = [r.ok.payload.to_bytes() for r in reader.get(summary, timeout=5) if r.ok is not None]
        assert replies == [b"summary of " + summary.encode()]
        # reading verdicts as they come
        verdicts, vsub = _collect(reader, keys.verdict_all("r1"))
        wait_subscribed(arb, VERDICT)
        arb.put(VERDICT, b"v")
        wait_until(lambda: verdicts, 10, "a verdict at the reader")
        # frames and run markers: the replay's reach the predictor, the reader's do not
        frames, fsub = _collect(pred, keys.all_runs("frames"))
        control, csub = _collect(pred, keys.all_runs("control"))
        wait_subscribed(replay, FRAMES)
        wait_subscribed(replay, CONTROL)
        reader.put(FRAMES, b"forged-frame")
        reader.put(CONTROL, b"forged-end")
        replay.put(FRAMES, b"frame")
        replay.put(CONTROL, b"start")
        wait_until(lambda: frames and control, 10, "the replay's frame and marker")
        time.sleep(QUIET_S)
        assert frames == [(FRAMES, b"frame")] and control == [(CONTROL, b"start")]
        # nor may a reader subscribe to frames, or serve the store's key
        peek, psub = _collect(reader, keys.all_runs("frames"))

        def fake_answer(query: zenoh.Query) -> None:
            with query:
                query.reply(query.key_expr, b"fake")

        fake = reader.declare_queryable(keys.verdict_store("r2"), fake_answer)
        time.sleep(QUIET_S)
        replay.put(FRAMES, b"frame-2")
        wait_until(lambda: len(frames) == 2, 10, "the second frame")
        time.sleep(QUIET_S)
        assert peek == []
        wait_until(
            lambda: [r for r in replay.get(summary, timeout=5) if r.ok is not None],
            10,
            "the store answering the replay",
        )  # the replay may query the store
        r2 = [
            r.ok.payload.to_bytes()
            for r in replay.get(
                keys.verdict_store_key("r2", "summary"), timeout=2, target=zenoh.QueryTarget.ALL
            )
            if r.ok is not None
        ]
        assert r2 == [b"summary of nabrt/r2/verdicts/summary"]  # the store's answer, not the reader's
        for s in (queryable, vsub, fsub, csub, psub, fake):
            s.undeclare()
