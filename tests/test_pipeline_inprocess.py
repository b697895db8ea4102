"""The in-process pipeline on a real log with the real (tiny) BRT cache, and the arbiter core
without Zenoh: ownership, takeover from the buffer, bad and stale input, resends."""

from __future__ import annotations

import numpy as np
import pytest

from services_helpers import LOG_007, tiny_overrides


@pytest.fixture(scope="module")
def brt_cfg(services_brt):
    from nabrt.brt_cache.cache import ensure_cache
    from nabrt.brt_cache.lookup import BRTSet
    from nabrt.common.config import load_config

    cfg = load_config(
        env={}, overrides={**tiny_overrides(), "cache.dir": str(services_brt), "service.n_shards": 16}
    )
    return cfg, BRTSet.open(ensure_cache(cfg, progress=False))


@pytest.fixture(scope="module")
def log007():
    from nabrt.common.logs import load_log

    return load_log(LOG_007)


def test_pipeline_without_stages_degrades_and_never_fakes(brt_cfg, log007):
    from nabrt.services.pipeline import run_inprocess

    cfg, brt = brt_cfg
    res = run_inprocess(log007, "auto", cfg, brt=brt)
    s = res.summary
    assert s["steps"] == len(res.verdicts) > 50 and s["missing"] == 0
    for v in res.verdicts:
        full, pred, nego = (v.monitor(m) for m in ("full", "prediction", "negotiation"))
        for m in (pred, nego):
            assert m.degraded and "predictor not running" in m.reason and m.entries == ("full",)
            assert m.breach == full.breach
    # what is safe carries a real lookup value; outside the grid only with the proof
    for v in res.verdicts:
        for m in v.monitors:
            if not m.breach:
                assert m.value > -1e8


class _Failing:
    def step(self, *a, **k):
        raise RuntimeError("boom")


def test_a_failing_stage_is_absent_for_that_frame(brt_cfg, log007):
    from nabrt.services.pipeline import run_inprocess

    cfg, brt = brt_cfg
    res = run_inprocess(log007, "auto", cfg, brt=brt, predictor=_Failing(), negotiator=_Failing())
    assert res.summary["missing"] == 0
    assert all("predictor failed: RuntimeError" in v.monitor("prediction").reason for v in res.verdicts)


def test_pipeline_with_the_real_predictor_uses_prediction_entries(brt_cfg, log007):
    pytest.importorskip("nabrt.services.predictor.logic")
    from nabrt.services.pipeline import run_inprocess
    from nabrt.services.predictor.logic import PredictionStage

    cfg, brt = brt_cfg
    res = run_inprocess(log007, "auto", cfg, brt=brt, predictor=PredictionStage.from_config(cfg))
    used = [
        v.monitor("prediction") for v in res.verdicts if "→ full BRT" not in v.monitor("prediction").reason
    ]
    assert used, "no step used a prediction"
    for m in used:
        assert all(e in brt.entries for e in m.entries)
    # with no negotiation stage the negotiation monitor is exactly the prediction-based one
    for v in res.verdicts:
        p, n = v.monitor("prediction"), v.monitor("negotiation")
        assert n.entries == p.entries and n.breach == p.breach and n.value == pytest.approx(p.value)


# -- the arbiter core, no Zenoh ----------------------------------------------------------------


class _Lookup:
    def __init__(self, brt):
        self.brt, self.calls = brt, 0

    def __call__(self, states, sets, idx):
        self.calls += 1
        return self.brt.lookup(states, sets, idx)


def _core(cfg, brt, worker="w0"):
    from nabrt.common.zenoh_runtime import Stats
    from nabrt.services.arbiter.scheduling import ArbiterCore

    out = []
    core = ArbiterCore(
        cfg,
        worker,
        _Lookup(brt),
        lambda run, shard, v: out.append(v),
        Stats(),
        stage_alive={"predictor": lambda: False, "negotiation": lambda: False},
    )
    return core, out


def _frames(log, run="r"):
    from nabrt.services.replay.logic import frames_of

    return frames_of(log, run)


def _drain(core):
    n = 0
    while True:
        k = core.step_once()
        if not k:
            return n
        n += k


def test_core_verifies_every_owned_step_once(brt_cfg, log007):
    from nabrt.common.messages import RunControl
    from nabrt.services.replay.logic import load_pairs

    cfg, brt = brt_cfg
    core, out = _core(cfg, brt)
    pairs = load_pairs(log007, "auto", cfg)
    frames = _frames(log007)
    core.on_control(
        RunControl(
            run="r",
            log=frames[0].log,
            kind="start",
            pairs=tuple(pairs),
            n_frames=len(frames),
            last_seq=len(frames) - 1,
        )
    )
    for f in frames:
        core.on_frame(f)
    _drain(core)
    keys = {(v.ego, v.other, v.seq) for v in out}
    assert len(keys) == len(out) > 50
    # a resend of an already verified frame is recomputed (its verdict may have been lost)
    before = len(out)
    core.on_frame(frames[40])
    _drain(core)
    assert len(out) > before


def test_core_takeover_recomputes_unverified_buffered_steps(brt_cfg, log007):
    from nabrt.common.messages import RunControl
    from nabrt.services.replay.logic import load_pairs

    cfg, brt = brt_cfg
    pairs = load_pairs(log007, "auto", cfg)
    frames = _frames(log007)
    ctl = RunControl(
        run="r",
        log=frames[0].log,
        kind="start",
        pairs=tuple(pairs),
        n_frames=len(frames),
        last_seq=len(frames) - 1,
    )
    a, out_a = _core(cfg, brt, "wa")
    b, out_b = _core(cfg, brt, "wb")
    for core in (a, b):
        core.on_workers(frozenset({"wa", "wb"}))
        core.on_control(ctl)
    assert a.owned.isdisjoint(b.owned) and a.owned | b.owned == set(range(16))
    half = len(frames) // 2
    for f in frames[:half]:
        a.on_frame(f)
        b.on_frame(f)
    _drain(a)
    _drain(b)
    for v in out_a:
        b.on_verdict(v)
    for v in out_b:
        a.on_verdict(v)
    # wb dies: wa takes its shards and recomputes what wb had left unverified (here: nothing of the
    # first half, since wb finished it) plus everything from now on
    b_steps = {(v.ego, v.other, v.seq) for v in out_b}
    a.on_workers(frozenset({"wa"}))
    assert a.owned == set(range(16))
    for f in frames[half:]:
        a.on_frame(f)
    _drain(a)
    got = {(v.ego, v.other, v.seq) for v in out_a} | b_steps
    from nabrt.common.identity import pair_steps_of_frame

    want = {
        (e, o, f.seq) for f in frames for e, o in pair_steps_of_frame([x.track_id for x in f.agents], pairs)
    }
    assert got == want
    # now a worker that dies before finishing: its buffered steps are redone by the survivor
    c, out_c = _core(cfg, brt, "wc")
    d, out_d = _core(cfg, brt, "wd")
    for core in (c, d):
        core.on_workers(frozenset({"wc", "wd"}))
        core.on_control(
            RunControl(
                run="r2",
                log=frames[0].log,
                kind="start",
                pairs=tuple(pairs),
                n_frames=len(frames),
                last_seq=len(frames) - 1,
            )
        )
    frames2 = _frames(log007, "r2")
    for f in frames2:
        c.on_frame(f)
        d.on_frame(f)
    _drain(c)  # wd never decides anything, then dies
    for v in out_c:
        c.on_verdict(v)
    c.on_workers(frozenset({"wc"}))
    _drain(c)
    got = {(v.ego, v.other, v.seq) for v in out_c}
    assert got == want and c.stats.get("takeover_steps") > 0


def test_core_rejects_stale_backwards_and_unknown(brt_cfg, log007):
    from nabrt.common.messages import AgentState, Frame, MessageError, NegotiationResult, RunControl

    cfg, brt = brt_cfg
    core, out = _core(cfg, brt)
    core.on_control(RunControl(run="r", log="L", kind="start", pairs=((1, 2),), n_frames=0, last_seq=-1))
    a = AgentState(
        track_id=1, x_m=0.0, y_m=0.0, psi_rad=0.0, v_mps=5.0, length_m=4, width_m=2, agent_type="car"
    )
    b = AgentState(
        track_id=2, x_m=6.0, y_m=0.0, psi_rad=0.0, v_mps=5.0, length_m=4, width_m=2, agent_type="car"
    )
    core.on_frame(Frame(run="r", log="L", seq=10, timestamp_ms=1000, agents=(a, b)))
    with pytest.raises(MessageError):
        core.on_frame(Frame(run="r", log="L", seq=11, timestamp_ms=900, agents=(a, b)))  # time backwards
    with pytest.raises(MessageError):
        core.on_negotiation(
            NegotiationResult(
                run="r",
                log="L",
                ego=5,
                other=6,
                seq=10,
                timestamp_ms=1000,
                belief_leader=0.5,
                kept=(),
                kept_mass=1.0,
                entries=("full",),
                a_intervals=np.zeros((0, 2)),
                degraded="",
            )
        )
    _drain(core)
    assert [(v.ego, v.other, v.seq) for v in out] == [(1, 2, 10)]
    assert core.stats.get("frames_time_backwards") == 1 and core.stats.get("negotiations_unknown_pair") == 1
    # frames far older than the buffer are stale
    for s in range(12, 12 + 600):
        core.on_frame(Frame(run="r", log="L", seq=s, timestamp_ms=1000 + 100 * s, agents=(a,)))
    with pytest.raises(MessageError):  # older seq than the buffer, but a later time: stale
        core.on_frame(Frame(run="r", log="L", seq=0, timestamp_ms=10**7, agents=(a, b)))
    assert core.stats.get("frames_stale") == 1
    # a resend of a frame older than the buffer, consistent in time, is verified again
    n = len(out)
    core.on_frame(Frame(run="r", log="L", seq=1, timestamp_ms=100, agents=(a, b)))
    _drain(core)
    assert len(out) == n + 1 and out[-1].seq == 1


def test_core_lookup_failure_fails_unsafe(brt_cfg):
    from nabrt.common.messages import AgentState, Frame, RunControl
    from nabrt.common.zenoh_runtime import Stats
    from nabrt.services.arbiter.scheduling import ArbiterCore

    cfg, brt = brt_cfg
    out = []

    def broken(*a):
        raise TimeoutError("no reachability worker")

    core = ArbiterCore(
        cfg,
        "w",
        broken,
        lambda r, s, v: out.append(v),
        Stats(),
        stage_alive={"predictor": lambda: False, "negotiation": lambda: False},
    )
    core.on_control(RunControl(run="r", log="L", kind="start", pairs=((1, 2),), n_frames=0, last_seq=-1))
    a = AgentState(
        track_id=1, x_m=0.0, y_m=0.0, psi_rad=0.0, v_mps=5.0, length_m=4, width_m=2, agent_type="car"
    )
    b = AgentState(
        track_id=2, x_m=60.0, y_m=0.0, psi_rad=0.0, v_mps=0.0, length_m=4, width_m=2, agent_type="car"
    )
    core.on_frame(Frame(run="r", log="L", seq=0, timestamp_ms=0, agents=(a, b)))
    _drain(core)
    assert len(out) == 1 and all(
        m.breach and m.degraded and "lookup failed" in m.reason for m in out[0].monitors
    )
