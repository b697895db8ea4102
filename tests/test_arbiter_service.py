"""The arbiter service's core without Zenoh: shard handover when the live set flaps."""

from __future__ import annotations

import time

import pytest

from services_helpers import LOG_007, tiny_overrides


@pytest.fixture(scope="module")
def brt_cfg(services_brt):
    from nabrt.brt_cache.cache import ensure_cache
    from nabrt.brt_cache.lookup import BRTSet
    from nabrt.common.config import load_config

    cfg = load_config(
        env={},
        overrides={
            **tiny_overrides(),
            "cache.dir": str(services_brt),
            "service.n_shards": 16,
            "timeouts.prediction_ms": 50,
            "timeouts.negotiation_ms": 50,
            "timeouts.lookup_ms": 100,
        },
    )
    return cfg, BRTSet.open(ensure_cache(cfg, progress=False))


def _core(cfg, brt, worker):
    from nabrt.common.zenoh_runtime import Stats
    from nabrt.services.arbiter.scheduling import ArbiterCore

    out = []
    # the stages are "alive" but silent: every step waits for its prediction deadline
    core = ArbiterCore(
        cfg,
        worker,
        lambda s, e, i: brt.lookup(s, e, i),
        lambda run, shard, v: out.append(v),
        Stats(),
        stage_alive={"predictor": lambda: True, "negotiation": lambda: True},
    )
    return core, out


def _run_of_every_pair():
    """The k729 log 007 as frames of run "r", every ordered pair of its vehicles, and the start marker."""
    from nabrt.common.logs import load_log
    from nabrt.common.messages import RunControl
    from nabrt.services.replay.logic import frames_of

    log = load_log(LOG_007)
    vehicles = [t.track_id for t in log.vehicles()]
    pairs = [(a, b) for a in vehicles for b in vehicles if a != b]
    frames = frames_of(log, "r")
    ctl = RunControl(
        run="r",
        log=frames[0].log,
        kind="start",
        pairs=tuple(pairs),
        n_frames=len(frames),
        last_seq=len(frames) - 1,
    )
    return frames, pairs, ctl


def _two_workers(frames, pairs, n_shards: int = 16) -> tuple[str, str]:
    """Two worker names that split the shards of the log's pairs (both own some of them): which
    shards a name owns depends on the ownership hash, and this short log's pairs use few shards."""
    from nabrt.common import keys

    log = frames[0].log
    active = {keys.pair_shard(log, e, o, n_shards) for e, o in pairs}
    for i in range(100):
        wa, wb = f"wa{i}", f"wb{i}"
        mine = keys.owned_shards(wa, {wa, wb}, n_shards)
        if active & mine and active - mine:
            return wa, wb
    raise AssertionError("no pair of worker names splits the log's shards")


def _drain(core, until_s: float = 0.0) -> None:
    end = time.monotonic() + until_s
    while True:
        n = core.step_once()
        if not n and time.monotonic() >= end:
            return
        if not n:
            time.sleep(0.01)


def test_shards_moving_back_keep_pending_steps_the_returning_owner_never_saw(brt_cfg):
    """wb drops off (liveliness lost), wa takes its shards and buffers frames wb never receives;
    wb comes back before wa decided them. wa must not drop those steps: no verdict from wb comes,
    so wa decides them after the handover grace."""
    from nabrt.common.identity import pair_steps_of_frame

    cfg, brt = brt_cfg
    frames, pairs, ctl = _run_of_every_pair()
    wa, wb = _two_workers(frames, pairs)
    a, out_a = _core(cfg, brt, wa)
    b, out_b = _core(cfg, brt, wb)
    for core in (a, b):
        core.on_workers(frozenset({wa, wb}))
        core.on_control(ctl)
    assert a.owned and b.owned
    half = len(frames) // 2
    for f in frames[:half]:
        a.on_frame(f)
        b.on_frame(f)
    _drain(a, 0.2)
    _drain(b, 0.2)
    for v in out_a:
        b.on_verdict(v)
    for v in out_b:
        a.on_verdict(v)
    # wb is cut off: wa owns everything and receives the second half alone
    a.on_workers(frozenset({wa}))
    for f in frames[half:]:
        a.on_frame(f)
    # wb is back before wa's pending steps of wb's shards were decided
    a.on_workers(frozenset({wa, wb}))
    assert a.stats.get("pending_handed_over") > 0
    _drain(a, a.handover_s + 0.3)
    got = {(v.ego, v.other, v.seq) for v in out_a + out_b}
    want = {
        (e, o, f.seq) for f in frames for e, o in pair_steps_of_frame([x.track_id for x in f.agents], pairs)
    }
    assert got == want
    assert a.stats.get("handover_reclaimed") > 0 and not a.handed_over


def test_a_verdict_from_the_new_owner_ends_the_watch(brt_cfg):
    cfg, brt = brt_cfg
    frames, pairs, ctl = _run_of_every_pair()
    wa, wb = _two_workers(frames, pairs)
    a, out_a = _core(cfg, brt, wa)
    b, out_b = _core(cfg, brt, wb)
    a.on_control(ctl)
    b.on_control(ctl)
    a.on_workers(frozenset({wa}))  # wa alone: owns every shard
    for f in frames:
        a.on_frame(f)
        b.on_frame(f)
    b.on_workers(frozenset({wa, wb}))
    a.on_workers(frozenset({wa, wb}))  # wb joins: its shards leave wa while pending there
    watched = set(a.handed_over)
    assert watched
    _drain(b, 0.2)
    for v in out_b:
        a.on_verdict(v)
    assert not a.handed_over
    _drain(a, a.handover_s + 0.2)
    assert a.stats.get("handover_reclaimed") == 0
    assert {(v.ego, v.other, v.seq) for v in out_a}.isdisjoint({k[2:] for k in watched})
