"""Batched lookup of BRT values and gradients in a memory-mapped cache: :class:`BRTSet`.

A union of entries is the minimum of their values (Algorithm 1), with the gradient of the
minimising entry. The CPU path is the compiled kernel of ``lookup_kernel`` reading straight from
the memory maps; the torch path copies the entries to a device once. States outside the grid are
clamped onto it and reported with ``in_grid=False``; whether such a state is safe is
``brt_cache.fallback.outside_grid_safe``'s call (docs/DESIGN.md §2).
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from nabrt.brt_cache.cache import (
    CacheError,
    cache_dir,
    cache_params,
    entry_ids,
    families_from_params,
    verify_cache,
)
from nabrt.brt_cache.grid import Grid
from nabrt.brt_cache.lattice import Lattice
from nabrt.brt_cache.lookup_kernel import (
    EPS_INDEX,
    KernelView,
    LookupResult,
    interpolate,
)

if TYPE_CHECKING:
    from nabrt.common.config import Config

__all__ = ["BRTSet", "LookupResult", "interpolate", "safety_control"]

_EPS = EPS_INDEX


def _check_sets(entry_sets: Sequence[Sequence[str]]) -> list[tuple[str, ...]]:
    sets = [tuple(s) for s in entry_sets]
    if not sets or any(len(s) == 0 for s in sets):
        raise ValueError("every entry set needs at least one entry")
    return sets


class BRTSet:
    """An opened, verified BRT cache: ``cache_id``, ``lattice``, ``entries`` (ids), ``grid``, ``manifest``."""

    def __init__(self, directory: Path, manifest: dict[str, Any]) -> None:
        self.directory = Path(directory)
        self.manifest = manifest
        self.params = manifest["params"]
        self.cache_id: str = manifest["cache_id"]
        self.lattice = Lattice.from_params(self.params["lattice"])
        self.grid = Grid.from_dict(self.params["grid"])
        # the lattice's entries, then the profile-band families' (``families``; None without them)
        self.families = families_from_params(self.params)
        self.entries: tuple[str, ...] = tuple(entry_ids(self.params))
        self._arrays: dict[str, np.ndarray] = {}
        self._flat: dict[str, np.ndarray] = {}
        for e in self.entries:
            arr = np.load(self.directory / manifest["entries"][e]["file"], mmap_mode="r", allow_pickle=False)
            if arr.shape != self.grid.shape:
                raise CacheError(
                    f"BRT cache {directory}: entry {e!r} has shape {arr.shape}, grid is {self.grid.shape}"
                )
            if arr.dtype not in (np.float16, np.float32) or not arr.flags.c_contiguous:
                raise CacheError(
                    f"BRT cache {directory}: entry {e!r} is {arr.dtype}, "
                    f"{'' if arr.flags.c_contiguous else 'not C-ordered, '}expected float16 or float32"
                )
            self._arrays[e] = arr
            self._flat[e] = arr.reshape(-1)
        if len({a.dtype for a in self._arrays.values()}) > 1:
            raise CacheError(f"BRT cache {directory}: entries of more than one dtype")
        self._position = {e: k for k, e in enumerate(self.entries)}
        self._kernel_view = KernelView(self.grid, [self._arrays[e] for e in self.entries])
        self._torch: dict[tuple[str, str], Any] = {}

    @classmethod
    def open(cls, path_or_cfg: Any, verify: bool = True) -> BRTSet:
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

    def lookup(
        self, states: np.ndarray, entry_sets: Sequence[Sequence[str]], set_index: np.ndarray | None = None
    ) -> LookupResult:
        """V and grad V of the union (minimum) of ``entry_sets[set_index[i]]`` at ``states[i]`` (numpy)."""
        states = np.asarray(states, dtype=np.float64)
        if states.ndim != 2 or states.shape[1] != self.grid.ndim:
            raise ValueError(f"states must have shape (N, {self.grid.ndim}), got {states.shape}")
        n = len(states)
        sets = _check_sets(entry_sets)
        for s in sets:
            self._check_ids(s)
        if set_index is None:
            if len(sets) != 1:
                raise ValueError("set_index is required with more than one entry set")
            set_index = np.zeros(n, dtype=np.int64)
        set_index = np.asarray(set_index)
        if set_index.shape != (n,) or (n and (set_index.min() < 0 or set_index.max() >= len(sets))):
            raise ValueError("set_index must have one index per state into entry_sets")
        as_int = set_index.astype(np.int64)
        if not np.array_equal(as_int, set_index):
            raise ValueError("set_index must hold integers")
        set_start = np.zeros(len(sets) + 1, dtype=np.int64)
        set_start[1:] = np.cumsum([len(s) for s in sets])
        set_entries = np.array([self._position[e] for s in sets for e in s], dtype=np.int64)
        return self._kernel_view.run(states, set_start, set_entries, as_int)

    def lookup_torch(
        self, states, entry_sets: Sequence[Sequence[str]], set_index=None, device: str = "cpu"
    ) -> LookupResult:
        """The same as :meth:`lookup` in torch (entries copied to ``device`` once and kept)."""
        import torch

        dev = torch.device(device)
        s = torch.as_tensor(states, dtype=torch.float64, device=dev)
        if s.ndim != 2 or s.shape[1] != self.grid.ndim:
            raise ValueError(f"states must have shape (N, {self.grid.ndim}), got {tuple(s.shape)}")
        sets = _check_sets(entry_sets)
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
        strides = [int(np.prod(g.shape[k + 1 :])) for k in range(d)]
        corners = (
            torch.arange(2**d, device=dev)[:, None] >> torch.arange(d - 1, -1, -1, device=dev)[None]
        ) & 1
        index = torch.zeros((n, 2**d), dtype=torch.int64, device=dev)
        w = torch.ones((n, 2**d), dtype=torch.float32, device=dev)
        dw = torch.ones((n, d, 2**d), dtype=torch.float32, device=dev)
        for k in range(d):
            b = corners[:, k].bool()[None]
            index += torch.where(b, nxt[:, k : k + 1], base[:, k : k + 1]) * strides[k]
            wk = torch.where(b, frac[:, k : k + 1], 1.0 - frac[:, k : k + 1]).float()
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
            best_v: torch.Tensor | None = None
            best_c: torch.Tensor | None = None
            best_e = torch.zeros(rows.numel(), dtype=torch.int32, device=dev)
            for j, e in enumerate(ids):
                corner = self._torch_flat(e, dev)[idx].float()
                v = (w[rows] * corner).sum(1)
                if best_v is None or best_c is None:
                    best_v, best_c = v, corner
                else:
                    better = v < best_v
                    best_v = torch.where(better, v, best_v)
                    best_c = torch.where(better[:, None], corner, best_c)
                    best_e = torch.where(better, torch.full_like(best_e, j), best_e)
            assert best_v is not None and best_c is not None  # every id set holds at least one entry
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
    from nabrt.brt_cache.cache import read_manifest

    return read_manifest(Path(directory))


def safety_control(states: np.ndarray, gradients: np.ndarray, cfg: Config) -> np.ndarray:
    """The robot control (a_r, delta_f) maximising grad V · f (common.dynamics.optimal_control), (N,2)."""
    from nabrt.common.dynamics import optimal_control, robot_limits_from_config

    return optimal_control(
        np.asarray(states, dtype=np.float64),
        np.asarray(gradients, dtype=np.float64),
        robot_limits_from_config(cfg),
        cfg.car,
        v_max_mps=cfg.limits.v_max_mps,
    )
