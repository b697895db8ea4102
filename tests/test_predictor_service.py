"""The predictor service: plan batches of owned shards only, the same predictions as the stage fed every
frame, bad input counted, real Zenoh."""

from __future__ import annotations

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


def _control(frames, pairs, kind="start") -> RunControl:
    return RunControl(
        run="r1",
        log=frames[0].log,
        kind=kind,
        pairs=tuple(pairs),
        n_frames=len(frames),
        last_seq=len(frames) - 1,
    )


def _batches(cfg, frames, pairs, n_shards, history_ms=None):
    """Per frame, the replay's plan batches (services/replay/history.py; no plans: the predictor
    reads none)."""
    from nabrt.common.identity import pair_steps_of_frame
    from nabrt.services.replay.history import TrackWindows, history_ms_for, plan_batches

    w = TrackWindows(frames)
    h = history_ms_for(cfg) if history_ms is None else history_ms
    return [
        plan_batches(f, [], pair_steps_of_frame((a.track_id for a in f.agents), pairs), n_shards, w, h)
        for f in frames
    ]


def test_core_predicts_owned_others_only(pred):
    cfg = load_config(overrides={"service.n_shards": 8})
    out = []
    frames = _frames()
    ids = sorted({a.track_id for f in frames for a in f.agents if a.agent_type == "car"})
    ego, other = ids[-1], ids[0]
    shard = keys.ego_shard(frames[0].log, ego, 8)  # a pair lives in its ego's shard
    stats = _Stats()
    core = PredictorCore(cfg, pred, lambda s: s == shard, lambda k, m: out.append((k, m)), stats)
    per_frame = _batches(cfg, frames, [(ego, other)], 8)
    for bs in per_frame:
        for b in bs:
            core.on_plan_batch(b)
    assert out, "no prediction published"
    both = [f.seq for f in frames if {ego, other} <= {a.track_id for a in f.agents}]
    assert [m.seq for _, m in out] == both  # one batch per frame with the pair present, in order
    for k, m in out:
        assert isinstance(m, PredictionBatch) and m.shard == shard and m.n_shards == 8
        assert [p.track_id for p in m.predictions] == [other]
        assert k == keys.batch("pred", "r1", shard, m.log, m.seq)
        assert PredictionBatch.from_wire(m.to_wire()) == m
    # a resent batch republishes its predictions, computes nothing new
    n_before = len(out)
    last = next(b for bs in per_frame for b in bs if b.seq == out[-1][1].seq)
    assert core.on_plan_batch(last) == 0 and len(out) == n_before + 1 and out[-1] == out[n_before - 1]
    assert stats.c["republished"] == 1
    # a shard not owned (a batch queued before its shard moved) is dropped, counted
    out.clear()
    core.owns = lambda s: False
    assert core.on_plan_batch(per_frame[0][0]) == 0 and not out
    assert stats.c["batches_not_owned"] == 1
    # the end marker forgets the log
    core.on_control(_control(frames, [(ego, other)], kind="end"))
    assert len(core.buffer) == 0 and not core.fed and not core.preds


def test_core_matches_the_stage_fed_every_frame_and_predicts_a_shared_track_once(pred):
    """Fed only plan batches (two workers splitting the shards, bursts of several frames), the core
    predicts exactly what the pipeline's stage fed every frame predicts; a track that two shards of
    one worker want at one frame is predicted once."""
    from nabrt.common.identity import pair_steps_of_frame
    from nabrt.services.predictor.logic import PredictionStage

    cfg = load_config(overrides={"service.n_shards": 4})
    frames = _frames(15)
    ids = sorted({a.track_id for f in frames for a in f.agents if a.agent_type == "car"})
    pairs = [(a, b) for a in ids for b in ids if a != b]
    ref = {}
    stage = PredictionStage(pred, None, run="r1")
    for f in frames:
        present = pair_steps_of_frame((a.track_id for a in f.agents), pairs)
        for t, m in stage.step(f, sorted({o for _, o in present})).items():
            ref[(f.seq, t)] = m
    per_frame = _batches(cfg, frames, pairs, 4)
    assert any(len(bs) > 1 for bs in per_frame)  # several shards share the others of a frame
    got: dict = {}
    for half in (0, 1):
        stats = _Stats()
        core = PredictorCore(
            cfg,
            pred,
            lambda s, h=half: s % 2 == h,
            lambda k, b: got.update({(b.seq, p.track_id): p for p in b.predictions}),
            stats,
            defer=True,
        )
        for i, bs in enumerate(per_frame):
            for b in bs:
                core.on_plan_batch(b)
            if i % 4 == 3:
                core.flush()  # a burst of 4 frames: one stage call
        core.flush()
        owned = [b for bs in per_frame for b in bs if b.shard % 2 == half]
        wanted = {(b.seq, o) for b in owned for _, o in b.pairs}
        assert stats.c["predictions"] == len(wanted)  # each (frame, track) once per worker
        assert stats.c["prediction_batches"] == len(owned)
    assert set(got) == set(ref)
    assert all(got[k] == ref[k] for k in ref)  # bit-identical predictions
    # nothing to recompute on a takeover: the batches carry the histories
    assert core.on_gained(frozenset(range(4))) == 0


def test_a_batch_without_history_gives_a_degraded_prediction(pred):
    cfg = load_config(overrides={"service.n_shards": 1})
    out = []
    stats = _Stats()
    core = PredictorCore(cfg, pred, lambda s: True, lambda k, m: out.append(m), stats)
    frames = _frames(12)
    ids = sorted({a.track_id for f in frames for a in f.agents if a.agent_type == "car"})
    # one batch late in the window, carrying no history (history_ms 0): one sample only
    (b,) = _batches(cfg, frames, [(ids[0], ids[1])], 1, history_ms=0)[-1]
    core.on_plan_batch(b)
    last = out[-1].predictions[0]
    assert last.track_id == ids[1] and last.degraded and last.a_bound_mps2 == tuple(cfg.limits.a_h_mps2)
    assert stats.c["batches_short_history"] == 1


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
            for bs in _batches(cfg, frames, [(ids[0], ids[1])], 8):
                for b in bs:
                    wait_subscribed(client, keys.batch("plan", "r1", b.shard, b.log, b.seq))
                    zr.put(client, keys.batch("plan", "r1", b.shard, b.log, b.seq), b, zr.QOS_OUTPUT)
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
            for bs in _batches(cfg, frames, pairs, 4):
                for b in bs:
                    zr.put(client, keys.batch("plan", "r1", b.shard, b.log, b.seq), b, zr.QOS_OUTPUT)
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
