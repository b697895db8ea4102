"""Batched lookup of BRT values and gradients in a memory-mapped cache.

V at a state is the multilinear interpolant of the 2^5 surrounding nodes (psi wrapped onto the
periodic grid), its gradient the interpolant's exact derivative. A union of entries is the
minimum of their values (Algorithm 1), with the gradient of the minimising entry. The numpy path
reads straight from the memory map (no copy; all workers on a machine share the page cache); the
torch path copies the entries to a device once.

States outside the grid are clamped onto it for the interpolation and reported with
``in_grid=False``; whether such a state is safe is :func:`outside_grid_safe`'s call (DESIGN.md §2).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from brt_cache.cache import CacheError, cache_dir, cache_params, verify_cache
from brt_cache.grid import Grid
from brt_cache.lattice import Lattice

__all__ = ["BRTSet", "LookupResult", "interpolate", "outside_grid_safe", "safety_control", "collision_size_m"]

_EPS = 1e-6
_CHUNK = 16384  # states per block: keeps the (block, 32) weight arrays in cache


@dataclass(frozen=True)
class LookupResult:
    """``values`` (N,), ``gradients`` (N,5), ``in_grid`` (N,) bool, ``entry_used`` (N,) int32 (index into the set)."""

    values: Any
    gradients: Any
    in_grid: Any
    entry_used: Any


class _Stencil:
    """Cell corner indices and multilinear weights of a block of states (shared by every entry).

    Corner-major layout, (2**d, n), so that every numpy loop runs over the states (long, contiguous
    inner loops). Corner order: dimension 0 slowest. The gradient weights of dimension k are the
    weights with that dimension's factor (1-f, f) replaced by (-1/dx, +1/dx).
    """

    def __init__(self, grid: Grid, states: np.ndarray) -> None:
        n, d = states.shape
        shape = grid.shape
        in_grid = np.ones(n, dtype=bool)
        strides = [int(np.prod(shape[k + 1:])) for k in range(d)]
        idx = np.zeros((1, n), dtype=np.int64)
        factors = []
        for k in range(d):
            p = (states[:, k] - grid.lo[k]) * (1.0 / grid.spacings[k])
            if grid.periodic[k]:
                p = np.mod(p, shape[k])
                i = np.minimum(p.astype(np.int64), shape[k] - 1)
                j = i + 1
                j[j == shape[k]] = 0
            else:
                in_grid &= (p >= -_EPS) & (p <= shape[k] - 1 + _EPS)
                np.clip(p, 0.0, shape[k] - 1, out=p)
                i = np.minimum(p.astype(np.int64), shape[k] - 2)
                j = i + 1
            f = (p - i).astype(np.float32)
            ik = np.stack([i * strides[k], j * strides[k]])  # (2, n)
            idx = (idx[:, None, :] + ik[None, :, :]).reshape(-1, n)
            factors.append(np.stack([1.0 - f, f]))
        self.index = idx
        self.factors = factors
        self.inv_dx = [np.float32(1.0 / s) for s in grid.spacings]
        self.weights = self._product(None)
        self.in_grid = in_grid

    def _product(self, replace: int | None, rows=None) -> np.ndarray:
        out = None
        for k, wk in enumerate(self.factors):
            if rows is not None:
                wk = wk[:, rows]
            if k == replace:
                wk = np.broadcast_to(np.array([[-self.inv_dx[k]], [self.inv_dx[k]]], dtype=np.float32), wk.shape)
            out = wk if out is None else (out[:, None, :] * wk[None, :, :]).reshape(-1, wk.shape[-1])
        return out

    def gradient(self, corners: np.ndarray, rows=None) -> np.ndarray:
        """Exact gradient of the multilinear interpolant from corner values (2**d, m).

        For dimension k: the corner differences along k, weighted by the product of the other
        dimensions' factors (prefix and suffix products, shared by all k), over dx_k.
        """
        f = [wk if rows is None else wk[:, rows] for wk in self.factors]
        d = len(f)
        m = corners.shape[1]
        prefix = [np.ones((1, m), dtype=np.float32)]
        for k in range(d - 1):
            prefix.append((prefix[-1][:, None, :] * f[k][None, :, :]).reshape(-1, m))
        suffix = [np.ones((1, m), dtype=np.float32)] * d
        for k in range(d - 1, 0, -1):
            suffix[k - 1] = (f[k][:, None, :] * suffix[k][None, :, :]).reshape(-1, m)
        out = np.empty((m, d), dtype=np.float32)
        for k in range(d):
            C = corners.reshape(2 ** k, 2, 2 ** (d - 1 - k), m)
            diff = C[:, 1] - C[:, 0]
            out[:, k] = np.einsum("am,bm,abm->m", prefix[k], suffix[k], diff, optimize=False) * self.inv_dx[k]
        return out


def interpolate(grid: Grid, values: np.ndarray, states: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Multilinear value, exact gradient of the interpolant and in-grid flag of one array at ``states`` (N, d)."""
    states = np.asarray(states, dtype=np.float64)
    flat = np.asarray(values).reshape(-1) if not isinstance(values, np.memmap) else values.reshape(-1)
    if values.shape != grid.shape:
        raise ValueError(f"values shape {values.shape} does not match the grid {grid.shape}")
    st = _Stencil(grid, np.where(np.isfinite(states), states, 0.0))
    corner = np.take(flat, st.index).astype(np.float32, copy=False)
    v = np.einsum("cm,cm->m", st.weights, corner)
    return v, st.gradient(corner), st.in_grid & np.all(np.isfinite(states), axis=1)


class BRTSet:
    """An opened, verified BRT cache: ``cache_id``, ``lattice``, ``entries`` (ids), ``grid``, ``manifest``."""

    def __init__(self, directory: Path, manifest: dict[str, Any]) -> None:
        self.directory = Path(directory)
        self.manifest = manifest
        self.params = manifest["params"]
        self.cache_id: str = manifest["cache_id"]
        p = self.params["lattice"]
        self.lattice = Lattice(tuple(p["a_points_mps2"]), p["omega_margin_radps"], tuple(p["full_a_mps2"]),
                               p["full_omega_radps"])
        self.grid = Grid.from_dict(self.params["grid"])
        self.entries: tuple[str, ...] = tuple(self.lattice.entries())
        self._arrays: dict[str, np.ndarray] = {}
        self._flat: dict[str, np.ndarray] = {}
        for e in self.entries:
            arr = np.load(self.directory / manifest["entries"][e]["file"], mmap_mode="r", allow_pickle=False)
            if arr.shape != self.grid.shape:
                raise CacheError(f"BRT cache {directory}: entry {e!r} has shape {arr.shape}, grid is {self.grid.shape}")
            self._arrays[e] = arr
            self._flat[e] = arr.reshape(-1)
        self._torch: dict[tuple[str, str], Any] = {}

    @classmethod
    def open(cls, path_or_cfg: Any, verify: bool = True) -> "BRTSet":
        """Open a cache directory (or the configured cache of a ``Config``), verifying checksums and parameters."""
        if hasattr(path_or_cfg, "cache_root"):
            directory = cache_dir(path_or_cfg)
            params = cache_params(path_or_cfg)
        else:
            directory, params = Path(path_or_cfg), None
        manifest = verify_cache(directory, params) if verify else _read(directory)
        return cls(directory, manifest)

    def values(self, entry: str) -> np.ndarray:
        """The memory-mapped value array of one entry (read-only)."""
        self._check_ids([entry])
        return self._arrays[entry]

    def _check_ids(self, ids: Sequence[str]) -> None:
        for e in ids:
            if e not in self._arrays:
                raise KeyError(f"unknown BRT entry {e!r} in cache {self.cache_id}")

    def lookup(self, states: np.ndarray, entry_sets: Sequence[Sequence[str]], set_index: np.ndarray | None = None
               ) -> LookupResult:
        """V and grad V of the union (minimum) of ``entry_sets[set_index[i]]`` at ``states[i]`` (numpy)."""
        states = np.asarray(states, dtype=np.float64)
        if states.ndim != 2 or states.shape[1] != self.grid.ndim:
            raise ValueError(f"states must have shape (N, {self.grid.ndim}), got {states.shape}")
        n = len(states)
        sets = [tuple(s) for s in entry_sets]
        if not sets or any(len(s) == 0 for s in sets):
            raise ValueError("every entry set needs at least one entry")
        for s in sets:
            self._check_ids(s)
        if set_index is None:
            if len(sets) != 1:
                raise ValueError("set_index is required with more than one entry set")
            set_index = np.zeros(n, dtype=np.int32)
        set_index = np.asarray(set_index)
        if set_index.shape != (n,) or (n and (set_index.min() < 0 or set_index.max() >= len(sets))):
            raise ValueError("set_index must have one index per state into entry_sets")
        values = np.empty(n, dtype=np.float32)
        grads = np.empty((n, self.grid.ndim), dtype=np.float32)
        used = np.zeros(n, dtype=np.int32)
        in_grid = np.empty(n, dtype=bool)
        clean = np.where(np.isfinite(states), states, 0.0)
        chunk = max(1024, min(_CHUNK, (1 << 22) // max(1, max(len(s) for s in sets))))
        for a in range(0, n, chunk):
            b = min(n, a + chunk)
            self._lookup_chunk(clean[a:b], sets, set_index[a:b], values[a:b], grads[a:b], used[a:b], in_grid[a:b])
        in_grid &= np.all(np.isfinite(states), axis=1)
        return LookupResult(values, grads, in_grid, used)

    def _lookup_chunk(self, states, sets, set_index, values, grads, used, in_grid) -> None:
        st = _Stencil(self.grid, states)
        in_grid[:] = st.in_grid
        for k, ids in enumerate(sets):
            if len(sets) > 1:
                rows = np.nonzero(set_index == k)[0]
                if len(rows) == 0:
                    continue
                idx, w = st.index[:, rows], st.weights[:, rows]
            else:
                rows = slice(None)
                idx, w = st.index, st.weights
            m = idx.shape[1]
            best_v = None
            best_e = np.zeros(m, dtype=np.int32)
            corners = np.empty((len(ids),) + idx.shape, dtype=np.float32)  # every entry's corners
            for j, e in enumerate(ids):
                flat = self._flat[e]
                if flat.dtype == np.float32:
                    np.take(flat, idx, out=corners[j])  # gathered straight from the memory map
                else:
                    corners[j] = np.take(flat, idx)
                v = np.einsum("cm,cm->m", w, corners[j])
                if best_v is None:
                    best_v = v
                else:
                    better = v < best_v
                    np.copyto(best_v, v, where=better)
                    best_e[better] = j
            # the minimiser's corners, for its gradient
            best_c = corners[0] if len(ids) == 1 else corners[best_e, :, np.arange(m)].T
            values[rows] = best_v
            grads[rows] = st.gradient(best_c, None if isinstance(rows, slice) else rows)
            used[rows] = best_e

    def lookup_torch(self, states, entry_sets: Sequence[Sequence[str]], set_index=None, device: str = "cpu"
                     ) -> LookupResult:
        """The same as :meth:`lookup` in torch (entries copied to ``device`` once and kept)."""
        import torch

        dev = torch.device(device)
        s = torch.as_tensor(states, dtype=torch.float64, device=dev)
        if s.ndim != 2 or s.shape[1] != self.grid.ndim:
            raise ValueError(f"states must have shape (N, {self.grid.ndim}), got {tuple(s.shape)}")
        sets = [tuple(x) for x in entry_sets]
        if not sets or any(len(x) == 0 for x in sets):
            raise ValueError("every entry set needs at least one entry")
        for x in sets:
            self._check_ids(x)
        n = s.shape[0]
        if set_index is None:
            if len(sets) != 1:
                raise ValueError("set_index is required with more than one entry set")
            set_index = torch.zeros(n, dtype=torch.int64, device=dev)
        set_index = torch.as_tensor(set_index, device=dev).long()
        if set_index.shape != (n,) or (n and (int(set_index.min()) < 0 or int(set_index.max()) >= len(sets))):
            raise ValueError("set_index must have one index per state into entry_sets")
        g = self.grid
        d = g.ndim
        lo = torch.tensor(g.lo, dtype=torch.float64, device=dev)
        sp = torch.tensor(g.spacings, dtype=torch.float64, device=dev)
        shape = torch.tensor(g.shape, dtype=torch.int64, device=dev)
        finite = torch.isfinite(s).all(dim=1)
        pos = (torch.where(torch.isfinite(s), s, torch.zeros_like(s)) - lo) / sp
        in_grid = finite.clone()
        base = torch.empty((n, d), dtype=torch.int64, device=dev)
        nxt = torch.empty_like(base)
        frac = torch.empty((n, d), dtype=torch.float64, device=dev)
        for k in range(d):
            p = pos[:, k]
            if g.periodic[k]:
                p = torch.remainder(p, g.shape[k])
                i = torch.clamp(torch.floor(p).long(), max=g.shape[k] - 1)
                base[:, k], nxt[:, k], frac[:, k] = i, (i + 1) % g.shape[k], p - i
            else:
                in_grid &= (p >= -_EPS) & (p <= g.shape[k] - 1 + _EPS)
                p = torch.clamp(p, 0.0, g.shape[k] - 1)
                i = torch.clamp(torch.floor(p).long(), max=g.shape[k] - 2)
                base[:, k], nxt[:, k], frac[:, k] = i, i + 1, p - i
        strides = [int(np.prod(g.shape[k + 1:])) for k in range(d)]
        corners = (torch.arange(2 ** d, device=dev)[:, None] >> torch.arange(d - 1, -1, -1, device=dev)[None]) & 1
        index = torch.zeros((n, 2 ** d), dtype=torch.int64, device=dev)
        w = torch.ones((n, 2 ** d), dtype=torch.float32, device=dev)
        dw = torch.ones((n, d, 2 ** d), dtype=torch.float32, device=dev)
        for k in range(d):
            b = corners[:, k].bool()[None]
            index += torch.where(b, nxt[:, k:k + 1], base[:, k:k + 1]) * strides[k]
            wk = torch.where(b, frac[:, k:k + 1], 1.0 - frac[:, k:k + 1]).float()
            dk = torch.where(b, 1.0, -1.0).float() / float(sp[k])
            for j in range(d):
                dw[:, j] *= dk if j == k else wk
            w *= wk
        values = torch.empty(n, dtype=torch.float32, device=dev)
        grads = torch.empty((n, d), dtype=torch.float32, device=dev)
        used = torch.zeros(n, dtype=torch.int32, device=dev)
        for k, ids in enumerate(sets):
            rows = torch.nonzero(set_index == k).flatten()
            if rows.numel() == 0:
                continue
            idx = index[rows]
            best_v = best_c = None
            best_e = torch.zeros(rows.numel(), dtype=torch.int32, device=dev)
            for j, e in enumerate(ids):
                corner = self._torch_flat(e, dev)[idx].float()
                v = (w[rows] * corner).sum(1)
                if best_v is None:
                    best_v, best_c = v, corner
                else:
                    better = v < best_v
                    best_v = torch.where(better, v, best_v)
                    best_c = torch.where(better[:, None], corner, best_c)
                    best_e = torch.where(better, torch.full_like(best_e, j), best_e)
            values[rows] = best_v
            grads[rows] = torch.einsum("mdc,mc->md", dw[rows], best_c)
            used[rows] = best_e
        return LookupResult(values, grads, in_grid, used)

    def _torch_flat(self, entry: str, dev):
        import torch

        key = (entry, str(dev))
        if key not in self._torch:
            self._torch[key] = torch.from_numpy(np.array(self._flat[entry])).to(dev)
        return self._torch[key]


def _read(directory: Path) -> dict[str, Any]:
    from brt_cache.cache import read_manifest

    return read_manifest(Path(directory))


def collision_size_m(cfg) -> float:
    """Largest centre distance at which the collision set can be reached (cars: the sum of the two
    boxes' half-diagonals; box: its circumradius; disc: its radius)."""
    from brt_cache.solver import target_reach_m, target_spec

    return target_reach_m(target_spec(cfg.car))


def outside_grid_safe(states: np.ndarray, cfg) -> np.ndarray:
    """DESIGN.md §2: True where the centre distance minus the collision size exceeds the most the two
    cars can close within the horizon, each at its own speed with its maximal acceleration
    (distance between the cars is frame-invariant, so each car's path length bounds the change).
    Non-finite states are never safe.
    """
    s = np.asarray(states, dtype=np.float64)
    if s.ndim != 2 or s.shape[1] != 5:
        raise ValueError(f"states must have shape (N, 5), got {s.shape}")
    T = float(cfg.grid.horizon_s)
    a_r = max(float(cfg.limits.a_r_mps2[1]), 0.0)
    a_h = max(float(cfg.limits.a_h_mps2[1]), 0.0)
    with np.errstate(invalid="ignore"):
        dist = np.hypot(s[:, 0], s[:, 1])
        close = (np.abs(s[:, 3]) * T + 0.5 * a_r * T * T) + (np.abs(s[:, 4]) * T + 0.5 * a_h * T * T)
        safe = dist - collision_size_m(cfg) > close
    return safe & np.all(np.isfinite(s), axis=1)


def safety_control(states: np.ndarray, gradients: np.ndarray, cfg) -> np.ndarray:
    """The robot control (a_r, delta_f) maximising grad V · f (common.dynamics.optimal_control), (N,2)."""
    from common.dynamics import optimal_control, robot_limits_from_config

    return optimal_control(np.asarray(states, dtype=np.float64), np.asarray(gradients, dtype=np.float64),
                           robot_limits_from_config(cfg), cfg.car, v_max_mps=cfg.limits.v_max_mps)
