"""Named configuration profiles of the BRT cache.

``small``: a coarse grid and a 2 m/s^2 lattice that builds in seconds on a laptop CPU — for the
tests and the demo. Its numbers are not the shipped cache's accuracy (see the manifest's
``accuracy_check``); use the default profile for real verification.
"""

from __future__ import annotations

from typing import Any

__all__ = ["small_overrides", "PROFILES"]


def small_overrides() -> dict[str, Any]:
    """Config overrides of the small cache profile (tests, demo)."""
    return {
        "grid.shape": [17, 13, 10, 7, 7],
        "cache.a_lattice_step_mps2": 2.0,
        "solver.accuracy": "low",
        "solver.compile": "off",
        "solver.threads": 1,
    }


PROFILES = {"small": small_overrides}
