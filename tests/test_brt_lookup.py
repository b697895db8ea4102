"""Lookup: the compiled kernel against a plain numpy statement of the semantics (random states, psi
wrap, out-of-grid, non-finite states, several entry sets, ties, float16 and float32 storage),
interpolation at nodes and on linear functions, unions, the out-of-grid bound."""

from __future__ import annotations

import itertools
import json
import math
import shutil

import numpy as np
import pytest
import torch

import nabrt.brt_cache.lookup_kernel as lookup_module
from nabrt.brt_cache.grid import Grid, relative_grid
from nabrt.brt_cache.lookup import BRTSet, interpolate, safety_control
from nabrt.common.config import load_config
from nabrt.common.dynamics import optimal_control, robot_limits_from_config

from brt_helpers import TINY, random_states

# the speed extent follows the configured speed box: random_states draws speeds up to limits.v_max_mps
GRID = relative_grid((7, 6, 8, 5, 4), 15.0, 10.0, load_config(env={}).limits.v_max_mps)


def reference(grid: Grid, arrays, states, sets, set_index):
    """The lookup semantics written out plainly (float64, one corner at a time): (values, grads, in_grid,
    entry_used, gap), gap being how far the runner-up entry is above the minimum (inf for one entry)."""
    s = np.asarray(states, dtype=np.float64)
    finite = np.all(np.isfinite(s), axis=1)
    s = np.where(np.isfinite(s), s, 0.0)
    n, d = s.shape
    lo_i, hi_i, frac = [], [], []
    in_grid = finite.copy()
    for k in range(d):
        m = grid.shape[k]
        p = (s[:, k] - grid.lo[k]) * (1.0 / grid.spacings[k])
        if grid.periodic[k]:
            p = np.mod(p, m)
            i = np.minimum(np.floor(p).astype(np.int64), m - 1)
            j = (i + 1) % m
        else:
            in_grid &= (p >= -1e-6) & (p <= m - 1 + 1e-6)
            p = np.clip(p, 0.0, m - 1)
            i = np.minimum(np.floor(p).astype(np.int64), m - 2)
            j = i + 1
        lo_i.append(i)
        hi_i.append(j)
        frac.append(p - i)
    vals = np.zeros((len(arrays), n))
    grads = np.zeros((len(arrays), n, d))
    for bits in itertools.product((0, 1), repeat=d):
        node = tuple(hi_i[k] if b else lo_i[k] for k, b in enumerate(bits))
        fac = [frac[k] if b else 1.0 - frac[k] for k, b in enumerate(bits)]
        for e, a in enumerate(arrays):
            c = np.asarray(a, dtype=np.float64)[node]
            vals[e] += np.prod(fac, axis=0) * c
            for k in range(d):
                dk = (1.0 if bits[k] else -1.0) / grid.spacings[k]
                grads[e, :, k] += (
                    np.prod([np.full(n, dk) if q == k else fac[q] for q in range(d)], axis=0) * c
                )
    out_v, out_g = np.empty(n), np.empty((n, d))
    used, gap = np.zeros(n, dtype=np.int64), np.full(n, np.inf)
    for k, ids in enumerate(sets):
        rows = np.nonzero(set_index == k)[0]
        v = vals[list(ids)][:, rows]
        best = np.argmin(v, axis=0)  # the first of equal minima
        out_v[rows] = v[best, np.arange(len(rows))]
        out_g[rows] = grads[list(ids)][:, rows][best, np.arange(len(rows))]
        used[rows] = best
        if len(ids) > 1:
            gap[rows] = np.sort(v, axis=0)[1] - out_v[rows]
    return out_v, out_g, in_grid, used, gap


def hard_states(rng, grid: Grid, n: int) -> np.ndarray:
    """Uniform states over the grid and 10% beyond it, psi over several turns, plus nodes, the exact
    ends, states just inside and outside the 1e-6 tolerance, and non-finite coordinates."""
    lo, hi = np.array(grid.lo), np.array(grid.hi)
    s = lo + rng.uniform(-0.1, 1.1, (n, 5)) * (hi - lo)
    s[:, 2] = rng.uniform(-4 * math.pi, 4 * math.pi, n)
    q = n // 8
    nodes = np.stack([rng.integers(0, m, q) for m in grid.shape], 1)
    s[:q] = lo + nodes * np.array(grid.spacings)
    dx = np.array(grid.spacings)
    for r, (k, side, eps) in enumerate(itertools.product((0, 1, 3, 4), (0, 1), (0.0, 5e-7, 2e-6))):
        row = s[q + r]
        row[k] = (hi[k] + eps * dx[k]) if side else (lo[k] - eps * dx[k])
    bad = rng.integers(q + 40, n, n // 50)
    s[bad, rng.integers(0, 5, len(bad))] = rng.choice([np.nan, np.inf, -np.inf], len(bad))
    return s


def assert_matches_reference(r, ref, v_tol=2e-5):
    v, g, ok, used, gap = ref
    scale = max(1.0, float(np.abs(v).max()))
    np.testing.assert_allclose(r.values, v, rtol=0, atol=v_tol * scale)
    assert np.array_equal(r.in_grid, ok)
    clear = gap > 1e-3 * scale  # a float32 sum may rank near-equal minima either way
    assert clear.mean() > 0.25  # (unions over many nested entries: the profile bands, the lattice)
    assert np.array_equal(r.entry_used[clear], used[clear])
    np.testing.assert_allclose(r.gradients[clear], g[clear], rtol=1e-4, atol=1e-4 * np.abs(g).max())


@pytest.fixture(scope="module")
def f16_cache(tiny_cache, tmp_path_factory):
    """A float16 copy of the tiny cache with random values, entry 1 an exact copy of entry 0 (ties)."""
    _, src = tiny_cache
    manifest = json.loads((src / "manifest.json").read_text())
    d = tmp_path_factory.mktemp("brt_f16")
    rng = np.random.default_rng(11)
    shape = tuple(manifest["params"]["grid"]["shape"])
    names = sorted(manifest["entries"])
    first = None
    for k, e in enumerate(names):
        rec = manifest["entries"][e]
        a = (rng.normal(size=shape) * 3.0).astype(np.float16) if k != 1 else first
        first = a if k == 0 else first
        np.save(d / rec["file"], a)
        rec["dtype"] = "float16"
    shutil.copy(src / "manifest.json", d / "manifest.json")
    return BRTSet(d, manifest), names


def test_kernel_matches_the_reference_semantics(tiny_cache, f16_cache):
    rng = np.random.default_rng(7)
    for brt in (BRTSet.open(tiny_cache[1]), f16_cache[0]):
        ids = brt.entries
        sets = [ids[:3], (ids[2],), ids, (ids[1], ids[0])]
        s = hard_states(rng, brt.grid, 4000)
        idx = rng.integers(0, len(sets), len(s)).astype(np.int32)
        r = brt.lookup(s, sets, idx)
        arrays = [np.asarray(brt.values(e), dtype=np.float32) for e in ids]
        pos = [[ids.index(e) for e in x] for x in sets]
        assert_matches_reference(r, reference(brt.grid, arrays, s, pos, idx))
        assert r.values.dtype == np.float32 and r.gradients.dtype == np.float32
        assert r.in_grid.dtype == np.bool_ and r.entry_used.dtype == np.int32
        assert np.all(np.isfinite(r.values)) and np.all(np.isfinite(r.gradients))


def test_ties_go_to_the_first_entry(f16_cache):
    brt, names = f16_cache
    twin_a, twin_b = names[0], names[1]  # equal arrays
    s = random_states(np.random.default_rng(8), 2000, load_config(env={}, overrides=TINY))
    sets = [(twin_a, twin_b), (twin_b, twin_a), ("full", "full"), (twin_b, twin_a, twin_b)]
    idx = np.arange(2000) % 4
    r = brt.lookup(s, sets, idx)
    assert np.all(r.entry_used == 0)
    for k, ids in enumerate(sets):
        one = brt.lookup(s[idx == k], [ids[:1]])
        assert np.array_equal(r.values[idx == k], one.values) and np.array_equal(
            r.gradients[idx == k], one.gradients
        )


def test_results_do_not_depend_on_the_visit_order(tiny_cache, monkeypatch):
    brt = BRTSet.open(tiny_cache[1])
    s = hard_states(np.random.default_rng(9), brt.grid, 5000)
    sets = [brt.entries[:4], ("full",)]
    idx = np.arange(5000) % 2
    a = brt.lookup(s, sets, idx)
    monkeypatch.setattr(lookup_module, "_BLOCK", 1)  # no reordering at all
    b = brt.lookup(s, sets, idx)
    for x, y in zip(
        (a.values, a.gradients, a.in_grid, a.entry_used), (b.values, b.gradients, b.in_grid, b.entry_used)
    ):
        assert np.array_equal(x, y)
    kv = brt._kernel_view
    order = lookup_module._visit_order(np.ascontiguousarray(s), kv.lo, kv.inv_dx, kv.shape, 1024)
    assert np.array_equal(np.sort(order), np.arange(5000))


def test_lookup_reads_the_memory_maps_without_copying(f16_cache):
    brt, _ = f16_cache
    for k, e in enumerate(brt.entries):
        mm = brt.values(e)
        assert isinstance(mm, np.memmap)
        view = brt._kernel_view.flats[k]
        assert np.shares_memory(view, mm) and view.ctypes.data == mm.ctypes.data


def test_huge_and_non_finite_states_never_crash(tiny_cache):
    brt = BRTSet.open(tiny_cache[1])
    # psi whose index overflows to inf cannot be wrapped (not in the grid); any other finite psi wraps
    s = np.array(
        [
            [0.0, 0.0, 1.7e308, 5.0, 5.0],
            [0.0, 0.0, -1.7e308, 5.0, 5.0],
            [1e308, -1e308, 0.0, 1e308, -1e308],
            [np.inf, np.nan, -np.inf, np.nan, np.inf],
            [0.0, 0.0, 1e17, 5.0, 5.0],
            [0.0, 0.0, -1e300, 5.0, 5.0],
        ]
    )
    r = brt.lookup(s, [brt.entries])
    assert r.in_grid.tolist() == [False, False, False, False, True, True]
    assert np.all(np.isfinite(r.values)) and np.all(np.isfinite(r.gradients))
    empty = brt.lookup(np.zeros((0, 5)), [("full",)])
    assert empty.values.shape == (0,) and empty.gradients.shape == (0, 5)


def test_interpolate_float16_at_nodes_and_against_the_reference():
    rng = np.random.default_rng(10)
    f = (rng.normal(size=GRID.shape) * 5).astype(np.float16)
    nodes = GRID.states().reshape(-1, 5)
    v, _, ok = interpolate(GRID, f, nodes)
    assert ok.all() and np.array_equal(v, f.astype(np.float32).reshape(-1))
    s = hard_states(rng, GRID, 3000)
    v, g, ok = interpolate(GRID, f, s)
    ref = reference(GRID, [f.astype(np.float32)], s, [[0]], np.zeros(len(s), dtype=np.int64))
    assert_matches_reference(
        type(
            "R",
            (),
            {"values": v, "gradients": g, "in_grid": ok, "entry_used": np.zeros(len(s), dtype=np.int32)},
        ),
        ref,
    )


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
    q = random_states(rng, 2000, load_config(env={}, overrides=TINY))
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
    q = random_states(rng, 500, load_config(env={}, overrides=TINY))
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
    s = np.array(
        [
            [0.0, 0.0, 0.0, 5.0, 5.0],
            [40.0, 0.0, 0.0, 5.0, 5.0],
            [0.0, 0.0, 0.0, 25.0, 5.0],
            [np.nan, 0.0, 0.0, 5.0, 5.0],
            [0.0, -10.5, 0.0, 5.0, 5.0],
        ]
    )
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
    with pytest.raises(ValueError):
        brt.lookup(s, [("full",), ("full",)])  # several sets need set_index
    with pytest.raises(ValueError):
        brt.lookup(s, [("full",), ("full",)], np.array([0.0, 0.5, 1.0]))
    with pytest.raises(ValueError):
        brt.lookup(s, [("full",)], np.zeros(2, dtype=np.int32))
    with pytest.raises(ValueError):
        interpolate(brt.grid, np.zeros((3, 3, 3, 3, 3), dtype=np.float32), s)
    wrapped_last = Grid(GRID.lo, GRID.hi, GRID.shape, (False, False, True, False, True))
    with pytest.raises(ValueError):
        interpolate(wrapped_last, np.zeros(GRID.shape, dtype=np.float32), s)


def test_safety_control_is_the_maximiser(tiny_cache):
    cfg, d = tiny_cache
    brt = BRTSet.open(d)
    s = random_states(np.random.default_rng(5), 200, cfg)
    r = brt.lookup(s, [("full",)])
    u = safety_control(s, r.gradients, cfg)
    ref = optimal_control(
        s,
        r.gradients.astype(np.float64),
        robot_limits_from_config(cfg),
        cfg.car,
        v_max_mps=cfg.limits.v_max_mps,
    )
    assert u.shape == (200, 2) and np.allclose(u, ref)
    assert np.all(np.abs(u[:, 1]) <= cfg.limits.delta_f_max_rad + 1e-9)
