"""Conditional conformal margins (issue 18): calibrated per condition, monotone in horizon, fail-safe.

The predictor-level cases use a constant-velocity stand-in for the network (a real computation on the
history, no weights file), so they test the bound decisions and not the model."""

from __future__ import annotations

import math
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from nabrt.common.config import load_config
from nabrt.services.predictor.calibration import CalibrationSet
from nabrt.services.predictor.features import history_from_states
from nabrt.services.predictor.logic import Predictor
from nabrt.services.predictor.margins import (
    Conditions,
    Margins,
    _starts,
    conformal_quantile,
    coverage_by_condition,
    crossfit_coverage,
    fit_conditional_margins,
)

WIDE = ((-50.0, 50.0), 10.0)  # limits that never clip: coverage is the margins' own


def synthetic(n: int, seed: int) -> CalibrationSet:
    """Windows whose true acceleration is the prediction plus a random walk (noise growing with the
    horizon) with a scale that depends on every condition, and heading-rate errors likewise."""
    rng = np.random.default_rng(seed)
    t_steps, dt = 30, 0.1
    v0 = rng.choice([0.0, 0.2, 2.0, 5.0, 10.0, 16.0], n) + rng.uniform(0, 0.2, n)
    hist = np.where(rng.random(n) < 0.25, rng.choice([0.3, 0.7], n), 1.0)
    used = rng.random(n) < 0.6
    spread = rng.gamma(2.0, 1.0, n)
    a_pred = rng.normal(0, 0.5, (n, 1)) * np.ones((1, t_steps))
    sig = 0.3 + 0.02 * v0 + 0.3 * (hist < 1) + 0.2 * (~used) + 0.1 * np.minimum(spread, 4)
    noise = np.cumsum(rng.normal(0, 1, (n, t_steps)), axis=1) * math.sqrt(dt) * sig[:, None]
    a_true = a_pred + noise
    e_om = rng.normal(0, 1, (n, t_steps)) * (0.03 + 0.05 * (hist < 1) + 0.01 * spread)[:, None]
    e_om[v0 < 0.5, :8] = np.nan  # too slow for a heading rate at first
    rec = rng.integers(0, 3, n)
    return CalibrationSet(
        a_true - a_pred, e_om, a_pred, a_true, v0, hist, used, spread, rec, ("r0", "r1", "r2"), dt
    )


@pytest.fixture(scope="module")
def calib() -> CalibrationSet:
    return synthetic(30000, 0)


@pytest.mark.parametrize(("target", "over"), [(0.9, "profile"), (0.95, "profile"), (0.95, "step")])
def test_coverage_within_two_points_overall_and_per_condition(
    calib: CalibrationSet, target: float, over: str
) -> None:
    cm = fit_conditional_margins(calib, target, 2.0, 200, over=over)
    report = coverage_by_condition(cm, synthetic(30000, 1), *WIDE)
    key_a, key_om = (
        ("coverage_a", "coverage_omega")
        if over == "profile"
        else (
            "coverage_a_per_step",
            "coverage_omega_per_step",
        )
    )
    assert report["overall"]["full_bound_share"] == 0.0
    for name, r in report.items():
        assert r["windows"] > 1000, name
        if name == "stopped":  # the start-up bound also holds the moving-off windows: at least the target
            assert r[key_a] >= target - 0.02, (name, r)
            continue
        assert abs(r[key_a] - target) <= 0.02, (name, r)
        assert abs(r[key_om] - target) <= 0.02 or name.startswith("mode spread"), (name, r)
    test = synthetic(30000, 1)
    moving_off = test.subset((test.speed0_mps < 0.5) & _starts(test, 20, np.ones(len(test), bool)))
    assert len(moving_off) > 500
    assert coverage_by_condition(cm, moving_off, *WIDE)["overall"][key_a] >= target - 0.02
    # tight where the model is sure: the noisiest condition gets the widest bound
    assert (
        report["new track (history < 1 s)"]["mean_a_width_mps2"] > report["full history"]["mean_a_width_mps2"]
    )
    assert report["map"]["mean_a_width_mps2"] < report["no map"]["mean_a_width_mps2"]


def test_crossfit_by_recording(calib: CalibrationSet) -> None:
    rep = crossfit_coverage(calib, 0.95, 2.0, *WIDE)
    assert set(rep["per_recording"]) == {"r0", "r1", "r2"} and rep["coverage_over"] == "step"
    for name, r in rep["by_condition"].items():
        assert abs(r["coverage_a_per_step"] - 0.95) <= 0.02 or name == "stopped", (name, r)


def test_margins_monotone_in_horizon_and_only_over_the_brt_horizon(calib: CalibrationSet) -> None:
    cm = fit_conditional_margins(calib, 0.95, 2.0, 200, over="profile")
    assert cm.horizon_steps == 20  # 2 s of the 3 s calibration horizon
    assert len(cm.cells) > 20
    for key in cm.cells:
        for prof in cm.profile(key):
            assert prof.shape == (20,)
            assert np.all(np.diff(prof) >= 0), key
            assert np.all(prof >= 0)
    step = fit_conditional_margins(calib, 0.95, 2.0, 200, over="step")
    assert all(np.all(np.diff(p) >= 0) for key in step.cells for p in step.profile(key))
    assert step.cells["moving|h0"].a_hi_mps2[-1] < cm.cells["moving|h0"].a_hi_mps2[-1]  # per step: tighter
    longer = fit_conditional_margins(calib, 0.95, 3.0, 200, over="profile")
    k = "moving|h0"
    assert longer.cells[k].a_hi_mps2[-1] > cm.cells[k].a_hi_mps2[-1]  # the 3 s bound is wider
    assert cm.version != longer.version and cm.version.startswith("cm95-")


def test_finite_sample_correction_and_fallback() -> None:
    assert conformal_quantile(np.arange(10.0), 0.95) == math.inf  # ceil(11 * 0.95) = 11 > 10
    assert conformal_quantile(np.arange(100.0), 0.95) == 95.0  # the 96th smallest
    cs = synthetic(3000, 3)
    cm = fit_conditional_margins(cs, 0.95, 2.0, 150)
    fine = [k for k in cm.cells if k.count("|") == 3]
    assert all(cm.cells[k].n >= 150 for k in cm.cells)
    cond = Conditions.of(cs)
    cells = cm.lookup(cond)
    assert any(c and c.count("|") < 3 for c in cells), "some windows fall back to a coarser cell"
    assert fine, "some fine cells have enough samples"


def test_stopped_and_new_tracks_are_never_pooled_with_moving_cars() -> None:
    cs = synthetic(8000, 4)
    moving_only = cs.subset((cs.speed0_mps >= 0.5) & (cs.history_s >= 1.0))
    cm = fit_conditional_margins(moving_only, 0.95, 2.0, 200)
    probe = Conditions(
        np.array([0.1, 5.0, 5.0, 5.0]), np.ones(4, bool), np.array([1.0, 0.6, 1.0, 0.1]), np.ones(4)
    )
    d_a, d_om, cells = cm.bounds(np.zeros((4, 20)), probe, (-5.0, 3.0), 0.52)
    assert cells[0] == "" and cells[1] == "" and cells[2] != "" and cells[3] == ""
    assert tuple(d_a[0]) == (-5.0, 3.0) and d_om[0, 1] == 0.52  # full bound
    assert tuple(d_a[3]) == (-5.0, 3.0)


def test_fail_safe_on_bad_inputs(calib: CalibrationSet) -> None:
    cm = fit_conditional_margins(calib, 0.95, 2.0, 200)
    probe = Conditions(np.full(3, 5.0), np.ones(3, bool), np.ones(3), np.array([1.0, np.nan, 1.0]))
    a = np.zeros((3, 20))
    a[2, 4] = np.nan
    d_a, _, cells = cm.bounds(a, probe, (-5.0, 3.0), 0.52)
    assert cells[0] and cells[1] and not cells[2]  # NaN spread = the widest spread band, NaN accel = full
    assert tuple(d_a[2]) == (-5.0, 3.0)
    with pytest.raises(ValueError):
        cm.bounds(np.zeros((3, 5)), probe, (-5.0, 3.0), 0.52)
    with pytest.raises(ValueError):
        fit_conditional_margins(calib, 1.2, 2.0)
    with pytest.raises(ValueError):
        fit_conditional_margins(calib, 0.95, 4.0)  # beyond the calibration horizon


# ------------------------------------------------------------------------------- the predictor


class CVNet:
    """Constant velocity from the history's last speed, K identical modes: a stand-in for the model."""

    def __init__(self, history_steps: int, horizon_steps: int, dt_s: float) -> None:
        self.spec = SimpleNamespace(
            history_steps=history_steps, horizon_steps=horizon_steps, dt_s=dt_s, n_modes=2
        )

    def __call__(self, hist, lanes, lane_valid, map_flag):
        import torch

        v = hist[:, -1, 4].double()
        t = torch.arange(1, self.spec.horizon_steps + 1, dtype=torch.float64) * self.spec.dt_s
        u = v[:, None] * t[None, :]
        xy = torch.stack([u, torch.zeros_like(u)], -1).float()
        modes = torch.stack([xy, xy], 1)
        return modes, torch.zeros(hist.shape[0], 2)


def _predictor(cs: CalibrationSet | None) -> Predictor:
    cfg = load_config(env={})
    zero = Margins(95.0, 2.5, 2.5, 0.5, 1, 1)
    pr = Predictor(CVNet(11, 30, 0.1), {"model_version": "cv"}, zero, cfg)
    if cs is not None:
        pr.set_calibration(cs)
    return pr


def _history(v: np.ndarray, *, n_valid: int = 11, reverse: bool = False) -> object:
    t = np.arange(11) * 100.0
    x = np.cumsum(np.r_[0.0, v[1:] * 0.1]) * (-1 if reverse else 1)
    keep = slice(11 - n_valid, 11)
    return history_from_states(
        t[keep],
        x[keep],
        np.zeros(11)[keep],
        np.zeros(11)[keep],
        v[keep],
        t_now_ms=1000,
        history_s=1.0,
        dt_s=0.1,
    )


def test_predictor_decisions(calib: CalibrationSet) -> None:
    pr = _predictor(calib)
    cruise = _history(np.full(11, 8.0))
    new = _history(np.full(11, 8.0), n_valid=6)
    too_new = _history(np.full(11, 8.0), n_valid=2)
    stopped = _history(np.zeros(11))
    rev = _history(np.full(11, 3.0), reverse=True)
    gap = _history(np.full(11, 8.0))
    gap.x[4] = np.nan  # a dropped sample inside the history: not a new track, stays full
    outs = pr.predict([cruise, new, too_new, stopped, rev, gap], lane_map=None)
    assert "gap inside the history" in outs[5].degraded and outs[5].a_bound_mps2 == (-5.0, 3.0)
    full = ((-5.0, 3.0), pytest.approx((-math.pi / 6, math.pi / 6)))
    assert outs[0].degraded == "" and outs[0].a_bound_mps2 != full[0]
    assert outs[1].degraded == "", outs[1].degraded  # a new track: calibrated, not full
    w0 = outs[0].a_bound_mps2[1] - outs[0].a_bound_mps2[0]
    w1 = outs[1].a_bound_mps2[1] - outs[1].a_bound_mps2[0]
    assert w1 > w0 and outs[1].margin_version.endswith("|h1")
    assert outs[2].degraded and outs[2].a_bound_mps2 == full[0]  # 0.1 s of history: full
    assert "stopped without map" in outs[3].degraded and outs[3].a_bound_mps2 == full[0]  # no lane map
    assert "reversing" in outs[4].degraded and outs[4].a_bound_mps2 == full[0]
    assert outs[4].margin_version.endswith(":full")
    for o in outs:
        assert o.margin_version.startswith(pr.conditional.version)
    # without a calibration set: the global margins and the old rule (any reason -> full)
    old = _predictor(None).predict([cruise, new], lane_map=None)
    assert old[0].degraded == "" and old[1].degraded and old[1].a_bound_mps2 == (-5.0, 3.0)


K733 = (
    Path(__file__).resolve().parents[1]
    / "data/taf-bw/recorded_trackfiles/k733_2018-05-02/vehicle_tracks_000.csv"
)


@pytest.mark.skipif(not K733.is_file(), reason="shipped k733 log missing")
def test_stopped_car_waiting_gets_a_start_up_bound_that_holds_its_later_start() -> None:
    """k733 car 544 waits at the intersection (below 0.3 m/s for 1.5 s) and moves off at 156.7 s.
    Calibrated on the other cars of the recording (how cars move off here), its bound while it waits
    is the start-up bound, narrower than the full one, and holds its real start: every waiting window
    from which it moves off (above 1 m/s) within the 2 s horizon, as far as the physical limits
    (+3 m/s^2; its last ones launch harder than any bound the BRTs take can hold)."""
    from nabrt.common.logs import load_log
    from nabrt.common.maps import load_map_for_log
    from nabrt.services.predictor.calibration import collect_calibration
    from nabrt.services.predictor.dataset import windows_from_log

    log = load_log(K733)
    lane_map = load_map_for_log(K733)
    assert lane_map is not None
    pr = _predictor(None)
    w = windows_from_log(log, 1.0, 3.0, 0.1, stride=2, min_history_s=0.2)
    others = w.subset(w.track_id != 544)
    pr.set_calibration(collect_calibration(pr, others, {log.name: lane_map}, [log.name]))
    wt = windows_from_log(log, 1.0, 3.0, 0.1, stride=1)
    a_all = wt.true_accel[:, 1:21]
    idx = np.nonzero(
        (wt.track_id == 544)
        & (wt.true_speed[:, 0] < 0.5)
        & (wt.true_speed[:, 20] > 1.0)
        & (a_all.max(axis=1) <= 3.0)
    )[0]
    assert len(idx) >= 3
    outs = pr.predict([wt.histories[i] for i in idx], lane_map)
    for i, out in zip(idx, outs, strict=True):
        assert out.degraded == "" and ":v0|map|" in out.margin_version, (out.degraded, out.margin_version)
        lo, hi = out.a_bound_mps2
        t0, a_true = int(wt.t0_ms[i]), a_all[i]
        assert lo <= a_true.min() and a_true.max() <= hi, (t0, out.a_bound_mps2, a_true.min(), a_true.max())
        assert out.omega_bound_radps[1] < math.pi / 6 - 0.1  # narrower than the full heading-rate bound
