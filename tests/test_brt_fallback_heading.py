"""The outside-grid certificate's heading-aware support bound (brt_cache.fallback, issue 19 lever 1):
it bounds every position the human can reach in every direction, every state the disc certificate
proves is still proven, and for states only the new bound proves, simulated human inputs inside
the bound (pursuit of the ego at the full heading rate, hard turns, random bang-bang) never make
the two cars' boxes touch against one of the robot's straight strategies."""

from __future__ import annotations

import math

import numpy as np

from nabrt.brt_cache import fallback
from nabrt.brt_cache.fallback import collision_size_m, outside_grid_safe
from nabrt.common.config import load_config

CFG = load_config(env={})
T = CFG.grid.horizon_s
V_MAX = CFG.limits.v_max_mps
W = CFG.limits.omega_h_max_radps
SIZE = collision_size_m(CFG)


def _disc_certificate(s: np.ndarray, a_h_max=None, cfg=CFG) -> np.ndarray:
    """The certificate before the cone: the robot's straight strategies against the human's disc,
    piece by piece (the code of 1a4fa06)."""
    a_h = cfg.limits.a_h_mps2[1] if a_h_max is None else a_h_max
    a_h = np.broadcast_to(np.asarray(a_h, dtype=np.float64), (len(s),))
    x, y = s[:, 0], s[:, 1]
    v_r, v_h = np.abs(s[:, 3]), np.abs(s[:, 4])
    t = np.linspace(0.0, cfg.grid.horizon_s, fallback._PIECES + 1)
    reach = fallback._paths_by(v_h, a_h, t[1:], np.maximum(V_MAX, v_h))
    safe = np.zeros(len(s), dtype=bool)
    for a_r in (CFG.limits.a_r_mps2[0], 0.0, CFG.limits.a_r_mps2[1]):
        p = fallback._paths_by(v_r, np.full(len(s), a_r), t, np.maximum(V_MAX, v_r))
        lo, hi = p[:, :-1], p[:, 1:]
        gap = np.maximum(np.maximum(lo - x[:, None], x[:, None] - hi), 0.0)
        safe |= np.all(np.hypot(gap, y[:, None]) - reach > SIZE, axis=1)
    return safe


def random_states(n: int, seed: int, r_lo: float = 0.0, r_hi: float = 70.0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    r = rng.uniform(r_lo, r_hi, n)
    b = rng.uniform(0.0, 2 * math.pi, n)
    return np.stack(
        [
            r * np.cos(b),
            r * np.sin(b),
            rng.uniform(-math.pi, math.pi, n),
            rng.uniform(0, V_MAX, n),
            rng.uniform(0, V_MAX, n),
        ],
        axis=1,
    )


def test_the_support_bound_holds_every_reachable_position():
    """Positions reached by random heading-rate and acceleration sequences within the bound (hard
    turns, switching, the ends of the acceleration bound), at every time of a piece, lie below that
    piece's support bound in every direction."""
    rng = np.random.default_rng(3)
    n, dt = 400, 0.005
    steps = int(round(T / dt))
    t = np.linspace(0.0, T, fallback._PIECES + 1)
    beta = np.linspace(-np.pi, np.pi, 24, endpoint=False)
    v0 = rng.uniform(0.0, V_MAX + 2.0, n)  # some above v_max: they keep their speed
    psi0 = rng.uniform(-math.pi, math.pi, n)
    a_lo, a_hi = CFG.limits.a_h_mps2
    top = rng.choice([a_hi, 0.0, -2.0], n)  # the monitor's top of the bound
    cap = np.maximum(V_MAX, v0)
    sup = fallback._support_by_piece(psi0, v0, top, np.full(n, a_lo), cap, W, t, beta)  # (n, D, K)
    kind = rng.integers(0, 3, n)
    om = np.where(kind == 0, W, np.where(kind == 1, -W, 0.0))
    acc = np.where(rng.random(n) < 0.5, top, a_lo)
    x, y, psi, v = np.zeros(n), np.zeros(n), psi0.copy(), v0.copy()
    cb, sb = np.cos(beta), np.sin(beta)
    worst = -np.inf
    for i in range(1, steps + 1):
        if i % 20 == 0:
            switch = rng.random(n) < 0.3
            om = np.where(switch, rng.choice([-W, 0.0, W], n), om)
            r = rng.random(n)
            pick = np.where(r < 0.4, top, np.where(r < 0.8, a_lo, a_lo + (top - a_lo) * rng.random(n)))
            acc = np.where(switch, pick, acc)
        v1 = np.clip(v + acc * dt, 0.0, cap)
        psi1 = psi + om * dt
        x = x + 0.5 * (v + v1) * dt * np.cos(0.5 * (psi + psi1))
        y = y + 0.5 * (v + v1) * dt * np.sin(0.5 * (psi + psi1))
        v, psi = v1, psi1
        k = min(int(np.searchsorted(t, i * dt - 1e-12)) - 1, fallback._PIECES - 1)
        proj = x[:, None] * cb[None, :] + y[:, None] * sb[None, :]
        worst = max(worst, float((proj - sup[:, :, k]).max()))
    assert worst <= 1e-6, worst
    assert worst > -0.5  # and it is tight: some sample comes within 0.5 m of it


def test_every_state_the_disc_proved_is_still_proven_and_more():
    s = random_states(20000, 11)
    for a_top in (None, 0.0, -2.0):
        disc, new = _disc_certificate(s, a_top), outside_grid_safe(s, CFG, a_top)
        assert not np.any(disc & ~new)
        assert new.sum() > 1.1 * disc.sum()


def test_a_reversing_human_gets_the_disc_only_and_a_wide_heading_bound_no_less():
    s = random_states(4000, 12)
    # w t >= pi/2 from the first piece on (t = 10 s / 16): the support bound needs no cone, and
    # proves at least what the disc does
    wide = load_config(overrides={"limits.omega_h_max_radps": 3.0, "grid.horizon_s": 10.0}, env={})
    disc = _disc_certificate(s, cfg=wide)
    assert not np.any(disc & ~outside_grid_safe(s, wide))
    back = s.copy()
    back[:, 4] = -back[:, 4]  # reversing (not in the model): the disc only
    assert np.array_equal(outside_grid_safe(back, CFG), _disc_certificate(back))


HALF_E = (0.5 * CFG.car.length_m, 0.5 * CFG.car.width_m)
HALF_O = (0.5 * CFG.car.other_length_m, 0.5 * CFG.car.other_width_m)


def boxes_touch(xr, xh, yh, ph):
    """Whether the robot's box (centre (xr, 0), heading 0) and the human's (centre (xh, yh), heading
    ph) overlap: exact, by their four separating axes (the "cars" target)."""
    assert CFG.car.target == "cars"
    dx, dy = xh - xr, yh
    c, s = np.cos(ph), np.sin(ph)
    apart = np.zeros(np.shape(xh), dtype=bool)
    for ax, ay in ((1.0, 0.0), (0.0, 1.0), (c, s), (-s, c)):
        r_e = HALF_E[0] * np.abs(ax) + HALF_E[1] * np.abs(ay)
        r_o = HALF_O[0] * np.abs(ax * c + ay * s) + HALF_O[1] * np.abs(-ax * s + ay * c)
        apart |= np.abs(ax * dx + ay * dy) > r_e + r_o
    return ~apart


def _simulate(states: np.ndarray, a_r: float, seed: int, dt: float = 0.01) -> np.ndarray:
    """Per state: whether some sampled human input makes the two boxes touch while the robot
    drives straight at ``a_r``. Humans: pursuit of the robot at the full heading
    rate, constant hard turns either way, bang-bang switching; the top or the bottom of the
    acceleration bound throughout, the bottom then the top, random switching; 16 samples per state."""
    rng = np.random.default_rng(seed)
    n = len(states)
    a_lo, a_hi = CFG.limits.a_h_mps2
    hit = np.zeros(n, dtype=bool)
    steps = int(round(T / dt))
    for sample in range(16):
        steer = sample % 4  # 0 pursuit, 1 left, 2 right, 3 random switching
        accel = sample // 4  # 0 top, 1 bottom, 2 bottom then top, 3 random switching
        xr, vr = np.zeros(n), np.abs(states[:, 3]).copy()
        vr_cap = np.maximum(V_MAX, vr)
        xh, yh, ph, vh = states[:, 0].copy(), states[:, 1].copy(), states[:, 2].copy(), states[:, 4].copy()
        vh_cap = np.maximum(V_MAX, vh)
        om = rng.uniform(-W, W, n)
        ac = rng.uniform(a_lo, a_hi, n)
        for i in range(steps):
            if steer == 0:
                err = np.arctan2(-yh, xr - xh) - ph
                err = (err + math.pi) % (2 * math.pi) - math.pi
                om = np.clip(err / dt, -W, W)
            elif steer == 1:
                om = np.full(n, W)
            elif steer == 2:
                om = np.full(n, -W)
            elif i % 20 == 0:
                om = rng.choice([-W, 0.0, W], n)
            if accel == 0:
                ac = np.full(n, a_hi)
            elif accel == 1:
                ac = np.full(n, a_lo)
            elif accel == 2:
                ac = np.full(n, a_lo if i * dt < 0.5 else a_hi)
            elif i % 20 == 0:
                ac = rng.uniform(a_lo, a_hi, n)
            xr, vr, xh, yh, ph, vh = step_cars(xr, vr, vr_cap, a_r, xh, yh, ph, vh, vh_cap, ac, om, dt)
            hit |= boxes_touch(xr, xh, yh, ph)
    return hit


def step_cars(xr, vr, vr_cap, a_r, xh, yh, ph, vh, vh_cap, ac, om, dt):
    """One step of the simulated pair: the robot straight along x at ``a_r``, the human a unicycle
    at acceleration ``ac`` and heading rate ``om``, speeds clipped to [0, cap] (trapezoidal)."""
    vr1 = np.clip(vr + a_r * dt, 0.0, vr_cap)
    vh1 = np.clip(vh + ac * dt, 0.0, vh_cap)
    ph1 = ph + om * dt
    xh = xh + 0.5 * (vh + vh1) * dt * np.cos(0.5 * (ph + ph1))
    yh = yh + 0.5 * (vh + vh1) * dt * np.sin(0.5 * (ph + ph1))
    return xr + 0.5 * (vr + vr1) * dt, vr1, xh, yh, ph1, vh1


def test_states_only_the_new_bound_proves_survive_simulated_humans():
    s = random_states(16000, 21, 5.0, 60.0)
    new_only = outside_grid_safe(s, CFG) & ~_disc_certificate(s)
    cand = s[new_only]
    assert len(cand) > 2000
    survives = np.zeros(len(cand), dtype=bool)
    for a_r in sorted({CFG.limits.a_r_mps2[0], 0.0, CFG.limits.a_r_mps2[1]}):
        survives |= ~_simulate(cand, a_r, seed=int(a_r * 10) + 50)
    assert survives.all(), cand[~survives][:5]
    # and the simulation can fail: states next to a human that points at the ego are caught
    near = s[~outside_grid_safe(s, CFG) & (np.hypot(s[:, 0], s[:, 1]) < 15)][:200]
    caught = np.ones(len(near), dtype=bool)
    for a_r in sorted({CFG.limits.a_r_mps2[0], 0.0, CFG.limits.a_r_mps2[1]}):
        caught &= _simulate(near, a_r, seed=7)
    assert caught.any()


def test_non_finite_states_and_bounds_are_never_safe():
    s = random_states(50, 4, 40.0, 60.0)
    ok = outside_grid_safe(s, CFG)
    assert ok.any()
    bad = s.copy()
    bad[:, 2] = np.nan
    assert not outside_grid_safe(bad, CFG).any()
    assert not outside_grid_safe(s, CFG, np.full(len(s), np.nan)).any()
