"""zenoh_runtime and Service in one process: an embedded router and client sessions."""

from __future__ import annotations

import json
import threading
import time

import numpy as np
import pytest
import zenoh
from wait_helpers import wait_queryable, wait_subscribed, wait_until

from nabrt.common import keys
from nabrt.common import messages as m
from nabrt.common import zenoh_runtime as zr
from nabrt.common.service import Service, default_worker_name

pytestmark = [pytest.mark.integration, pytest.mark.timeout(300)]  # a hang guard; the waits poll


@pytest.fixture(scope="module")
def cfg(loopback_cfg):
    return loopback_cfg(**{"service.n_shards": 32})


@pytest.fixture(scope="module")
def router(cfg):
    with zr.EmbeddedRouter(cfg) as r:
        yield r


@pytest.fixture(scope="module")
def sessions(cfg, router):
    with zr.open_session(cfg) as a, zr.open_session(cfg) as b:
        assert zr.wait_for_router(a, 5) and zr.wait_for_router(b, 5)
        yield a, b


def _eventually(pred, timeout_s: float = 60.0) -> bool:
    """Poll ``pred`` (callbacks run on Zenoh threads, after the state they report)."""
    try:
        wait_until(pred, timeout_s)
    except AssertionError:
        return False
    return True


def _cfg_json(conf: zenoh.Config, key: str):
    return json.loads(conf.get_json(key))


def test_config_from_nabrt_config(cfg):
    ep = cfg.zenoh.connect[0]
    client = zr.zenoh_config(cfg)
    assert _cfg_json(client, "mode") == "client"
    assert _cfg_json(client, "connect/endpoints") == [ep]
    assert _cfg_json(client, "connect/timeout_ms") == -1
    assert _cfg_json(client, "connect/retry")["period_init_ms"] == 50
    assert _cfg_json(client, "scouting/multicast/enabled") is False
    assert _cfg_json(client, "transport/link/tx/lease") == cfg.zenoh.lease_ms
    router = zr.zenoh_config(cfg, "router")
    assert _cfg_json(router, "listen/endpoints") == [ep]
    assert _cfg_json(router, "connect/endpoints") == []  # never connects to itself
    assert _cfg_json(zr.zenoh_config(cfg, wait_s=0.25), "connect/timeout_ms") == 250
    with pytest.raises(ValueError):
        zr.zenoh_config(cfg, "bogus")


def test_qos_presets():
    for q in (zr.QOS_STREAM, zr.QOS_OUTPUT, zr.QOS_VERDICT, zr.QOS_QUERY):
        assert q.congestion_control == zenoh.CongestionControl.BLOCK
        assert set(q.kwargs()) == {"congestion_control", "priority", "express"}
    assert zr.QOS_CONTROL is zr.QOS_STREAM


def test_unreachable_router_and_taken_port(cfg, router):
    other = cfg.replace({"zenoh.connect": [zr.free_endpoint()]})
    t0 = time.monotonic()
    with pytest.raises(zr.RouterUnreachable):
        with zr.open_session(other, wait_s=0.3):
            pass
    assert time.monotonic() - t0 < 5
    with pytest.raises(zr.RouterUnreachable, match="cannot start a router"):
        zr.EmbeddedRouter(cfg).open()


@pytest.mark.parametrize("direct", [False, True], ids=["python-thread", "zenoh-thread"])
def test_queryable_outcomes(sessions, direct):
    """Every outcome of a safe queryable, its handler on a Python thread or (``direct``) on Zenoh's."""
    a, b = sessions
    stats = zr.Stats()
    release = threading.Event()

    def handler(req: zr.Request):
        if req.parameters == "boom":
            raise RuntimeError("boom")
        if req.parameters == "missing":
            raise zr.ServiceError(m.ErrorCode.NOT_FOUND, "no such thing")
        if req.parameters == "skip":
            return None
        if req.parameters == "slow":
            release.wait(5)
            return b"late"
        if req.parameters == "json":
            return {"n": 1}
        return req.message(m.ErrorReply)  # echo an ErrorReply message

    q = zr.declare_safe_queryable(a, "t/rt/q", handler, stats, name="q", direct=direct)
    try:
        wait_queryable(b, "t/rt/q")
        msg = m.ErrorReply(code=m.ErrorCode.TIMEOUT, message="x", request="y")
        assert zr.get_one(b, "t/rt/q", msg, 2.0, expect=m.ErrorReply) == msg
        assert json.loads(zr.get_one(b, "t/rt/q?json", None, 2.0)) == {"n": 1}
        with pytest.raises(zr.RemoteError) as e:
            zr.get_one(b, "t/rt/q?boom", None, 2.0)
        assert e.value.code == m.ErrorCode.INTERNAL and "boom" in e.value.message
        with pytest.raises(zr.RemoteError) as e:
            zr.get_one(b, "t/rt/q?missing", None, 2.0)
        assert e.value.code == m.ErrorCode.NOT_FOUND
        with pytest.raises(zr.RemoteError) as e:
            zr.get_one(b, "t/rt/q", b"\x00garbage", 2.0)
        assert e.value.code == m.ErrorCode.BAD_REQUEST
        with pytest.raises(zr.NoWorker):
            zr.get_one(b, "t/rt/q?skip", None, 2.0)
        with pytest.raises(
            zr.RemoteError
        ) as e:  # an ErrorReply as a normal reply, where a Frame was expected
            zr.get_one(b, "t/rt/q", msg, 2.0, expect=m.Frame)
        assert e.value.code == m.ErrorCode.TIMEOUT
        with pytest.raises(m.MessageError, match="message must be a map|msgpack"):  # not the expected message
            zr.get_one(b, "t/rt/q?json", None, 2.0, expect=m.Frame)
        with pytest.raises(zr.NoWorker):
            zr.get_one(b, "t/rt/nobody", None, 2.0)
        t0 = time.monotonic()
        with pytest.raises(zr.QueryTimeout):
            zr.get_one(b, "t/rt/q?slow", None, 0.5)
        assert 0.4 < time.monotonic() - t0 < 3.0
        release.set()
        # finalised queries: a normal get returns as soon as the reply is in, not at the timeout
        t0 = time.monotonic()
        zr.get_one(b, "t/rt/q?json", None, 5.0)
        assert time.monotonic() - t0 < 2.5  # far below the 5 s timeout
        assert _eventually(lambda: stats.snapshot()["endpoints"]["q"]["requests"] >= 10)
        snap = stats.snapshot()
        assert snap["errors"] == 3
        assert "BAD_REQUEST" in snap["last_error"] or "INTERNAL" in snap["last_error"]
    finally:
        q.undeclare()


def test_wildcard_queryable_replies_on_the_asked_key(sessions):
    a, b = sessions
    q = zr.declare_safe_queryable(a, "t/rt/w/*", lambda req: req.key.encode())
    try:
        wait_queryable(b, "t/rt/w/abc")
        assert zr.get_one(b, "t/rt/w/abc", None, 2.0) == b"t/rt/w/abc"
        ok, errors = zr.get_all(b, "t/rt/w/*", None, 2.0)
        assert [payload for _, payload in ok] == [b"t/rt/w/*"] and errors == []
    finally:
        q.undeclare()


def test_safe_subscriber_counts_bad_messages(sessions):
    a, b = sessions
    stats = zr.Stats()
    got: list[m.Frame] = []
    sub = zr.declare_safe_subscriber(
        b, "t/rt/frames", lambda k, p: got.append(m.Frame.from_wire(p)), stats, name="frames"
    )
    try:
        wait_subscribed(a, "t/rt/frames")
        frame = m.Frame(run="r", log="l", seq=1, timestamp_ms=100, agents=())
        zr.put(a, "t/rt/frames", b"junk", zr.QOS_STREAM)
        zr.put(a, "t/rt/frames", frame, zr.QOS_STREAM)
        assert _eventually(lambda: stats.snapshot()["requests"] == 2)
        assert got == [frame]
        snap = stats.snapshot()["endpoints"]["frames"]
        assert snap["requests"] == 2 and snap["errors"] == 1 and "BAD_REQUEST" in snap["last_error"]
    finally:
        sub.undeclare()


def test_liveness_tracker(sessions):
    a, b = sessions
    changes: list[frozenset[str]] = []
    tracker = zr.LivenessTracker(b, "lt", on_change=changes.append)
    try:
        t1 = zr.declare_alive(a, "lt", "w1")
        t2 = zr.declare_alive(a, "lt", "w2")
        other = zr.declare_alive(a, "other", "w3")
        assert tracker.wait_for(lambda w: w == {"w1", "w2"}, 3)
        t1.undeclare()
        assert tracker.wait_for(lambda w: w == {"w2"}, 3)
        assert _eventually(lambda: changes and changes[-1] == frozenset({"w2"}))
        # a tracker created later sees the tokens already there (liveliness history)
        late = zr.LivenessTracker(b, "lt")
        assert late.wait_for(lambda w: w == {"w2"}, 3)
        late.close()
        t2.undeclare()
        other.undeclare()
        assert tracker.wait_for(lambda w: not w, 3)
    finally:
        tracker.close()


def test_liveness_tracker_reconciles_a_stale_view_with_the_router(sessions):
    """A subscriber's view that went stale (a ghost kept, a live token missed: seen once in CI) is
    set right by the liveliness query: the ghost after two queries that miss it, the live one at once."""
    a, b = sessions
    changes: list[frozenset[str]] = []
    tracker = zr.LivenessTracker(b, "lr", on_change=changes.append, reconcile_s=None)
    token = zr.declare_alive(a, "lr", "w1")
    try:
        assert tracker.wait_for(lambda w: w == {"w1"}, 3)
        # the router's answer (under heavy load one query answered empty once, in CI beside a soak)
        assert _eventually(lambda: zr.live_workers(b, "lr") == {"w1"}, 10)
        with tracker._lock:  # the two stale states, made by hand (the race itself is rare)
            tracker._workers = {"ghost"}
        assert tracker.reconcile()
        assert tracker.workers() == {"w1", "ghost"}  # found at once; the ghost only suspected
        assert tracker.reconcile()
        assert tracker.workers() == {"w1"}
        assert changes[-1] == frozenset({"w1"})
        token.undeclare()
        assert tracker.wait_for(lambda w: not w, 3)
        assert tracker.reconcile() and not tracker.workers()
    finally:
        tracker.close()
    with pytest.raises(ValueError, match="reconcile_s"):
        zr.LivenessTracker(b, "lr", reconcile_s=0)


def test_liveness_tracker_reconciles_by_itself(sessions):
    a, b = sessions
    tracker = zr.LivenessTracker(b, "lp", reconcile_s=0.2)
    try:
        assert tracker.wait_for(lambda w: not w, 3)
        with tracker._lock:
            tracker._workers = {"ghost"}
        assert tracker.wait_for(lambda w: not w, 5)  # two periods of the reconciling thread
    finally:
        tracker.close()


class _Counter(Service):
    def setup(self) -> None:
        self.changes: list[tuple[frozenset[str], frozenset[int]]] = []
        self.queryable("t/rt/svc/" + self.worker, lambda req: self.worker, name="whoami")

    def on_workers_changed(self, workers, owned) -> None:
        self.changes.append((workers, owned))  # AttributeError (counted) if called before setup

    def extra_stats(self):
        return {"extra": 42}


def test_service_shards_stats_and_stop(cfg, sessions):
    _, client = sessions
    s1 = _Counter(cfg, "counter", "w1").start()
    s2 = _Counter(cfg, "counter", "w2").start()
    try:
        both = {"w1", "w2"}
        assert _eventually(lambda: all(s.changes and s.changes[-1][0] == both for s in (s1, s2)))
        assert s1.live_workers() == s2.live_workers() == both
        assert s1.changes[0][0] >= {"w1"}
        assert s2.changes[-1][1] == s2.owned_shards()
        assert s1.stats.get("on_workers_changed_errors") == 0 == s2.stats.get("on_workers_changed_errors")
        o1, o2 = s1.owned_shards(), s2.owned_shards()
        assert o1 and o2 and not (o1 & o2) and (o1 | o2) == set(range(32))
        assert all(s1.owns(s) == (keys.owner(s, {"w1", "w2"}, 32) == "w1") for s in range(32))
        assert zr.get_one(client, "t/rt/svc/w2", None, 2.0) == b"w2"
        doc = json.loads(zr.get_one(client, keys.stats("counter", "w1"), None, 2.0))
        assert doc["service"] == "counter" and doc["worker"] == "w1" and doc["extra"] == 42
        assert doc["live_workers"] == ["w1", "w2"] and doc["counters"]["owned_shards"] == len(o1)
        for key in ("requests", "errors", "processing_s", "last_error", "endpoints", "uptime_s"):
            assert key in doc
        s2.stop()
        assert _eventually(lambda: s1.changes[-1][0] == {"w1"})
        assert s1.owned_shards() == set(range(32))  # w2's shards moved to w1
        with pytest.raises(zr.NoWorker):
            zr.get_one(client, keys.stats("counter", "w2"), None, 1.0)
    finally:
        s1.stop()
        s2.stop()


def test_run_forever_returns_on_request_stop(cfg, router):
    svc = _Counter(cfg, "counter", "w9")
    codes: list[int] = []
    t = threading.Thread(target=lambda: codes.append(svc.run_forever()))
    t.start()
    wait_until(lambda: svc.session is not None, what="the service's session")
    svc.request_stop()
    t.join(60)
    assert codes == [0] and svc.session is None


def test_default_worker_name_is_key_safe():
    name = default_worker_name("predictor")
    assert keys.alive("predictor", name).startswith("@nabrt/alive/predictor/predictor-")


def test_lookup_message_through_zenoh(sessions):
    """A realistic batch (4096 states) goes through a queryable and back intact."""
    a, b = sessions
    rng = np.random.default_rng(0)
    req = m.LookupRequest(
        cache_id="c1",
        states=rng.normal(size=(4096, 5)).astype(np.float32),
        entry_sets=(("full",),),
        set_index=np.zeros(4096, np.int32),
    )

    def lookup(r: zr.Request) -> m.LookupReply:
        q = r.message(m.LookupRequest)
        n = q.states.shape[0]
        return m.LookupReply(
            cache_id=q.cache_id,
            values=q.states[:, 0],
            gradients=q.states,
            in_grid=np.ones(n, bool),
            entry_used=np.zeros(n, np.int32),
        )

    q = zr.declare_safe_queryable(a, keys.lookup("c1"), lookup)
    try:
        wait_queryable(b, keys.lookup("c1"))
        rep = zr.get_one(b, keys.lookup("c1"), req, 5.0, expect=m.LookupReply)
        np.testing.assert_array_equal(rep.gradients, req.states)
    finally:
        q.undeclare()


def test_routers_join_whatever_their_start_order(cfg):
    """Multi-host shape: router 1 connects to router 2, which starts later; clients on each meet."""
    e1, e2 = zr.free_endpoint(), zr.free_endpoint()
    t0 = time.monotonic()
    with zr.EmbeddedRouter(cfg, listen=[e1], connect=[e2]):
        assert time.monotonic() - t0 < 3  # does not block on the missing router
        time.sleep(0.5)  # the scenario itself: router 1 retries its connect before router 2 exists
        with (
            zr.EmbeddedRouter(cfg, listen=[e2]),
            zr.open_session(cfg, connect=[e1]) as a,
            zr.open_session(cfg, connect=[e2]) as b,
        ):
            q = zr.declare_safe_queryable(a, "t/rt/multi", lambda req: b"across")
            try:
                deadline = time.monotonic() + 60
                answer = None
                while answer is None and time.monotonic() < deadline:
                    try:
                        answer = zr.get_one(b, "t/rt/multi", None, 1.0)
                    except zr.NoWorker:
                        time.sleep(0.1)
                assert answer == b"across"
            finally:
                q.undeclare()


def test_failing_setup_releases_everything(cfg, sessions):
    _, client = sessions

    class Broken(Service):
        def setup(self) -> None:
            self.queryable("t/rt/broken", lambda req: b"x", name="x")
            raise RuntimeError("setup failed")

    svc = Broken(cfg, "broken", "b1")
    with pytest.raises(RuntimeError, match="setup failed"):
        svc.start()
    assert svc.session is None
    with pytest.raises(zr.NoWorker):
        zr.get_one(client, "t/rt/broken", None, 1.0)
    with pytest.raises(zr.NoWorker):
        zr.get_one(client, keys.stats("broken", "b1"), None, 1.0)


def test_lookup_keys_are_disjoint_from_every_run_key():
    """A query over the runs' verdict stores (or anything under nabrt/) never reaches a lookup queryable,
    and a lookup query never reaches the verdict store."""
    from nabrt.common import keys

    lookup_any, lookup_one = zenoh.KeyExpr(keys.lookup("*")), zenoh.KeyExpr(keys.lookup("c0ffee"))
    for pattern in ("nabrt/*/verdicts/**", "nabrt/**", "nabrt/*/*/*", keys.verdict_store("r1"), "*/*/*/*"):
        ke = zenoh.KeyExpr(pattern)
        assert not ke.intersects(lookup_any) and not ke.intersects(lookup_one), pattern
    assert lookup_any.intersects(lookup_one)


class _Queued(Service):
    """Queued subscribers: handlers on the service's work thread, a batch hook after each burst."""

    def setup(self) -> None:
        self.seen: list[tuple[str, bytes, str]] = []
        self.batches = 0
        self.gate = threading.Event()
        self.subscribe("t/rtq/a", self.on_a, name="a", queued=True)
        self.subscribe("t/rtq/b", self.on_a, name="b", queued=True)

    def on_a(self, key: str, payload: bytes) -> None:
        self.gate.wait(5.0)  # a slow handler: Zenoh's threads must not wait for it
        if payload == b"bad":
            raise m.MessageError("bad input")
        self.seen.append((key, payload, threading.current_thread().name))

    def after_queued_batch(self) -> None:
        self.batches += 1


def test_queued_subscribers_keep_order_count_errors_and_batch(cfg, sessions):
    _, client = sessions
    s = _Queued(cfg, "queued", "w1").start()
    try:
        wait_subscribed(client, "t/rtq/a")
        wait_subscribed(client, "t/rtq/b")
        t0 = time.monotonic()
        for i in range(50):
            zr.put(client, "t/rtq/a" if i % 2 else "t/rtq/b", b"bad" if i == 7 else str(i).encode())
        assert _eventually(
            lambda: (
                json.loads(zr.get_one(client, keys.stats("queued", "w1"), None, 2.0)).get("queued_inputs", 0)
                >= 40
            ),
            5.0,
        )  # queued while the handler is held up
        assert time.monotonic() - t0 < 4.0
        s.gate.set()
        assert _eventually(lambda: len(s.seen) == 49)
        for key, parity in (("t/rtq/a", 1), ("t/rtq/b", 0)):  # each subscriber's samples in order
            assert [int(p) for k, p, _ in s.seen if k == key] == [
                i for i in range(50) if i % 2 == parity and i != 7
            ]
        assert {t for _, _, t in s.seen} == {"queued-work"}
        assert s.batches >= 1
        doc = json.loads(zr.get_one(client, keys.stats("queued", "w1"), None, 2.0))
        assert doc["endpoints"]["a"]["errors"] == 1 and "bad input" in doc["endpoints"]["a"]["last_error"]
        assert doc["endpoints"]["a"]["requests"] + doc["endpoints"]["b"]["requests"] == 50
    finally:
        s.stop()


class _PutRecorder:
    """A stand-in session: ``publish_frame`` only puts."""

    def __init__(self) -> None:
        self.puts: list[tuple[str, bytes]] = []

    def put(self, key: str, data: bytes, **_qos: object) -> None:
        self.puts.append((key, bytes(data)))


def test_publish_frame_puts_prebuilt_plan_batches_then_the_frame_once():
    from messages_helpers import examples

    pb = examples()["PlanBatch"]
    frame = m.Frame(run=pb.run, log=pb.log, seq=pb.seq, timestamp_ms=pb.timestamp_ms, agents=())
    rec = _PutRecorder()
    zr.publish_frame(rec, pb.run, frame, [pb], [], pb.n_shards)
    assert [k for k, _ in rec.puts] == [
        keys.batch("plan", pb.run, pb.shard, pb.log, pb.seq),
        keys.frames(pb.run, pb.log),
    ]
    assert m.decode(rec.puts[0][1]).to_wire() == pb.to_wire()  # put as it is
    assert m.Frame.from_wire(rec.puts[1][1]).seq == frame.seq
    other = m.Frame(run=pb.run, log=pb.log, seq=pb.seq + 1, timestamp_ms=pb.timestamp_ms + 1, agents=())
    with pytest.raises(ValueError, match="PlanBatch of"):
        zr.publish_frame(_PutRecorder(), pb.run, other, [pb], [], pb.n_shards)
