"""Named configuration profiles of the BRT cache.

``small``: the default grid and scheme (21x15x16x9x9, WENO3/RK3) with a coarser 2 m/s^2 lattice
(11 entries instead of 37), so it builds in a few minutes on a 2-core CPU — for the demo and the
end-to-end tests. A first-order coarse grid builds faster but its tube is far too small (a stopped
car 8 m ahead of an ego at 10 m/s came out safe), so no profile trades the scheme away.
"""

from __future__ import annotations

from typing import Any

__all__ = ["small_overrides", "PROFILES"]


def small_overrides() -> dict[str, Any]:
    """Config overrides of the small cache profile (demo, end-to-end tests)."""
    return {
        "cache.a_lattice_step_mps2": 2.0,
        "solver.accuracy": "high",
        "solver.compile": "auto",
    }


PROFILES = {"small": small_overrides}
