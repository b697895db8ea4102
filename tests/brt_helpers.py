"""Shared helpers of the brt_cache tests: a tiny configuration (its cache, built once per session, is the
``tiny_cache`` fixture of conftest.py)."""

from __future__ import annotations

import math

import numpy as np

from nabrt.common.config import load_config

TINY = {
    "grid.shape": [9, 9, 8, 5, 5],
    "grid.extent_x_m": 15.0,  # the tests' states and expectations are written for this domain
    "grid.extent_y_m": 10.0,
    "cache.a_lattice_step_mps2": 4.0,
    "cache.omega_levels_radps": [0.5],  # one omega level: 4 entries (the lattice's axes: test_lattice.py)
    "solver.accuracy": "low",
    "solver.compile": "off",
    "solver.threads": 1,
}


def tiny_config(root, **extra):
    """A configuration with the tiny grid whose cache lives under ``root``."""
    return load_config(env={}, overrides={**TINY, "cache.dir": str(root), **extra})


def random_states(rng: np.random.Generator, n: int, cfg) -> np.ndarray:
    ex, ey, vm = cfg.grid.extent_x_m, cfg.grid.extent_y_m, cfg.limits.v_max_mps
    return np.stack(
        [
            rng.uniform(-ex, ex, n),
            rng.uniform(-ey, ey, n),
            rng.uniform(-math.pi, math.pi, n),
            rng.uniform(0, vm, n),
            rng.uniform(0, vm, n),
        ],
        -1,
    )
