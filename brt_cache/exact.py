"""The exact-solution check: with every control and disturbance bound zero the relative dynamics are a
pure advection (psi, v_r, v_h constant; dx = v_h cos psi - v_r, dy = v_h sin psi), so the BRT value
is the minimum of l along the straight relative motion over [0, horizon]. Used by the tests, the
benchmark that chooses the default scheme, and the manifest's ``accuracy_check``.
"""

from __future__ import annotations

import math
import time
from typing import Any

import numpy as np

from nabrt.brt_cache.grid import Grid, relative_grid
from nabrt.common.dynamics import HumanBounds, RobotLimits

__all__ = ["exact_advection_value", "exact_check"]


def exact_advection_value(
    grid: Grid,
    horizon_s: float,
    target: str = "disc",
    radius_m: float = 3.0,
    half_length_m: float = 3.5,
    half_width_m: float = 1.5,
    n_samples: int = 2001,
) -> np.ndarray:
    """min over t in [0, T] of l(x + t*dx, y + t*dy) at every node (disc: closed form; box: dense in t)."""
    x, y, psi, vr, vh = np.meshgrid(*grid.coordinate_vectors(), indexing="ij", sparse=True)
    dx = vh * np.cos(psi) - vr
    dy = vh * np.sin(psi) + 0.0 * vr
    if target == "disc":
        vv = dx * dx + dy * dy
        with np.errstate(invalid="ignore", divide="ignore"):
            t = np.where(vv > 0, -(x * dx + y * dy) / np.where(vv > 0, vv, 1.0), 0.0)
        t = np.clip(t, 0.0, horizon_s)
        return np.sqrt((x + t * dx) ** 2 + (y + t * dy) ** 2) - radius_m
    best = np.full(np.broadcast_shapes(x.shape, y.shape, dx.shape), np.inf)
    for t in np.linspace(0.0, horizon_s, n_samples):
        px, py = np.abs(x + t * dx) - half_length_m, np.abs(y + t * dy) - half_width_m
        d = np.sqrt(np.maximum(px, 0) ** 2 + np.maximum(py, 0) ** 2) + np.minimum(np.maximum(px, py), 0.0)
        np.minimum(best, d, out=best)
    return best


def exact_check(
    shape,
    accuracy: str,
    horizon_s: float = 2.0,
    extent_m: float = 15.0,
    v_max_mps: float = 18.0,
    target: str = "disc",
    radius_m: float = 3.0,
    compile: str = "auto",
    threads: int = 0,
    device: str = "cpu",
    car: Any = (1.738, 1.058),
    extent_y_m: float | None = None,
    half_length_m: float = 3.5,
    half_width_m: float = 1.5,
    cfl: float = 0.75,
    backend: str = "auto",
) -> dict[str, Any]:
    """Solve the zero-bound problem and compare with the exact value: sign disagreement, tube size, errors."""
    from nabrt.brt_cache.solver import (
        ACCURACY,
        RelativeSystem,
        solve_brt,
        target_values,
    )

    class _Car:
        l_r_m, l_f_m = car

    grid = relative_grid(shape, extent_m, extent_m if extent_y_m is None else extent_y_m, v_max_mps)
    l_target = target_values(
        grid, target, radius_m=radius_m, half_length_m=half_length_m, half_width_m=half_width_m
    )
    system = RelativeSystem(
        grid, _Car, RobotLimits(0.0, 0.0, 0.0), [HumanBounds(0.0, 0.0, 0.0, 0.0)], v_max_mps
    )
    t0 = time.perf_counter()
    V, stats = solve_brt(
        system,
        l_target,
        horizon_s,
        ACCURACY[accuracy],
        compile=compile,
        threads=threads,
        device=device,
        cfl=cfl,
        backend=backend,
    )
    assert V is not None  # no on_chunk: the values are returned
    V = V[0]
    ex = exact_advection_value(grid, horizon_s, target, radius_m, half_length_m, half_width_m, n_samples=801)
    err = np.abs(V - ex)
    inner = err[2:-2, 2:-2]  # away from the extrapolated x, y boundary
    n_ex = int((ex < 0).sum())
    n_v = int((V < 0).sum())
    # Nodes on the exact zero level set (|ex| tiny: e.g. on the disc, or tangent motions) make the
    # strict sign count ill-conditioned; the "clear" figures leave out |ex| < 1% of the spacing.
    band = 0.01 * grid.spacings[0]
    clear_in, clear_out = ex < -band, ex > band
    return {
        "shape": list(shape),
        "accuracy": accuracy,
        "spacing_xy_m": grid.spacings[0],
        "target": target,
        "sign_disagreement": float(((V < 0) != (ex < 0)).mean()),
        "tube_size_ratio": n_v / max(1, n_ex),  # < 1: the numerical tube is smaller than the exact one
        "missed_unsafe_fraction": float(((V >= 0) & (ex < 0)).sum() / max(1, n_ex)),
        "missed_clear_unsafe_fraction": float(((V >= 0) & clear_in).sum() / max(1, int(clear_in.sum()))),
        "extra_clear_safe_fraction": float(((V < 0) & clear_out).sum() / max(1, n_ex)),
        "tube_size_ratio_clear": float(
            ((V < 0) & ~(~clear_in & ~clear_out)).sum() / max(1, int(clear_in.sum()))
        ),
        "max_abs_error": float(err.max()),
        "mean_abs_error": float(err.mean()),
        "max_abs_error_interior": float(inner.max()),
        "mean_abs_error_interior": float(inner.mean()),
        "steps": stats.steps,
        "backend": stats.backend,
        "wall_s": round(time.perf_counter() - t0, 2),
        "ns_per_node_step": stats.ns_per_node_step,
    }


_ = math
