"""Named configuration profiles of the BRT cache.

``small``: the default grid and scheme (41x29x16x9x9 over ±30 x ±20 m, WENO3/RK3) with a coarser
2 m/s^2 lattice (11 entries instead of 37) — for evaluations. ``demo``: the same with a 4 m/s^2
lattice (4 entries: [-5, -1], [-1, 3], [-5, 3] and full) — what ``nabrt demo`` and the end-to-end
tests build. Measured on the shared 2-core VM at load 1.5–2.8 with the fused CPU kernel
(benchmarks/bench_solver_build.py): the demo cache in 37–77 s (119 s on the previous torch path), the
small one in 138 s; about 12 s of solve per entry, so about 8 minutes for the default (estimated). A first-order coarse grid builds faster but its tube is far too small (a stopped
car 8 m ahead of an ego at 10 m/s came out safe), so no profile trades the scheme away.
"""

from __future__ import annotations

from typing import Any

__all__ = ["PROFILES", "demo_overrides", "small_overrides"]


def small_overrides() -> dict[str, Any]:
    """Config overrides of the small cache profile (evaluations on a 2-core machine)."""
    return {
        "cache.a_lattice_step_mps2": 2.0,
        "solver.accuracy": "high",
        "solver.compile": "auto",
    }


def demo_overrides() -> dict[str, Any]:
    """Config overrides of the demo cache profile (``nabrt demo``, end-to-end tests)."""
    return {**small_overrides(), "cache.a_lattice_step_mps2": 4.0}


PROFILES = {"small": small_overrides, "demo": demo_overrides}
