"""TTC (Jansson 2005 constant velocity, oriented boxes), overlap and distance on hand-made cases."""

import math

import numpy as np
import pytest

from nabrt.common.boxes import box_distance, boxes_overlap, ttc_const_velocity

L, W = 4.0, 2.0


def car(x, y, psi, v):
    return (x, y, psi, v, L, W)


def test_head_on():
    # centres 30 m apart, closing at 20 m/s; contact when the gap is one car length (4 m)
    t = ttc_const_velocity(car(0, 0, 0, 10), car(30, 0, math.pi, 10))
    np.testing.assert_allclose(t, [(30 - 4) / 20], rtol=1e-12)


def test_rear_end():
    t = ttc_const_velocity(car(0, 0, 0, 15), car(20, 0, 0, 5))
    np.testing.assert_allclose(t, [(20 - 4) / 10], rtol=1e-12)


def test_rear_end_leader_faster_never():
    assert np.isinf(ttc_const_velocity(car(0, 0, 0, 5), car(20, 0, 0, 15)))[0]


def test_crossing_hits_and_misses():
    # ego along +x from (-20, 0), other along +y from (0, -20), both 10 m/s: they meet.
    # Contact when the other's front (y + 2) reaches the ego's side (y = -1) while the ego's front
    # (x + 2) has passed the other's left side (x = -1): both at t = (20 - 3) / 10.
    t = ttc_const_velocity(car(-20, 0, 0, 10), car(0, -20, math.pi / 2, 10))
    np.testing.assert_allclose(t, [1.7], rtol=1e-12)
    # other starts 10 m further back: ego is long gone (its rear at x = -2 + 10 t passes x = 1 at 0.3 s
    # after the crossing region opens) -> miss
    t = ttc_const_velocity(car(-20, 0, 0, 10), car(0, -40, math.pi / 2, 10))
    assert np.isinf(t[0])


def test_parallel_never_colliding():
    # side by side lanes 3.5 m apart, same direction, different speeds
    t = ttc_const_velocity(car(0, 0, 0, 10), car(-30, 3.5, 0, 20))
    assert np.isinf(t[0])
    # both standing still, apart
    assert np.isinf(ttc_const_velocity(car(0, 0, 0, 0), car(10, 0, 0, 0))[0])


def test_already_overlapping_is_zero():
    t = ttc_const_velocity(car(0, 0, 0, 10), car(3, 0.5, 0.3, 0))
    assert t[0] == 0.0
    assert boxes_overlap(car(0, 0, 0, 0)[:3] + (L, W), car(3, 0.5, 0.3, 0)[:3] + (L, W))[0]


def test_horizon_cuts_off():
    assert np.isinf(ttc_const_velocity(car(0, 0, 0, 15), car(20, 0, 0, 5), horizon_s=1.0)[0])


def test_vectorised_matches_brute_force():
    """Exact TTC equals the first overlap found by fine time stepping (random seeded scenes)."""
    rng = np.random.default_rng(3)
    n = 200
    ego = (
        rng.uniform(-20, 20, n),
        rng.uniform(-20, 20, n),
        rng.uniform(-np.pi, np.pi, n),
        rng.uniform(0, 15, n),
        rng.uniform(3.5, 5, n),
        rng.uniform(1.6, 2.2, n),
    )
    oth = (
        rng.uniform(-20, 20, n),
        rng.uniform(-20, 20, n),
        rng.uniform(-np.pi, np.pi, n),
        rng.uniform(0, 15, n),
        rng.uniform(3.5, 5, n),
        rng.uniform(1.6, 2.2, n),
    )
    t = ttc_const_velocity(ego, oth, horizon_s=6.0)
    dt = 1e-3
    ts = np.arange(0, 6.0 + dt, dt)
    first = np.full(n, np.inf)
    for tk in ts[::-1]:
        a = (
            ego[0] + ego[3] * np.cos(ego[2]) * tk,
            ego[1] + ego[3] * np.sin(ego[2]) * tk,
            ego[2],
            ego[4],
            ego[5],
        )
        b = (
            oth[0] + oth[3] * np.cos(oth[2]) * tk,
            oth[1] + oth[3] * np.sin(oth[2]) * tk,
            oth[2],
            oth[4],
            oth[5],
        )
        first = np.where(boxes_overlap(a, b), tk, first)
    hit = np.isfinite(first)
    assert hit.sum() > 10 and (~hit).sum() > 10  # both kinds of case are exercised
    np.testing.assert_array_equal(np.isfinite(t), hit | (np.isfinite(t) & (t > 6.0 - dt)))
    np.testing.assert_allclose(t[hit], first[hit], atol=1.5 * dt)


def test_box_distance():
    a = (0.0, 0.0, 0.0, L, W)
    np.testing.assert_allclose(box_distance(a, (10.0, 0.0, 0.0, L, W)), [6.0])
    np.testing.assert_allclose(box_distance(a, (0.0, 5.0, 0.0, L, W)), [3.0])
    # corner to corner, diagonal
    np.testing.assert_allclose(box_distance(a, (7.0, 6.0, 0.0, L, W)), [5.0])
    # rotated 90 deg, side gap
    np.testing.assert_allclose(box_distance(a, (6.0, 0.0, math.pi / 2, L, W)), [6.0 - 2.0 - 1.0])
    assert box_distance(a, (1.0, 0.5, 0.2, L, W))[0] == 0.0


def test_bad_input():
    with pytest.raises(ValueError):
        ttc_const_velocity(car(np.nan, 0, 0, 1), car(10, 0, 0, 0))
    with pytest.raises(ValueError):
        ttc_const_velocity((0, 0, 0, 1, 0.0, 2.0), car(10, 0, 0, 0))
