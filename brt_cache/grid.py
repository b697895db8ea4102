"""The Cartesian grid a BRT lives on, with nodes placed as hj_reachability places them.

Non-periodic dimensions hold both ends (``linspace(lo, hi, n)``); a periodic dimension excludes
its upper end (``linspace(lo, hi, n, endpoint=False)``), so arrays of the two solvers compare node
for node.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from nabrt.common.config import Config

__all__ = ["Grid", "grid_from_config", "relative_grid"]


@dataclass(frozen=True)
class Grid:
    """Box ``[lo, hi]`` per dimension, ``shape`` nodes, ``periodic`` flags."""

    lo: tuple[float, ...]
    hi: tuple[float, ...]
    shape: tuple[int, ...]
    periodic: tuple[bool, ...]

    def __post_init__(self) -> None:
        n = len(self.shape)
        if not (len(self.lo) == len(self.hi) == len(self.periodic) == n):
            raise ValueError("grid lo, hi, shape and periodic must have the same length")
        for i, (a, b, m) in enumerate(zip(self.lo, self.hi, self.shape)):
            if not (math.isfinite(a) and math.isfinite(b) and b > a):
                raise ValueError(f"grid dimension {i}: need lo < hi, got [{a}, {b}]")
            if int(m) < 3:
                raise ValueError(f"grid dimension {i}: need at least 3 nodes, got {m}")
        object.__setattr__(self, "lo", tuple(float(v) for v in self.lo))
        object.__setattr__(self, "hi", tuple(float(v) for v in self.hi))
        object.__setattr__(self, "shape", tuple(int(v) for v in self.shape))
        object.__setattr__(self, "periodic", tuple(bool(v) for v in self.periodic))

    @property
    def ndim(self) -> int:
        return len(self.shape)

    @property
    def n_nodes(self) -> int:
        return int(np.prod(self.shape))

    @property
    def spacings(self) -> tuple[float, ...]:
        return tuple(
            (b - a) / (n if p else n - 1) for a, b, n, p in zip(self.lo, self.hi, self.shape, self.periodic)
        )

    def coordinate_vectors(self) -> list[np.ndarray]:
        """Node coordinates per dimension (float64)."""
        return [
            np.linspace(a, b, n, endpoint=not p)
            for a, b, n, p in zip(self.lo, self.hi, self.shape, self.periodic)
        ]

    def states(self) -> np.ndarray:
        """Every node's state, shape ``shape + (ndim,)`` (float64; only for small grids)."""
        return np.stack(np.meshgrid(*self.coordinate_vectors(), indexing="ij"), -1)

    def to_dict(self) -> dict:
        return {
            "lo": list(self.lo),
            "hi": list(self.hi),
            "shape": list(self.shape),
            "periodic": list(self.periodic),
        }

    @classmethod
    def from_dict(cls, d: dict) -> Grid:
        return cls(tuple(d["lo"]), tuple(d["hi"]), tuple(d["shape"]), tuple(d["periodic"]))


def relative_grid(shape, extent_x_m: float, extent_y_m: float, v_max_mps: float) -> Grid:
    """The 5-D grid over s = (x_rel, y_rel, psi_rel, v_r, v_h): x, y in [-extent, extent],
    psi in [-pi, pi) periodic, speeds in [0, v_max]."""
    shape = tuple(int(v) for v in shape)
    if len(shape) != 5:
        raise ValueError(f"the relative grid has 5 dimensions, got shape {shape}")
    return Grid(
        (-extent_x_m, -extent_y_m, -math.pi, 0.0, 0.0),
        (extent_x_m, extent_y_m, math.pi, v_max_mps, v_max_mps),
        shape,
        (False, False, True, False, False),
    )


def grid_from_config(cfg: Config) -> Grid:
    """The configured BRT grid (``grid.*`` and ``limits.v_max_mps``)."""
    return relative_grid(cfg.grid.shape, cfg.grid.extent_x_m, cfg.grid.extent_y_m, cfg.limits.v_max_mps)
