"""The finite set of human-bound BRTs the cache holds, and how a bound maps onto it.

Entries are named by string ids that travel on the wire and key the manifest:

* ``"full"`` — the full human bound (``limits.a_h_mps2`` and ``|omega_h| <= limits.omega_h_max_radps``),
  the baseline monitor's BRT and the fail-safe fallback of every other monitor;
* ``"a{lo:+.2f}:{hi:+.2f}"`` — a_h in [lo, hi] with ``|omega_h| <=`` the default omega level
  (``cache.omega_margin_radps``; the form every older cache and caller uses);
* ``"a{lo:+.2f}:{hi:+.2f}w{omega:.2f}"`` — the same with ``|omega_h| <= omega`` (another level of
  ``cache.omega_levels_radps``).

A bound is rounded *outward* onto the lattice on both axes (docs/DESIGN.md §1.6): the acceleration
interval onto the smallest cell of ``a_points_mps2`` that contains it, the heading-rate bound onto
the smallest omega level at or above it, so the entry's BRT always contains the bound's own: never
less conservative. Anything the lattice cannot cover (an interval beyond the lattice, or an omega
bound above the top level) maps to ``"full"``.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

if TYPE_CHECKING:
    from nabrt.common.config import Config

__all__ = ["FULL", "Lattice", "entry_id", "parse_entry", "parse_entry_id"]

FULL = "full"
_EPS = 1e-9


def entry_id(a_lo: float, a_hi: float, omega: float | None = None) -> str:
    """The id of the lattice entry for a_h in [a_lo, a_hi] (``omega`` None: the default omega level)."""
    base = f"a{a_lo:+.2f}:{a_hi:+.2f}"
    return base if omega is None else f"{base}w{omega:.2f}"


def parse_entry(entry: str) -> tuple[float, float, float | None] | None:
    """(a_lo, a_hi, omega) of a lattice id (omega None: the default level), ``None`` for ``"full"``;
    ``ValueError`` for anything else."""
    if entry == FULL:
        return None
    if not isinstance(entry, str) or not entry.startswith("a") or ":" not in entry:
        raise ValueError(f"not a BRT entry id: {entry!r}")
    body, _, omega_text = entry[1:].partition("w")
    lo_text, hi_text = body.split(":", 1)
    try:
        lo, hi = float(lo_text), float(hi_text)
        omega = float(omega_text) if omega_text else None
    except ValueError:
        raise ValueError(f"not a BRT entry id: {entry!r}") from None
    if not (math.isfinite(lo) and math.isfinite(hi) and lo <= hi):
        raise ValueError(f"not a BRT entry id: {entry!r}")
    if omega is not None and not (math.isfinite(omega) and omega >= 0.0):
        raise ValueError(f"not a BRT entry id: {entry!r}")
    return lo, hi, omega


def parse_entry_id(entry: str) -> tuple[float, float] | None:
    """(a_lo, a_hi) of a lattice id (any omega level), ``None`` for ``"full"``; ``ValueError`` else."""
    parsed = parse_entry(entry)
    return None if parsed is None else (parsed[0], parsed[1])


@dataclass(frozen=True)
class Lattice:
    """Interval ends ``a_points_mps2`` (ascending) times omega levels ``omega_levels_radps``
    (ascending; empty = only ``omega_margin_radps``, the default level, which is always a level)."""

    a_points_mps2: tuple[float, ...]
    omega_margin_radps: float
    full_a_mps2: tuple[float, float]
    full_omega_radps: float
    omega_levels_radps: tuple[float, ...] = ()

    def __post_init__(self) -> None:
        pts = tuple(float(p) for p in self.a_points_mps2)
        if len(pts) < 2 or any(b <= a for a, b in itertools.pairwise(pts)):
            raise ValueError(f"lattice points must be at least two ascending values, got {pts}")
        object.__setattr__(self, "a_points_mps2", pts)
        w0 = float(self.omega_margin_radps)
        if not (math.isfinite(w0) and w0 >= 0.0):
            raise ValueError(f"omega margin must be finite and >= 0, got {w0}")
        levels = sorted({round(float(w), 2) for w in self.omega_levels_radps} | {round(w0, 2)})
        if any(not math.isfinite(w) or w < 0.0 for w in levels):
            raise ValueError(f"omega levels must be finite and >= 0, got {self.omega_levels_radps}")
        if abs(round(w0, 2) - w0) > _EPS:
            raise ValueError(f"omega margin {w0} must have at most two decimals (it names entries)")
        object.__setattr__(self, "omega_levels_radps", tuple(levels))

    @classmethod
    def from_config(cls, cfg: Config) -> Lattice:
        """Points from ``limits.a_h_mps2`` at ``cache.a_lattice_step_mps2`` spacing (both ends kept),
        omega levels ``cache.omega_levels_radps`` (at most the full bound) plus ``cache.omega_margin_radps``."""
        lo, hi = cfg.limits.a_h_mps2
        step = cfg.cache.a_lattice_step_mps2
        n = math.floor((hi - lo) / step + _EPS)
        pts = [lo + i * step for i in range(n + 1)]
        if hi - pts[-1] > _EPS:
            pts.append(hi)
        full_w = cfg.limits.omega_h_max_radps
        levels = tuple(w for w in cfg.cache.omega_levels_radps if w < full_w - _EPS)
        return cls(
            tuple(round(p, 6) for p in pts),
            cfg.cache.omega_margin_radps,
            (float(lo), float(hi)),
            full_w,
            levels,
        )

    def to_params(self) -> dict[str, Any]:
        """The manifest's ``lattice`` record (omega levels only when there are others than the default,
        so a single-level lattice keeps the cache id it had before the omega axis existed)."""
        p: dict[str, Any] = {
            "a_points_mps2": list(self.a_points_mps2),
            "omega_margin_radps": self.omega_margin_radps,
            "full_a_mps2": list(self.full_a_mps2),
            "full_omega_radps": self.full_omega_radps,
        }
        if self.omega_levels_radps != (round(self.omega_margin_radps, 2),):
            p["omega_levels_radps"] = list(self.omega_levels_radps)
        return p

    @classmethod
    def from_params(cls, p: dict[str, Any]) -> Lattice:
        """Inverse of :meth:`to_params` (a manifest without omega levels is a single-level lattice)."""
        return cls(
            tuple(p["a_points_mps2"]),
            p["omega_margin_radps"],
            tuple(p["full_a_mps2"]),
            p["full_omega_radps"],
            tuple(p.get("omega_levels_radps", ())),
        )

    def _omega_tag(self, w: float) -> float | None:
        return None if abs(w - self.omega_margin_radps) <= _EPS else w

    def entries(self) -> list[str]:
        """Every lattice entry (all lo < hi pairs of points at every omega level, the default level
        first) followed by ``"full"``."""
        pts = self.a_points_mps2
        pairs = [(pts[i], pts[j]) for i in range(len(pts)) for j in range(i + 1, len(pts))]
        order = [self.omega_margin_radps] + [
            w for w in self.omega_levels_radps if abs(w - self.omega_margin_radps) > _EPS
        ]
        ids = [entry_id(lo, hi, self._omega_tag(w)) for w in order for lo, hi in pairs]
        return ids + [FULL]

    def bounds(self, entry: str) -> tuple[tuple[float, float], float]:
        """((a_lo, a_hi), omega_max) of an entry: its own omega level."""
        parsed = parse_entry(entry)
        if parsed is None:
            return self.full_a_mps2, self.full_omega_radps
        lo, hi, w = parsed
        return (lo, hi), (self.omega_margin_radps if w is None else w)

    def round_omega(self, omega_max: float) -> float | None:
        """The smallest omega level >= ``omega_max`` (``None``: above the top level, or not finite)."""
        if not math.isfinite(omega_max):
            return None
        for w in self.omega_levels_radps:
            if omega_max <= w + _EPS:
                return w
        return None

    def round_outward(self, a_lo: float, a_hi: float, omega_max: float = 0.0) -> str:
        """The smallest lattice entry containing a_h in [a_lo, a_hi], |omega| <= omega_max; else ``"full"``."""
        if not (math.isfinite(a_lo) and math.isfinite(a_hi) and math.isfinite(omega_max)) or a_lo > a_hi:
            return FULL
        w = self.round_omega(abs(omega_max))
        if w is None:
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
        return entry_id(pts[i], pts[j], self._omega_tag(w))
