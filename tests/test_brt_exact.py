"""Exact-solution test: all bounds zero make the game a pure advection with a closed-form BRT."""

from __future__ import annotations

import numpy as np
import pytest

from nabrt.brt_cache.exact import exact_advection_value, exact_check
from nabrt.brt_cache.grid import relative_grid


def test_exact_value_is_the_minimum_along_the_straight_motion():
    g = relative_grid((7, 7, 6, 4, 4), 15.0, 15.0, 18.0)
    V = exact_advection_value(g, 2.0, "disc", 3.0)
    Vb = exact_advection_value(g, 2.0, "box", n_samples=4001)
    s = g.states().reshape(-1, 5)
    rng = np.random.default_rng(0)
    for i in rng.integers(0, len(s), 50):
        x, y, psi, vr, vh = s[i]
        t = np.linspace(0, 2.0, 20001)
        px, py = x + t * (vh * np.cos(psi) - vr), y + t * vh * np.sin(psi)
        assert V.reshape(-1)[i] == pytest.approx(np.min(np.hypot(px, py)) - 3.0, abs=1e-3)
        qx, qy = np.abs(px) - 3.5, np.abs(py) - 1.5
        box = np.hypot(np.maximum(qx, 0), np.maximum(qy, 0)) + np.minimum(np.maximum(qx, qy), 0)
        assert Vb.reshape(-1)[i] == pytest.approx(box.min(), abs=2e-2)


@pytest.mark.parametrize(
    "accuracy,max_sign_wrong,min_ratio,max_ratio",
    [
        ("low", 0.03, 0.70, 1.0),  # first order shrinks the tube (not conservative)
        ("high", 0.015, 0.97, 1.20),  # WENO3/RK3: never much smaller, over-approximates on coarse grids
    ],
)
def test_solver_against_exact_solution(accuracy, max_sign_wrong, min_ratio, max_ratio):
    r = exact_check((21, 21, 6, 4, 4), accuracy, horizon_s=1.0, compile="off", threads=1)
    assert r["sign_disagreement"] <= max_sign_wrong, r
    assert min_ratio <= r["tube_size_ratio"] <= max_ratio, r


def test_first_order_converges():
    coarse = exact_check((11, 11, 6, 4, 4), "low", horizon_s=1.0, compile="off", threads=1)
    fine = exact_check((21, 21, 6, 4, 4), "low", horizon_s=1.0, compile="off", threads=1)
    assert fine["mean_abs_error_interior"] < 0.8 * coarse["mean_abs_error_interior"]
    assert fine["tube_size_ratio"] > coarse["tube_size_ratio"]
