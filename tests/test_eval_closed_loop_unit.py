"""The closed loop's kinematic bicycle and its summary (pure parts)."""

import math

import numpy as np
import pytest

from nabrt.services.evaluation.closed_loop import bicycle_step, summarise_closed_loop

L_R, L_F = 1.738, 1.058


def test_straight_and_braking_saturates_at_zero():
    s = np.array([0.0, 0.0, 0.0, 10.0])
    s, a = bicycle_step(s, 0.0, 0.0, 0.1, L_R, L_F, 18.0)
    np.testing.assert_allclose(s, [1.0, 0.0, 0.0, 10.0])
    assert a == 0.0
    s = np.array([0.0, 0.0, 0.0, 0.2])
    s, a = bicycle_step(s, -5.0, 0.0, 0.1, L_R, L_F, 18.0)
    assert s[3] == 0.0 and a == pytest.approx(-2.0)  # only the braking that can act is counted
    s, a = bicycle_step(np.array([0, 0, 0, 17.9]), 3.0, 0.0, 0.1, L_R, L_F, 18.0)
    assert s[3] == 18.0
    # a logged speed above v_max is kept (no phantom braking), but cannot grow
    s, a = bicycle_step(np.array([0, 0, 0, 20.0]), 3.0, 0.0, 0.1, L_R, L_F, 18.0)
    assert s[3] == 20.0 and a == 0.0
    s, a = bicycle_step(np.array([0, 0, 0, 20.0]), -5.0, 0.0, 0.1, L_R, L_F, 18.0)
    assert s[3] == pytest.approx(19.5) and a == pytest.approx(-5.0)


def test_constant_steering_follows_the_bicycle_circle():
    """Steady state: turn radius R = l_r / sin(beta) for the centre of mass."""
    delta = 0.2
    beta = math.atan(L_R / (L_R + L_F) * math.tan(delta))
    radius = L_R / math.sin(beta)
    s = np.array([0.0, 0.0, 0.0, 5.0])
    pts = []
    for _ in range(4000):
        s, _ = bicycle_step(s, 0.0, delta, 0.001, L_R, L_F, 18.0)
        pts.append(s[:2].copy())
    pts = np.array(pts)
    # fit a circle through the trajectory: distance to its centre is constant
    cx, cy = -radius * math.sin(beta), radius * math.cos(beta)
    r = np.hypot(pts[:, 0] - cx, pts[:, 1] - cy)
    np.testing.assert_allclose(r, radius, rtol=5e-3)


def test_summary_counts():
    def mk(over, contact, lost, brake):
        return {
            "overridden": over,
            "takeover_ms": 0 if over else None,
            "contact": contact,
            "min_distance_m": 1.0,
            "progress_lost_m": lost,
            "hardest_braking_mps2": brake,
        }

    pairs = [
        {
            "log": "l",
            "ego": 1,
            "other": 2,
            "log_contact": True,
            "monitors": {
                "full": mk(True, False, 5.0, 4.0),
                "prediction": mk(True, True, 1.0, 1.0),
                "negotiation": mk(False, False, None, None),
            },
        },
        {
            "log": "l",
            "ego": 3,
            "other": 4,
            "log_contact": False,
            "monitors": {
                "full": mk(True, False, 3.0, 5.0),
                "prediction": mk(False, False, None, None),
                "negotiation": mk(False, False, None, None),
            },
        },
    ]
    s = summarise_closed_loop(pairs)
    assert s["monitors"]["full"] == {
        "overridden": 2,
        "contact_avoided": 2,
        "log_contacts": 1,
        "log_contacts_avoided": 1,
        "mean_progress_lost_m": 4.0,
        "hardest_braking_mps2": 5.0,
    }
    assert s["monitors"]["prediction"]["log_contacts_avoided"] == 0
    assert s["monitors"]["negotiation"]["mean_progress_lost_m"] is None
    assert "log_contact" not in s["pairs"][0]
