"""Lookup: interpolation at nodes and on linear functions, unions, psi wrapping, the out-of-grid bound."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from brt_cache.grid import relative_grid
from brt_cache.lookup import BRTSet, collision_size_m, interpolate, outside_grid_safe, safety_control
from brt_helpers import random_states, tiny_cache  # noqa: F401  (fixture)
from common.config import load_config
from common.dynamics import optimal_control, robot_limits_from_config

GRID = relative_grid((7, 6, 8, 5, 4), 15.0, 10.0, 18.0)


def test_lookup_at_nodes_returns_node_values(tiny_cache):
    cfg, d = tiny_cache
    brt = BRTSet.open(d)
    states = brt.grid.states().reshape(-1, 5)
    for e in ("full", brt.entries[0]):
        r = brt.lookup(states, [(e,)])
        assert np.array_equal(r.values, np.asarray(brt.values(e)).reshape(-1))
        assert r.in_grid.all() and np.all(r.entry_used == 0)


def test_interpolation_is_exact_on_linear_functions():
    rng = np.random.default_rng(0)
    c = rng.normal(size=5)
    c[2] = 0.0
    s = GRID.states()
    f = (s @ c).astype(np.float32) + 1.5
    q = random_states(rng, 2000, load_config(env={}))
    v, g, ok = interpolate(GRID, f, q)
    assert ok.all()
    assert np.allclose(v, q @ c + 1.5, atol=1e-4)
    assert np.allclose(g, np.broadcast_to(c, g.shape), atol=1e-4)
    # linear in psi inside the cells that do not wrap
    c2 = np.array([0.0, 0.0, 2.0, 0.0, 0.0])
    f2 = (s @ c2).astype(np.float32)
    q2 = q.copy()
    q2[:, 2] = rng.uniform(-math.pi, math.pi - GRID.spacings[2], len(q2))
    v2, g2, _ = interpolate(GRID, f2, q2)
    assert np.allclose(v2, 2.0 * q2[:, 2], atol=1e-4) and np.allclose(g2[:, 2], 2.0, atol=1e-4)


def test_gradient_matches_finite_differences_of_the_interpolant():
    rng = np.random.default_rng(1)
    f = rng.normal(size=GRID.shape).astype(np.float32)
    q = random_states(rng, 500, load_config(env={}))
    q[:, [0, 1, 3, 4]] *= 0.9  # stay inside the grid for the +-eps probes
    q[:, 3:] += 0.5
    _, g, _ = interpolate(GRID, f, q)
    eps = 1e-4
    for k in range(5):
        e = np.zeros(5)
        e[k] = eps
        fd = (interpolate(GRID, f, q + e)[0] - interpolate(GRID, f, q - e)[0]) / (2 * eps)
        frac = ((q[:, k] - GRID.lo[k]) / GRID.spacings[k]) % 1.0
        away = (frac > 0.01) & (frac < 0.99)  # not on a cell face, where the derivative jumps
        assert np.allclose(g[away, k], fd[away], atol=2e-2, rtol=1e-2)


def test_psi_is_wrapped(tiny_cache):
    cfg, d = tiny_cache
    brt = BRTSet.open(d)
    rng = np.random.default_rng(2)
    s = random_states(rng, 500, cfg)
    a = brt.lookup(s, [("full",)])
    for shift in (2 * math.pi, -4 * math.pi):
        b = brt.lookup(s + np.array([0, 0, shift, 0, 0]), [("full",)])
        assert np.allclose(a.values, b.values, atol=1e-4) and np.allclose(a.gradients, b.gradients, atol=1e-3)


def test_union_is_the_minimum_with_the_minimisers_gradient(tiny_cache):
    cfg, d = tiny_cache
    brt = BRTSet.open(d)
    rng = np.random.default_rng(3)
    s = random_states(rng, 3000, cfg)
    ids = brt.entries[:3]
    singles = [brt.lookup(s, [(e,)]) for e in ids]
    sets = [ids, (ids[0],), ids[1:]]
    idx = rng.integers(0, 3, len(s)).astype(np.int32)
    r = brt.lookup(s, sets, idx)
    for k, ids_k in enumerate(sets):
        rows = idx == k
        vals = np.stack([singles[ids.index(e)].values[rows] for e in ids_k])
        assert np.allclose(r.values[rows], vals.min(0))
        best = vals.argmin(0)
        assert np.array_equal(r.entry_used[rows], best)
        grads = np.stack([singles[ids.index(e)].gradients[rows] for e in ids_k])
        assert np.allclose(r.gradients[rows], grads[best, np.arange(rows.sum())], atol=1e-5)


def test_torch_lookup_matches_numpy(tiny_cache):
    cfg, d = tiny_cache
    brt = BRTSet.open(d)
    s = random_states(np.random.default_rng(4), 1000, cfg)
    sets = [brt.entries[:2], ("full",)]
    idx = (np.arange(1000) % 2).astype(np.int32)
    a = brt.lookup(s, sets, idx)
    b = brt.lookup_torch(torch.as_tensor(s), sets, torch.as_tensor(idx))
    assert np.allclose(a.values, b.values.numpy(), atol=1e-5)
    assert np.allclose(a.gradients, b.gradients.numpy(), atol=1e-4)
    assert np.array_equal(a.in_grid, b.in_grid.numpy()) and np.array_equal(a.entry_used, b.entry_used.numpy())


def test_out_of_grid_states_are_flagged(tiny_cache):
    cfg, d = tiny_cache
    brt = BRTSet.open(d)
    s = np.array([[0.0, 0.0, 0.0, 5.0, 5.0], [40.0, 0.0, 0.0, 5.0, 5.0], [0.0, 0.0, 0.0, 25.0, 5.0],
                  [np.nan, 0.0, 0.0, 5.0, 5.0], [0.0, -10.5, 0.0, 5.0, 5.0]])
    r = brt.lookup(s, [("full",)])
    assert r.in_grid.tolist() == [True, False, False, False, False]
    assert np.all(np.isfinite(r.values))


def test_bad_lookup_requests_are_refused(tiny_cache):
    _, d = tiny_cache
    brt = BRTSet.open(d)
    s = np.zeros((3, 5))
    with pytest.raises(KeyError):
        brt.lookup(s, [("a+9.00:+9.50",)])
    with pytest.raises(ValueError):
        brt.lookup(np.zeros((3, 4)), [("full",)])
    with pytest.raises(ValueError):
        brt.lookup(s, [("full",), ("full",)], np.array([0, 1, 2]))
    with pytest.raises(ValueError):
        brt.lookup(s, [()])


def test_outside_grid_bound():
    cfg = load_config(env={})
    T = cfg.grid.horizon_s
    far_slow = [60.0, 0.0, 0.0, 1.0, 1.0]
    near_fast = [20.0, 0.0, math.pi, 18.0, 18.0]
    s = np.array([far_slow, near_fast, [np.inf, 0, 0, 0, 0], [0.0, 200.0, 0.0, 30.0, 30.0]])
    safe = outside_grid_safe(s, cfg)
    assert safe.tolist() == [True, False, False, True]
    # the bound is tight at the edge: distance - size == the most the cars close
    size = collision_size_m(cfg)
    assert size == pytest.approx(math.hypot(4.6, 2.1))  # the two default 4.6 m x 2.1 m boxes
    close = 2 * (10.0 * T + 0.5 * 3.0 * T * T)
    edge = np.array([[size + close - 1e-6, 0, 0, 10.0, 10.0], [size + close + 1e-6, 0, 0, 10.0, 10.0]])
    assert outside_grid_safe(edge, cfg).tolist() == [False, True]


def test_safety_control_is_the_maximiser(tiny_cache):
    cfg, d = tiny_cache
    brt = BRTSet.open(d)
    s = random_states(np.random.default_rng(5), 200, cfg)
    r = brt.lookup(s, [("full",)])
    u = safety_control(s, r.gradients, cfg)
    ref = optimal_control(s, r.gradients.astype(np.float64), robot_limits_from_config(cfg), cfg.car,
                          v_max_mps=cfg.limits.v_max_mps)
    assert u.shape == (200, 2) and np.allclose(u, ref)
    assert np.all(np.abs(u[:, 1]) <= cfg.limits.delta_f_max_rad + 1e-9)
