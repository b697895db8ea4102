"""What can be proven about a state the BRT grid does not cover (docs/DESIGN.md §2).

Outside the grid there is no value to look up, so a state is safe only where a bound proves that
no human input within the monitor's bound can bring the two boxes into contact within the horizon.
The proof used here: the distance between the cars' centres shrinks by at most the sum of the two
path lengths (it is frame-invariant, whatever either car steers), so the state is safe when

    distance - collision_size  >  robot path while braking  +  longest human path,

where the robot brakes as hard as it can (one strategy open to it: the BRT's robot maximises, so a
strategy that avoids contact against every human input proves V >= 0) and the human accelerates
at the top of the monitor's acceleration bound (the physical limit for the full BRT; the chosen
entries' upper end for the prediction-based and negotiation-aware BRTs, which assume exactly that
bound inside the grid too). Speeds saturate at [0, v_max] as in the solver.

This is tighter than letting both cars close at full acceleration (the first design's wording;
docs/DESIGN.md §2 states this bound) and still a proof: a state it calls safe is outside the BRT of
the monitor's own model.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import numpy as np

if TYPE_CHECKING:
    from nabrt.common.config import Config

__all__ = ["collision_size_m", "outside_grid_safe", "saturated_path_m"]


def collision_size_m(cfg: Config) -> float:
    """Largest centre distance at which the collision set can be reached (cars: the sum of the two
    boxes' half-diagonals; box: its circumradius; disc: its radius)."""
    from nabrt.brt_cache.targets import target_reach_m, target_spec

    return target_reach_m(target_spec(cfg.car))


def saturated_path_m(v0_mps: Any, a_mps2: Any, horizon_s: float, v_max_mps: float) -> np.ndarray:
    """Path length over ``horizon_s`` at constant acceleration ``a`` from speed ``v0``, the speed held
    in [0, v_max] (a car that reaches 0 stops, one that reaches v_max cruises).

    With ``a`` the top of a car's acceleration bound this is the longest path it can drive; with
    ``a`` its hardest braking, the path of an emergency stop.
    """
    v0 = np.clip(np.asarray(v0_mps, dtype=np.float64), 0.0, v_max_mps)
    a = np.broadcast_to(np.asarray(a_mps2, dtype=np.float64), v0.shape)
    T = float(horizon_s)
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        # time until the speed hits the bound it is heading for (inf when it never does)
        t_sat = np.where(a > 0, (v_max_mps - v0) / a, np.where(a < 0, v0 / -a, np.inf))
        t1 = np.minimum(t_sat, T)
        v1 = v0 + a * t1
        path = v0 * t1 + 0.5 * a * t1 * t1 + v1 * (T - t1)  # v1 is v_max or 0 once saturated
    return np.maximum(path, 0.0)


def outside_grid_safe(states: np.ndarray, cfg: Config, a_h_max_mps2: Any = None) -> np.ndarray:
    """True where the distance bound proves a Cartesian state ``(x_rel, y_rel, psi_rel, v_r, v_h)``
    safe for a human whose acceleration is at most ``a_h_max_mps2`` (scalar or per state; default:
    the physical limit ``limits.a_h_mps2[1]``). Non-finite states and bounds are never safe.
    """
    s = np.asarray(states, dtype=np.float64)
    if s.ndim != 2 or s.shape[1] != 5:
        raise ValueError(f"states must have shape (N, 5), got {s.shape}")
    T = float(cfg.grid.horizon_s)
    v_max = float(cfg.limits.v_max_mps)
    a_h = float(cfg.limits.a_h_mps2[1]) if a_h_max_mps2 is None else a_h_max_mps2
    a_h = np.broadcast_to(np.asarray(a_h, dtype=np.float64), (len(s),))
    finite = np.all(np.isfinite(s), axis=1) & np.isfinite(a_h)
    s = np.where(np.isfinite(s), s, 0.0)
    brake = float(cfg.limits.a_r_mps2[0])
    close = saturated_path_m(np.abs(s[:, 3]), brake, T, v_max) + saturated_path_m(
        np.abs(s[:, 4]), np.where(np.isfinite(a_h), a_h, 0.0), T, v_max
    )
    safe = np.hypot(s[:, 0], s[:, 1]) - collision_size_m(cfg) > close
    return safe & finite
