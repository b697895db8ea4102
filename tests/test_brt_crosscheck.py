"""Cross-check against hj_reachability 0.7.0 (extra ``crosscheck``): the same problems, node for node."""

from __future__ import annotations

import math

import numpy as np
import pytest

pytest.importorskip("hj_reachability")

from nabrt.brt_cache.grid import Grid, relative_grid
from nabrt.brt_cache.hj_reference import hj_solve_air3d, hj_solve_relative
from nabrt.brt_cache.solver import ACCURACY, Air3D, RelativeSystem, solve_brt, target_values
from nabrt.common.config import load_config
from nabrt.common.dynamics import HumanBounds, RobotLimits

pytestmark = pytest.mark.crosscheck


def test_relative_dynamics_first_order_matches_hj_reachability():
    shape, horizon = (15, 15, 9, 5, 5), 1.0
    Vh, _ = hj_solve_relative(shape, horizon, 15.0, 18.0, 3.0, "low")
    g = relative_grid(shape, 15.0, 15.0, 18.0)
    system = RelativeSystem(
        g, load_config(env={}).car, RobotLimits(-4, 2, 0.3), [HumanBounds(-4, 2, -0.4, 0.4)], 18.0
    )
    V, _ = solve_brt(
        system, target_values(g, "disc", radius_m=3.0), horizon, ACCURACY["low"], compile="off", threads=1
    )
    V = V[0]
    assert ((V < 0) == (Vh < 0)).mean() >= 0.99
    interior = np.abs(V - Vh)[2:-2, 2:-2, :, 1:-1, 1:-1]
    assert interior.max() < 1e-3
    assert np.abs(V - Vh).max() < 1e-2


def test_air3d_high_order_matches_hj_reachability():
    g = Grid((-6.0, -10.0, 0.0), (20.0, 10.0, 2 * math.pi), (31, 31, 21), (False, False, True))
    Vh = hj_solve_air3d(g.shape, 1.0, "high")
    s = g.states()
    target = np.sqrt(s[..., 0] ** 2 + s[..., 1] ** 2) - 5.0
    V, _ = solve_brt(Air3D(g), target, 1.0, ACCURACY["high"], compile="off", threads=1)
    V = V[0]
    assert ((V < 0) == (Vh < 0)).mean() >= 0.99
    assert np.abs(V - Vh)[2:-2, 2:-2].max() < 1e-3
