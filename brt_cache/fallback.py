"""What can be proven about a state the BRT grid does not cover (docs/DESIGN.md §2).

Outside the grid there is no value to look up, so a state is safe only where a bound proves that
no human input within the monitor's bound can bring the two boxes into contact within the horizon.

The proof (direction-aware, issue 19). The robot has simple strategies open to it: drive straight
(zero steering) at a constant acceleration, here its hardest braking, 0 and its top acceleration
(speeds saturated at [0, max(v_max, v)]). Under such a strategy its reference point moves along its
own heading by a known path s_r(t), so in the robot's frame at t = 0 it is at (s_r(t), 0). The human,
whatever it steers, stays within the disc of radius L_h(t) around its start, L_h(t) the longest path
it can drive by time t: accelerating at the top of the monitor's bound (the physical limit for the
full BRT; the chosen entries' upper end for the prediction-based and negotiation-aware BRTs, which
assume exactly that bound inside the grid too), its speed saturated at max(v_max, v_h) (a human
already faster than the grid's speed axis is not slowed by it). The state is safe when, for one of
the strategies, on every piece [t_k, t_k+1] of the horizon

    distance(human start, robot's segment over the piece) - L_h(t_k+1)  >  collision size,

which bounds the centre distance from below over the whole piece: a strategy that avoids contact
against every human input proves V >= 0, since the BRT's robot maximises. This sees direction: an
ego ahead and pulling away (accelerating) or a human behind a braking ego that cannot reach it is
proven safe, where the first design's bound (distance - collision size > robot braking path +
longest human path, which ignores where either car goes) flagged it. Every state that bound proved
is proven here too (the braking strategy, piece by piece, is never worse).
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


#: pieces of the horizon on which the certificate is checked (a finer split only tightens it)
_PIECES = 16


def _paths_by(v0: np.ndarray, a: np.ndarray, t: np.ndarray, v_cap: np.ndarray) -> np.ndarray:
    """(N, K) path lengths by the times ``t`` (K,) at constant accelerations ``a`` (N,) of either sign
    from speeds ``v0`` (N,), each speed held in [0, v_cap] (N,): with ``a`` the top of a car's bound,
    the longest path it can drive by each time."""
    v = v0[:, None]
    cap = v_cap[:, None]
    aa = a[:, None]
    tt = t[None, :]
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        t_sat = np.where(aa > 0, (cap - v) / aa, np.where(aa < 0, v / -aa, np.inf))
        t1 = np.minimum(t_sat, tt)
        v1 = v + aa * t1
        path = v * t1 + 0.5 * aa * t1 * t1 + v1 * (tt - t1)
    return np.maximum(path, 0.0)


def outside_grid_safe(states: np.ndarray, cfg: Config, a_h_max_mps2: Any = None) -> np.ndarray:
    """True where the certificate of the module docstring proves a Cartesian state ``(x_rel, y_rel,
    psi_rel, v_r, v_h)`` (the human's position in the robot's frame) safe for a human whose
    acceleration is at most ``a_h_max_mps2`` (scalar or per state; default: the physical limit
    ``limits.a_h_mps2[1]``). Non-finite states and bounds are never safe.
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
    if len(s) == 0:
        return np.zeros(0, dtype=bool)
    x, y = s[:, 0], s[:, 1]
    v_r, v_h = np.abs(s[:, 3]), np.abs(s[:, 4])
    t = np.linspace(0.0, T, _PIECES + 1)
    reach_h = _paths_by(v_h, np.where(np.isfinite(a_h), a_h, 0.0), t[1:], np.maximum(v_max, v_h))
    size = collision_size_m(cfg)
    safe = np.zeros(len(s), dtype=bool)
    a_lo, a_hi = (float(a) for a in cfg.limits.a_r_mps2)
    for a_r in sorted({a_lo, 0.0, a_hi} if a_lo <= 0.0 <= a_hi else {a_lo, a_hi}):
        path_r = _paths_by(
            v_r, np.full(len(s), a_r), t, np.maximum(v_max, v_r)
        )  # (N, K+1), non-decreasing in t
        lo, hi = path_r[:, :-1], path_r[:, 1:]
        # distance from the human's start to the robot's segment [lo, hi] on its x axis
        gap_x = np.maximum(np.maximum(lo - x[:, None], x[:, None] - hi), 0.0)
        dist = np.hypot(gap_x, y[:, None])
        safe |= np.all(dist - reach_h > size, axis=1)
    return safe & finite
