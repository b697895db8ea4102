"""The predictor service: owned shards only, pair filter, bad input counted, takeover, real Zenoh."""

from __future__ import annotations

import dataclasses
import threading
import time

import numpy as np
import pytest
from wait_helpers import wait_subscribed, wait_until

from nabrt.common import keys
from nabrt.common.config import load_config
from nabrt.common.logs import load_log
from nabrt.common.messages import Prediction, PredictionBatch, RunControl
from nabrt.services.predictor.logic import Predictor
from nabrt.services.predictor.service import PredictorCore

from predictor_helpers import K733


class _Stats:
    def __init__(self):
        self.c = {}

    def incr(self, k, n=1):
        self.c[k] = self.c.get(k, 0) + n


@pytest.fixture(scope="module")
def pred():
    return Predictor.load(None, load_config())


_FRAMES: list = []


def _frames(n=15):
    """n consecutive frames of k733 with several cars (loaded once)."""
    from nabrt.services.replay.logic import frames_of

    if not _FRAMES:
        _FRAMES.extend(frames_of(load_log(K733), "r1", t_range_ms=(20000, 21400)))
    return _FRAMES[:n]


def _control(frames, pairs) -> RunControl:
    return RunControl(
        run="r1",
        log=frames[0].log,
        kind="start",
        pairs=tuple(pairs),
        n_frames=len(frames),
        last_seq=len(frames) - 1,
    )


def test_core_predicts_owned_others_only(pred):
    cfg = load_config(overrides={"service.n_shards": 8})
    out = []
    frames = _frames()
    ids = sorted({a.track_id for f in frames for a in f.agents if a.agent_type == "car"})
    ego, other = ids[-1], ids[0]
    shard = keys.ego_shard(frames[0].log, ego, 8)  # a pair lives in its ego's shard
    core = PredictorCore(cfg, pred, lambda s: s == shard, lambda k, m: out.append((k, m)), _Stats())
    core.on_control(_control(frames, [(ego, other)]))
    for f in frames:
        core.on_frame(f)
    assert out, "no prediction published"
    both = [f.seq for f in frames if {ego, other} <= {a.track_id for a in f.agents}]
    assert [m.seq for _, m in out] == both  # one batch per frame with the pair present, in order
    for k, m in out:
        assert isinstance(m, PredictionBatch) and m.shard == shard and m.n_shards == 8
        assert [p.track_id for p in m.predictions] == [other]
        assert k == keys.batch("pred", "r1", shard, m.log, m.seq)
        assert PredictionBatch.from_wire(m.to_wire()) == m
    # a resent frame republishes its batch, computes nothing new
    n_before = len(out)
    resent = next(f for f in frames if f.seq == out[-1][1].seq)
    assert core.on_frame(resent) == 0 and len(out) == n_before + 1 and out[-1] == out[n_before - 1]
    # nothing owned → nothing published; the history is still buffered for a takeover
    out.clear()
    core.owns = lambda s: False
    core.on_frame(
        dataclasses.replace(frames[-1], seq=frames[-1].seq + 1000, timestamp_ms=frames[-1].timestamp_ms + 100)
    )
    assert not out


def test_core_counts_time_backwards_and_takes_over(pred):
    cfg = load_config(overrides={"service.n_shards": 4, "timeouts.prediction_ms": 5000})
    out = []
    stats = _Stats()
    core = PredictorCore(cfg, pred, lambda s: False, lambda k, m: out.append(m), stats)
    frames = _frames(12)
    ids = sorted({a.track_id for f in frames for a in f.agents if a.agent_type == "car"})
    core.on_control(_control(frames, [(a, b) for a in ids for b in ids if a != b]))
    for f in frames:
        core.on_frame(f)
    # a new seq with an old time: every sample is rejected, counted
    core.on_frame(dataclasses.replace(frames[3], seq=10_000))
    assert stats.c.get("samples_time_backwards", 0) >= len(frames[3].agents)
    assert not out
    n = core.on_gained(frozenset(range(4)))
    assert n > 0 and out
    assert stats.c["takeover_predictions"] == n
    # nothing predicted twice for the same (shard, seq)
    assert core.on_gained(frozenset(range(4))) == 0


def test_bad_frame_values_give_degraded_prediction(pred):
    cfg = load_config(overrides={"service.n_shards": 1})
    out = []
    core = PredictorCore(cfg, pred, lambda s: True, lambda k, m: out.append(m), _Stats())
    from types import SimpleNamespace as NS

    core.on_control(RunControl(run="r", log="L", kind="start", pairs=((8, 7),), n_frames=11, last_seq=10))
    # the wire rejects NaN already; the core must survive it anyway (duck-typed frames in-process)
    for seq in range(11):
        x = float("nan") if seq == 5 else seq * 0.8
        core.on_frame(
            NS(
                run="r",
                log="L",
                seq=seq,
                timestamp_ms=seq * 100,
                agents=(
                    NS(track_id=7, x_m=x, y_m=0.0, psi_rad=0.0, v_mps=8.0, agent_type="car"),
                    NS(track_id=8, x_m=seq * 0.8, y_m=5.0, psi_rad=0.0, v_mps=8.0, agent_type="car"),
                ),
            )
        )
    last = out[-1].predictions[0]
    assert last.track_id == 7 and last.degraded and last.a_bound_mps2 == tuple(cfg.limits.a_h_mps2)


@pytest.mark.integration
def test_service_over_real_zenoh(pred):
    from nabrt.common import zenoh_runtime as zr
    from nabrt.services.predictor.service import create_service

    ep = zr.free_endpoint()
    cfg = load_config(
        overrides={
            "zenoh.connect": [ep],
            "zenoh.listen": [ep],
            "zenoh.retry_period_ms": 50,
            "service.n_shards": 8,
        }
    )
    frames = _frames(15)
    got: list[Prediction] = []
    lock = threading.Lock()
    with zr.EmbeddedRouter(cfg), zr.open_session(cfg) as client:
        assert zr.wait_for_router(client, 5)

        def on_pred(sample):
            with lock:
                got.extend(PredictionBatch.from_wire(sample.payload.to_bytes()).predictions)

        sub = client.declare_subscriber(keys.pred_all("r1"), on_pred)
        svc = create_service(cfg, "p1", predictor=pred)
        with svc:
            live = zr.LivenessTracker(client, "predictor")
            assert live.wait_for(lambda w: "p1" in w, 60)
            ids = sorted({a.track_id for f in frames for a in f.agents if a.agent_type == "car"})
            zr.put(
                client,
                keys.control("r1"),
                RunControl(
                    run="r1",
                    log=frames[0].log,
                    kind="start",
                    pairs=((ids[0], ids[1]),),
                    n_frames=15,
                    last_seq=14,
                ),
                zr.QOS_STREAM,
            )
            wait_until(lambda: ("r1", frames[0].log) in svc.core.egos, what="the run's pairs at the service")
            for f in frames:
                zr.publish_frame(client, "r1", f, [], [(ids[0], ids[1])], 8)
            want = sum(1 for f in frames if {ids[0], ids[1]} <= {a.track_id for a in f.agents})

            def arrived() -> bool:
                with lock:
                    return len(got) >= want

            wait_until(arrived, what=f"{want} predictions")
            stats = svc.stats_reply()
            live.close()
        sub.undeclare()
    assert want > 0 and len(got) == want
    assert {m.track_id for m in got} == {ids[1]}
    assert stats["model_version"] == pred.model_version
    assert np.all(np.isfinite(got[-1].path_xy))


@pytest.mark.integration
def test_nabrt_serve_predictor_process():
    """`nabrt serve predictor` as a real process behind a real router: frames in, predictions out,
    SIGTERM → exit code 0."""
    import signal
    import sys

    from nabrt.common import zenoh_runtime as zr

    from zenoh_helpers import Proc, start_router

    ep = zr.free_endpoint()
    cfg = load_config(
        env={}, overrides={"zenoh.connect": [ep], "zenoh.retry_period_ms": 50, "service.n_shards": 4}
    )
    frames = _frames(12)
    router = start_router(ep)
    worker = None
    got: list[Prediction] = []
    try:
        worker = Proc(
            [
                sys.executable,
                "-m",
                "nabrt",
                "serve",
                "predictor",
                "--worker",
                "pw1",
                "--connect",
                ep,
                "--cfg",
                "service.n_shards=4",
                "--cfg",
                "zenoh.retry_period_ms=50",
            ],
            env={"NABRT_CONFIG": ""},
        )
        with zr.open_session(cfg) as client:
            assert zr.wait_for_router(client, 10)
            sub = client.declare_subscriber(
                keys.pred_all("r1"),
                lambda s: got.extend(PredictionBatch.from_wire(s.payload.to_bytes()).predictions),
            )
            live = zr.LivenessTracker(client, "predictor")
            assert live.wait_for(lambda w: "pw1" in w, 300), worker.history[-20:]
            cars = sorted({a.track_id for f in frames for a in f.agents if a.agent_type == "car"})
            pairs = [(a, b) for a in cars for b in cars if a != b]
            wait_subscribed(client, keys.control("r1"))
            zr.put(client, keys.control("r1"), _control(frames, pairs), zr.QOS_STREAM)
            time.sleep(0.5)  # the control marker goes first (the replay's order)
            for f in frames:
                zr.publish_frame(client, "r1", f, [], pairs, 4)
            # per frame and shard, the distinct others of its present pairs (one batch per shard)
            want = 0
            for f in frames:
                ids = {a.track_id for a in f.agents}
                per: dict[int, set[int]] = {}
                for e, o in pairs:
                    if {e, o} <= ids:
                        per.setdefault(keys.ego_shard(f.log, e, 4), set()).add(o)
                want += sum(len(v) for v in per.values())
            wait_until(lambda: len(got) >= want, what=f"{want} predictions from the process")
            live.close()
            sub.undeclare()
        assert len(got) == want, (len(got), want, worker.history[-20:])
        worker.signal(signal.SIGTERM)
        assert worker.wait(60) == 0
    finally:
        if worker is not None:
            worker.stop()
        router.stop()
