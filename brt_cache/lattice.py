"""The finite set of human-bound BRTs the cache holds, and how an interval maps onto it.

Entries are named by string ids that travel on the wire and key the manifest:

* ``"full"`` — the full human bound (``limits.a_h_mps2`` and ``|omega_h| <= limits.omega_h_max_radps``),
  the baseline monitor's BRT and the fail-safe fallback of every other monitor;
* ``"a{lo:+.2f}:{hi:+.2f}"`` — a_h in [lo, hi] with ``|omega_h| <= omega_margin_radps``.

An interval is rounded *outward* onto the lattice (docs/DESIGN.md §1.6), so the entry's BRT always
contains the interval's own: never less conservative. Anything the lattice cannot cover
(an interval beyond the lattice, or an omega bound above the lattice margin) maps to ``"full"``.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from nabrt.common.config import Config

__all__ = ["FULL", "Lattice", "entry_id", "parse_entry_id"]

FULL = "full"
_EPS = 1e-9


def entry_id(a_lo: float, a_hi: float) -> str:
    """The id of the lattice entry for a_h in [a_lo, a_hi]."""
    return f"a{a_lo:+.2f}:{a_hi:+.2f}"


def parse_entry_id(entry: str) -> tuple[float, float] | None:
    """(a_lo, a_hi) of a lattice id, ``None`` for ``"full"``; ``ValueError`` for anything else."""
    if entry == FULL:
        return None
    if not entry.startswith("a") or ":" not in entry:
        raise ValueError(f"not a BRT entry id: {entry!r}")
    lo_text, hi_text = entry[1:].split(":", 1)
    try:
        lo, hi = float(lo_text), float(hi_text)
    except ValueError:
        raise ValueError(f"not a BRT entry id: {entry!r}") from None
    if not (math.isfinite(lo) and math.isfinite(hi) and lo <= hi):
        raise ValueError(f"not a BRT entry id: {entry!r}")
    return lo, hi


@dataclass(frozen=True)
class Lattice:
    """Interval ends ``a_points_mps2`` (ascending) and the omega margin shared by every lattice entry."""

    a_points_mps2: tuple[float, ...]
    omega_margin_radps: float
    full_a_mps2: tuple[float, float]
    full_omega_radps: float

    def __post_init__(self) -> None:
        pts = tuple(float(p) for p in self.a_points_mps2)
        if len(pts) < 2 or any(b <= a for a, b in itertools.pairwise(pts)):
            raise ValueError(f"lattice points must be at least two ascending values, got {pts}")
        object.__setattr__(self, "a_points_mps2", pts)

    @classmethod
    def from_config(cls, cfg: Config) -> Lattice:
        """Points from ``limits.a_h_mps2`` at ``cache.a_lattice_step_mps2`` spacing (both ends kept)."""
        lo, hi = cfg.limits.a_h_mps2
        step = cfg.cache.a_lattice_step_mps2
        n = math.floor((hi - lo) / step + _EPS)
        pts = [lo + i * step for i in range(n + 1)]
        if hi - pts[-1] > _EPS:
            pts.append(hi)
        return cls(
            tuple(round(p, 6) for p in pts),
            cfg.cache.omega_margin_radps,
            (float(lo), float(hi)),
            cfg.limits.omega_h_max_radps,
        )

    def entries(self) -> list[str]:
        """Every lattice entry (all lo < hi pairs of points) followed by ``"full"``."""
        pts = self.a_points_mps2
        ids = [entry_id(pts[i], pts[j]) for i in range(len(pts)) for j in range(i + 1, len(pts))]
        return ids + [FULL]

    def bounds(self, entry: str) -> tuple[tuple[float, float], float]:
        """((a_lo, a_hi), omega_max) of an entry."""
        parsed = parse_entry_id(entry)
        if parsed is None:
            return self.full_a_mps2, self.full_omega_radps
        return parsed, self.omega_margin_radps

    def round_outward(self, a_lo: float, a_hi: float, omega_max: float = 0.0) -> str:
        """The smallest lattice entry containing a_h in [a_lo, a_hi], |omega| <= omega_max; else ``"full"``."""
        if not (math.isfinite(a_lo) and math.isfinite(a_hi) and math.isfinite(omega_max)) or a_lo > a_hi:
            return FULL
        if omega_max > self.omega_margin_radps + _EPS:
            return FULL
        pts = np.asarray(self.a_points_mps2)
        if a_lo < pts[0] - _EPS or a_hi > pts[-1] + _EPS:
            return FULL
        i = int(np.searchsorted(pts, a_lo + _EPS, side="right") - 1)
        j = int(np.searchsorted(pts, a_hi - _EPS, side="left"))
        i = max(i, 0)
        j = min(j, len(pts) - 1)
        if j <= i:  # a degenerate interval on a point: widen by one cell, staying inside the lattice
            if j + 1 < len(pts):
                j = i + 1
            else:
                i = j - 1
        return entry_id(pts[i], pts[j])
