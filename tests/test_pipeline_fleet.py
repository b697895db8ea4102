"""The fleet in-process pipeline (``run_fleet_inprocess``): many logs stepped in lockstep, one
batch per frame index, give each log the verdicts ``run_inprocess`` gives it alone."""

from __future__ import annotations

import pytest

from services_helpers import LOG_001, LOG_007, tiny_overrides

#: two short windows of two real logs (the same track ids occur in both: the stages must not mix them)
T_RANGE_MS = (0, 12_000)


@pytest.fixture(scope="module")
def brt_cfg(services_brt):
    from nabrt.brt_cache.cache import ensure_cache
    from nabrt.brt_cache.lookup import BRTSet
    from nabrt.common.config import load_config

    cfg = load_config(env={}, overrides={**tiny_overrides(), "cache.dir": str(services_brt)})
    return cfg, BRTSet.open(ensure_cache(cfg, progress=False))


@pytest.fixture(scope="module")
def logs():
    from nabrt.common.logs import load_log

    return [load_log(LOG_007), load_log(LOG_001)]


def _key(v):
    """Everything of a verdict but its latency (which is measured, so differs run to run)."""
    mons = tuple(
        (m.monitor, m.value, m.breach, m.entries, m.degraded, m.reason, m.control) for m in v.monitors
    )
    return (v.run, v.log, v.ego, v.other, v.seq, v.timestamp_ms, mons, v.worker)


def _stages(cfg):
    from nabrt.services.pipeline import default_stages

    pred, nego = default_stages(cfg)
    assert pred is not None and nego is not None, "a shipped stage failed to load"
    return pred, nego


@pytest.mark.parametrize("frames_per_batch", [1, 5])
def test_fleet_equals_each_log_alone(brt_cfg, logs, frames_per_batch):
    from nabrt.services.pipeline import run_fleet_inprocess, run_inprocess

    cfg, brt = brt_cfg
    alone = []
    for lg in logs:
        pred, nego = _stages(cfg)
        alone.append(
            run_inprocess(lg, "auto", cfg, predictor=pred, negotiator=nego, brt=brt, t_range_ms=T_RANGE_MS)
        )
    pred, nego = _stages(cfg)
    fleet = run_fleet_inprocess(
        logs,
        "auto",
        cfg,
        predictor=pred,
        negotiator=nego,
        brt=brt,
        t_range_ms=T_RANGE_MS,
        frames_per_batch=frames_per_batch,
    )
    assert len(fleet) == len(logs)
    for a, f in zip(alone, fleet):
        assert len(a.verdicts) > 20
        assert [_key(v) for v in f.verdicts] == [_key(v) for v in a.verdicts]
        assert f.summary["steps"] == a.summary["steps"] and f.summary["missing"] == 0
    # the prediction monitor did use predictions (the comparison is not between two fallbacks)
    used = [v for r in fleet for v in r.verdicts if "→ full BRT" not in v.monitor("prediction").reason]
    assert used


def test_fleet_with_a_failing_stage_degrades_that_batch(brt_cfg, logs):
    from nabrt.services.pipeline import run_fleet_inprocess

    class Failing:
        def step_many(self, items):
            raise RuntimeError("boom")

    cfg, brt = brt_cfg
    res = run_fleet_inprocess(
        logs, "auto", cfg, predictor=Failing(), negotiator=None, brt=brt, t_range_ms=(0, 3000)
    )
    vs = [v for r in res for v in r.verdicts]
    assert vs and all(r.summary["missing"] == 0 for r in res)
    assert all("predictor failed: RuntimeError" in v.monitor("prediction").reason for v in vs)
    # no prediction: the negotiation monitor falls back to the full BRT too (docs/DESIGN.md §2)
    assert all(v.monitor("negotiation").entries == ("full",) for v in vs)


def test_fleet_rejects_two_logs_of_one_name(brt_cfg, logs):
    from nabrt.services.pipeline import run_fleet_inprocess

    cfg, brt = brt_cfg
    with pytest.raises(ValueError, match="same name"):
        run_fleet_inprocess([logs[0], logs[0]], "auto", cfg, brt=brt, t_range_ms=(0, 1000))
    with pytest.raises(ValueError, match="pair lists"):
        run_fleet_inprocess(logs, [[(1, 2)]], cfg, brt=brt)
    with pytest.raises(ValueError, match="frames_per_batch"):
        run_fleet_inprocess(logs, "auto", cfg, brt=brt, frames_per_batch=0)
