"""The outside-grid certificate under a profile band's top (issue 19): the human's reach follows the
band's upper end over time instead of its largest value held throughout. The speed bound holds every
acceleration under the top, a lower top never proves less, and the states only the band proves
survive simulated humans that drive the band's top (pursuing the ego, turning hard)."""

from __future__ import annotations

import math

import numpy as np
from test_brt_fallback_heading import boxes_touch, random_states, step_cars

from nabrt.brt_cache import fallback
from nabrt.brt_cache.fallback import band_top_speeds, outside_grid_safe
from nabrt.brt_cache.profile_bands import families_from_config
from nabrt.common.config import load_config

CFG = load_config(env={})
T = CFG.grid.horizon_s
V_MAX = CFG.limits.v_max_mps
W = CFG.limits.omega_h_max_radps
FAM = families_from_config(CFG)
EDGES = np.asarray(FAM.edges_s)


def _top_at(top: np.ndarray, t: float) -> np.ndarray:
    """(N,) the band top at time t (pieces closed on the left)."""
    k = min(int(np.searchsorted(EDGES, t, side="right")) - 1, top.shape[1] - 1)
    return top[:, k]


def test_band_speeds_bound_every_acceleration_under_the_top():
    rng = np.random.default_rng(5)
    n, dt = 300, 0.001
    a_lo, a_hi = CFG.limits.a_h_mps2
    top = rng.uniform(a_lo, a_hi, (n, len(EDGES) - 1))
    v0 = rng.uniform(0.0, V_MAX + 2.0, n)
    cap = np.maximum(V_MAX, v0)
    tf = fallback._fine_times(np.linspace(0.0, T, fallback._PIECES + 1))
    bound = band_top_speeds(v0, top, EDGES, tf, cap)
    for mode in ("top", "below"):
        v = v0.copy()
        worst = -np.inf
        for i in range(int(round(T / dt))):
            t = i * dt
            a = _top_at(top, t)
            if mode == "below":
                a = a - rng.uniform(0.0, 3.0, n) * (rng.random(n) < 0.5)
            v = np.clip(v + a * dt, 0.0, cap)
            j = min(int(np.searchsorted(tf, t + dt, side="left")), len(tf) - 1)  # first bound time after
            worst = max(worst, float((v - np.maximum(bound[:, j], bound[:, max(j - 1, 0)])).max()))
        assert worst <= 1e-9, (mode, worst)
    # and it is not the top held throughout: a band that brakes first is far below it
    held = np.clip(v0[:, None] + top.max(axis=1)[:, None] * tf[None, :], 0.0, cap[:, None])
    assert np.all(bound <= held + 1e-9) and (bound < held - 0.5).any()


def test_a_lower_top_never_proves_less_and_a_flat_band_no_more_than_the_top_held():
    s = random_states(6000, 31, 5.0, 60.0)
    n, P = len(s), len(EDGES) - 1
    flat = outside_grid_safe(s, CFG, np.full((n, P), 1.0), band_edges_s=EDGES)
    held = outside_grid_safe(s, CFG, 1.0)
    assert np.array_equal(flat, held)  # the held top's exact proof is part of the band's
    sums = fallback._certificate(s, CFG, np.full((n, P), 1.0), EDGES)  # the band's sums alone
    assert not np.any(sums & ~held) and sums.sum() >= 0.97 * held.sum()  # upper bounds, and close
    for k in range(FAM.n_families):
        band = outside_grid_safe(s, CFG, np.tile(FAM.hi[k], (n, 1)), band_edges_s=EDGES)
        top = outside_grid_safe(s, CFG, np.full((n, P), FAM.hi[k].max()), band_edges_s=EDGES)
        assert not np.any(top & ~band), k
    braking_first = int(np.argmin(FAM.hi[:, :5].mean(axis=1)))  # proves the most
    band = outside_grid_safe(s, CFG, np.tile(FAM.hi[braking_first], (n, 1)), band_edges_s=EDGES)
    held = outside_grid_safe(s, CFG, FAM.hi[braking_first].max())
    assert band.sum() - held.sum() > 0.2 * (n - held.sum())  # a fifth of what the top held leaves


def test_bad_band_input_is_refused_or_never_safe():
    s = random_states(20, 4, 40.0, 60.0)
    P = len(EDGES) - 1
    for bad_edges in (EDGES[::-1], EDGES * 2.0, EDGES[:1]):
        try:
            outside_grid_safe(s, CFG, np.zeros((len(s), len(bad_edges) - 1)), band_edges_s=bad_edges)
        except ValueError:
            continue
        raise AssertionError(f"edges {bad_edges} accepted")
    top = np.zeros((len(s), P))
    top[0, 3] = np.nan
    assert not outside_grid_safe(s, CFG, top, band_edges_s=EDGES)[0]


def _drive_the_top(states: np.ndarray, top: np.ndarray, a_r: float, dt: float = 0.01) -> np.ndarray:
    """Per state: whether a human driving exactly the band's top (or its bottom until 0.5 s, then
    the top), steering to pursue the robot or turning hard either way, touches the robot's box while
    it drives straight at ``a_r``."""
    n = len(states)
    a_lo = CFG.limits.a_h_mps2[0]
    hit = np.zeros(n, dtype=bool)
    for steer in range(3):
        for late in (False, True):
            xr, vr = np.zeros(n), np.abs(states[:, 3]).copy()
            vr_cap = np.maximum(V_MAX, vr)
            xh, yh, ph, vh = (states[:, i].copy() for i in (0, 1, 2, 4))
            vh_cap = np.maximum(V_MAX, vh)
            for i in range(int(round(T / dt))):
                t = i * dt
                if steer == 0:
                    err = (np.arctan2(-yh, xr - xh) - ph + math.pi) % (2 * math.pi) - math.pi
                    om = np.clip(err / dt, -W, W)
                else:
                    om = np.full(n, W if steer == 1 else -W)
                ac = np.full(n, a_lo) if late and t < 0.5 else _top_at(top, t)
                xr, vr, xh, yh, ph, vh = step_cars(xr, vr, vr_cap, a_r, xh, yh, ph, vh, vh_cap, ac, om, dt)
                hit |= boxes_touch(xr, xh, yh, ph)
    return hit


def test_states_only_the_band_proves_survive_humans_driving_its_top():
    s = random_states(12000, 41, 5.0, 45.0)
    n = len(s)
    k = int(np.argmax(FAM.hi.max(axis=1) - FAM.hi[:, :5].mean(axis=1)))  # a top far below its hull early
    top = np.tile(FAM.hi[k], (n, 1))
    only = outside_grid_safe(s, CFG, top, band_edges_s=EDGES) & ~outside_grid_safe(s, CFG, FAM.hi[k].max())
    cand, ctop = s[only], top[only]
    assert len(cand) > 300
    survives = np.zeros(len(cand), dtype=bool)
    for a_r in sorted({CFG.limits.a_r_mps2[0], 0.0, CFG.limits.a_r_mps2[1]}):
        survives |= ~_drive_the_top(cand, ctop, a_r)
    assert survives.all(), cand[~survives][:5]
    # the simulation can fail: unproven states near the ego are caught
    near = s[~outside_grid_safe(s, CFG, top, band_edges_s=EDGES) & (np.hypot(s[:, 0], s[:, 1]) < 12)][:200]
    caught = np.ones(len(near), dtype=bool)
    for a_r in sorted({CFG.limits.a_r_mps2[0], 0.0, CFG.limits.a_r_mps2[1]}):
        caught &= _drive_the_top(near, top[: len(near)], a_r)
    assert caught.any()
