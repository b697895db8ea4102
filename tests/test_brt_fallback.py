"""The outside-grid distance bound (brt_cache.fallback): path lengths and the proof's edge."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from test_brt_fallback_heading import boxes_touch, random_states

from nabrt.brt_cache.fallback import collision_size_m, outside_grid_safe, saturated_path_m
from nabrt.common.config import load_config

CFG = load_config(env={})
T = CFG.grid.horizon_s
V_MAX = CFG.limits.v_max_mps


def test_path_lengths_by_hand():
    assert saturated_path_m(10.0, 0.0, 2.0, 18.0) == pytest.approx(20.0)
    assert saturated_path_m(10.0, 3.0, 2.0, 18.0) == pytest.approx(26.0)  # 10*2 + 1.5*4
    assert saturated_path_m(16.0, 3.0, 2.0, 18.0) == pytest.approx(16 * 2 / 3 + 1.5 * 4 / 9 + 18 * 4 / 3)
    assert saturated_path_m(6.0, -5.0, 2.0, 18.0) == pytest.approx(3.6)  # stops after 1.2 s
    assert saturated_path_m(12.0, -5.0, 2.0, 18.0) == pytest.approx(14.0)  # still moving at 2 s
    assert saturated_path_m(0.0, -5.0, 2.0, 18.0) == 0.0
    assert saturated_path_m(25.0, 0.0, 2.0, 18.0) == pytest.approx(36.0)  # speeds saturate at v_max


@settings(max_examples=200, deadline=None)
@given(st.floats(0.0, V_MAX), st.floats(-8.0, 8.0), st.floats(0.1, 5.0))
def test_path_matches_a_fine_integration(v0, a, horizon):
    n = 20000
    dt = horizon / n
    v, s = v0, 0.0
    for _ in range(n):  # exact per step: the speed is piecewise linear, clipped
        v1 = min(max(v + a * dt, 0.0), V_MAX)
        s += 0.5 * (v + v1) * dt
        v = v1
    assert saturated_path_m(v0, a, horizon, V_MAX) == pytest.approx(s, abs=1e-3)


def test_edge_of_the_proof_and_the_human_bound():
    size = collision_size_m(CFG)
    assert size == pytest.approx(math.hypot(4.6, 2.1))  # the two default 4.6 m x 2.1 m boxes
    brake = saturated_path_m(10.0, CFG.limits.a_r_mps2[0], T, V_MAX)
    human = saturated_path_m(8.0, CFG.limits.a_h_mps2[1], T, V_MAX)
    # a disc target (no box sides to separate): head-on, the human's sector's tip is exactly as far
    # as the disc's edge, so the edge is the first design's
    disc = load_config(overrides={"car.target": "disc"}, env={})
    r = collision_size_m(disc)
    d = r + brake + human
    s = np.array([[d - 1e-6, 0, math.pi, 10.0, 8.0], [d + 1e-6, 0, math.pi, 10.0, 8.0]])
    assert outside_grid_safe(s, disc).tolist() == [False, True]
    # a human that must brake (top of its bound -2 m/s^2) covers less: the nearer state is proven
    slow = saturated_path_m(8.0, -2.0, T, V_MAX)
    near = np.array([[r + brake + slow + 0.01, 0.0, math.pi, 10.0, 8.0]])
    assert not outside_grid_safe(near, disc)[0]
    assert outside_grid_safe(near, disc, a_h_max_mps2=-2.0)[0]
    # the two cars' boxes head-on: the ego's half length plus the human's largest half-extent along
    # the axis within its heading range (+-w T = 60 degrees, which holds its half-diagonal), below
    # the disc's size; proven a Riemann step (< 0.1 m) past that edge, not before it
    d_box = 2.3 + math.hypot(2.3, 1.05) + brake + human
    assert d_box < size + brake + human
    s = np.array([[d_box - 0.01, 0, math.pi, 10.0, 8.0], [d_box + 0.1, 0, math.pi, 10.0, 8.0]])
    assert outside_grid_safe(s, CFG).tolist() == [False, True]
    # the same human driving away from the ego (heading 0, ahead of it): its sector points away
    away = np.array([[d - 1e-6, 0, 0.0, 10.0, 8.0]])
    assert outside_grid_safe(away, CFG)[0]


def test_far_and_slow_is_proven_near_and_fast_is_not():
    far_slow = [60.0, 0.0, 0.0, 1.0, 1.0]
    near_fast = [20.0, 0.0, math.pi, 18.0, 18.0]  # head-on at 36 m/s: even an emergency stop is too long
    s = np.array([far_slow, near_fast, [0.0, 200.0, 0.0, 30.0, 30.0]])
    assert outside_grid_safe(s, CFG).tolist() == [True, False, True]


def test_non_finite_is_never_safe_and_shapes_are_checked():
    s = np.array([[np.inf, 0, 0, 0, 0], [500.0, 0, 0, np.nan, 0], [500.0, 0, 0, 1, 1]])
    assert outside_grid_safe(s, CFG).tolist() == [False, False, True]
    assert outside_grid_safe(s[2:], CFG, a_h_max_mps2=np.array([np.nan])).tolist() == [False]
    with pytest.raises(ValueError, match="shape"):
        outside_grid_safe(np.zeros((3, 4)), CFG)


def _old_bound(s):
    """The first design's certificate: distance - size > robot braking path + longest human path."""
    close = saturated_path_m(np.abs(s[:, 3]), CFG.limits.a_r_mps2[0], T, V_MAX) + saturated_path_m(
        np.abs(s[:, 4]), CFG.limits.a_h_mps2[1], T, V_MAX
    )
    return np.hypot(s[:, 0], s[:, 1]) - collision_size_m(CFG) > close


def test_direction_an_ego_ahead_and_pulling_away_is_proven():
    # issue 19: the human 30 m behind the ego (in the ego's frame, x_rel = -30), ego at 10 m/s, human 8
    # m/s: the old bound flagged it (30 - 5.1 < 10 + 22); the ego accelerating away is a proof
    behind = np.array([[-30.0, 0.0, 0.0, 10.0, 8.0]])
    assert not _old_bound(behind)[0]
    assert outside_grid_safe(behind, CFG)[0]
    # the same distance with the human ahead, head-on: nothing the ego does proves it
    ahead = np.array([[30.0, 0.0, math.pi, 10.0, 8.0]])
    assert not outside_grid_safe(ahead, CFG)[0]


def test_a_human_faster_than_the_speed_axis_keeps_its_speed():
    # a human at 19.5 m/s (above v_max = 18) head-on: it covers 39 m in 2 s, not 36
    size = collision_size_m(CFG)
    d = size + 39.0 - 0.5  # reachable at 19.5 m/s held, not at 18
    s = np.array([[d, 0.0, math.pi, 0.0, 19.5]])
    assert not outside_grid_safe(s, CFG, a_h_max_mps2=0.0)[0]
    assert outside_grid_safe(np.array([[d + 1.0, 0.0, math.pi, 0.0, 19.5]]), CFG, a_h_max_mps2=0.0)[0]


def test_every_state_the_old_bound_proved_is_still_proven():
    s = random_states(20000, seed=7, r_hi=80.0)
    old, new = _old_bound(s), outside_grid_safe(s, CFG)
    assert not np.any(old & ~new)
    assert new.sum() > old.sum()  # and it proves more


@settings(max_examples=100, deadline=None)
@given(
    st.floats(0.0, 60.0),
    st.floats(0.0, 2 * math.pi),
    st.floats(0.0, V_MAX),
    st.floats(0.0, V_MAX),
    st.floats(0.0, 2 * math.pi),
)
def test_a_proven_state_has_a_straight_strategy_that_never_collides(dist, bearing, v_r, v_h, heading):
    """Sampled human inputs within the full bound against the robot driving straight at its hardest
    braking, 0 or its top acceleration: for a state the bound calls safe one of these keeps the two
    cars' boxes apart for the whole horizon against every sample."""
    s = np.array([[dist * math.cos(bearing), dist * math.sin(bearing), heading, v_r, v_h]])
    if not outside_grid_safe(s, CFG)[0]:
        return
    dt, n = 0.05, int(round(T / 0.05))
    a_lo, a_hi = CFG.limits.a_h_mps2
    w = CFG.limits.omega_h_max_radps

    def survives(a_r):
        rng = np.random.default_rng(0)
        for _ in range(20):
            pr, pv, vr = np.zeros(2), np.array(s[0, :2]), v_r
            ph, vh = heading, v_h
            for _k in range(n):
                vr = min(max(vr + a_r * dt, 0.0), max(V_MAX, v_r))
                pr = pr + vr * dt * np.array([1.0, 0.0])
                vh = min(max(vh + rng.choice([a_lo, a_hi, rng.uniform(a_lo, a_hi)]) * dt, 0.0), V_MAX)
                ph += rng.uniform(-w, w) * dt
                pv = pv + vh * dt * np.array([math.cos(ph), math.sin(ph)])
                if boxes_touch(pr[0], pv[0], pv[1], ph):
                    return False
        return True

    assert any(survives(a) for a in (CFG.limits.a_r_mps2[0], 0.0, CFG.limits.a_r_mps2[1]))
