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

The human's heading (issue 19, lever 1): the disc ignores where the human points. Under the
heading-rate bound |omega_h| <= w (``limits.omega_h_max_radps``, the physical limit, used for every
monitor: a prediction's or negotiation entry's omega level is relative to its predicted path, and
the physical limit about the human's current heading holds whatever path it follows) its heading is
within w s of its start at time s; a car that turns at w sweeps an arc, so its lateral reach at t is
about v (1 - cos w t) / w, far less than the disc's L_h. Relaxing the dynamics to speed
v(s) in [v_min(s), v_max(s)] (the saturated profiles at the bottom and top of the bound) and
heading theta(s) in [-w s, w s], each chosen independently at every instant (a superset of what the
human can do), the displacement's support function in the direction phi (relative to the heading) is

    h(phi, t) = integral_0^t max over v, theta of v cos(theta - phi) ds
              = integral_0^t (v_max(s) c(s) if c(s) >= 0 else v_min(s) c(s)) ds,
    c(s) = cos(max(|phi| - w s, 0)),

bounded from above by a Riemann sum with each sub-step's integrand at its worst end (c is
non-decreasing in s, v_max and v_min are monotone). For every direction d of a fixed set, every
human position in the piece has d . p <= d . start + max of h over the piece, and every robot
position d . q >= min over the segment, so the centre distance is at least their difference
(a separating-axis lower bound; the largest over the directions is used, beside the disc's).
Along a direction the two cars' boxes must be apart by the sum of their half-extents (the robot's
box keeps its heading; the human's is within psi +- w t_k+1), not by the circumscribed collision
size (the sum of the half-diagonals): a separating axis of the boxes
proves they do not touch (box and disc targets: the target's own half-extent), which lets a car
pass in the next lane. A piece is proven by the disc or by one direction, so every state the disc
proves is still proven. A human with a negative speed (not in the model) gets the disc only.
(A cone-and-disc sector polygon was tried first: the support bound proved every state it did.)
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING, Any

import numpy as np

if TYPE_CHECKING:
    from nabrt.common.config import Config

__all__ = ["band_top_speeds", "collision_size_m", "outside_grid_safe", "saturated_path_m"]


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


#: directions of the separating-axis (support) bound, and Riemann sub-steps per piece of its integral
_DIRECTIONS = 32
_SUBSTEPS = 8


def _fine_times(t: np.ndarray) -> np.ndarray:
    """The Riemann sub-steps' ends over the pieces ``t`` (K+1,): ``_SUBSTEPS`` per piece."""
    return np.linspace(float(t[0]), float(t[-1]), (len(t) - 1) * _SUBSTEPS + 1)


def band_top_speeds(
    v0: np.ndarray, a_top: np.ndarray, edges_s: np.ndarray, tf: np.ndarray, v_cap: np.ndarray
) -> np.ndarray:
    """(N, F+1) an upper bound of the speed at the times ``tf`` of a car starting at ``v0`` (N,)
    whose acceleration follows, below, a profile band's top: ``a_top`` (N, P) on the pieces
    ``edges_s`` (P+1,), the speed held in [0, ``v_cap``]. Each sub-step takes the largest top of the
    pieces it touches, and the clipped integrator is monotone in its input, so the speed of every
    acceleration under the top is below this one at every time (and between two times below the
    larger end: the speed is monotone over a sub-step)."""
    P = a_top.shape[1]
    first = np.clip(np.searchsorted(edges_s, tf[:-1], side="right") - 1, 0, P - 1)
    last = np.clip(np.searchsorted(edges_s, tf[1:], side="left") - 1, 0, P - 1)
    v = np.empty((len(v0), len(tf)))
    v[:, 0] = np.clip(v0, 0.0, v_cap)
    for j, dt in enumerate(np.diff(tf)):
        a = a_top[:, first[j] : max(last[j], first[j]) + 1].max(axis=1)
        v[:, j + 1] = np.clip(v[:, j] + a * dt, 0.0, v_cap)
    return v


def _support_by_piece(
    psi: np.ndarray,
    v0: np.ndarray,
    a_top: np.ndarray,
    a_bot: np.ndarray,
    v_cap: np.ndarray,
    w: float,
    t: np.ndarray,
    beta: np.ndarray,
    vmax: np.ndarray | None = None,
) -> np.ndarray:
    """(N, D, K) upper bounds, over each piece [t_k, t_k+1] of ``t`` (K+1,), of the support function
    of the human's displacement from its start in the robot-frame directions ``beta`` (D,), for
    headings ``psi`` (N,), speeds ``v0`` (N,) held in [0, ``v_cap``], accelerations in
    [``a_bot``, ``a_top``] (N,) and |omega| <= ``w`` (module docstring). ``vmax`` (N, F+1): an upper
    speed profile at :func:`_fine_times` instead of ``a_top``'s (a profile band's,
    :func:`band_top_speeds`)."""
    tf = _fine_times(t)
    k_pieces = len(t) - 1
    dt = np.diff(tf)  # (F,)

    def speed(a: np.ndarray) -> np.ndarray:  # (N, F+1) the saturated speed profile
        return np.clip(v0[:, None] + a[:, None] * tf[None, :], 0.0, v_cap[:, None])

    vmin = speed(a_bot)
    vmax = speed(a_top) if vmax is None else vmax
    vmax_sub = np.maximum(vmax[:, :-1], vmax[:, 1:])[:, None, :]  # (N, 1, F) worst end of each sub-step
    vmin_sub = np.minimum(vmin[:, :-1], vmin[:, 1:])[:, None, :]
    phi = np.abs((beta[None, :] - psi[:, None] + np.pi) % (2.0 * np.pi) - np.pi)  # (N, D) in [0, pi]
    c = np.cos(np.maximum(phi[:, :, None] - w * tf[None, None, 1:], 0.0))  # (N, D, F), at each end
    g = np.where(c >= 0.0, vmax_sub * c, vmin_sub * c)
    h = np.concatenate([np.zeros(g.shape[:2] + (1,)), np.cumsum(g * dt, axis=-1)], axis=-1)
    # the largest over each piece's fine times (h between two of them is below the larger end)
    return np.stack(
        [h[:, :, k * _SUBSTEPS : (k + 1) * _SUBSTEPS + 1].max(axis=-1) for k in range(k_pieces)],
        axis=-1,
    )


def _box_extent(half_len: float, half_wid: float, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """The largest half-extent, along a direction at angle gamma to a box's axis, of a box with
    these half sizes, over gamma in [lo, hi] (elementwise): f = l |cos| + w |sin| is unimodal on each
    quarter turn, at most hypot(l, w) at gamma* = +-atan2(w, l) (mod pi), so its maximum is at an end
    or at such a gamma* inside."""

    def f(g: np.ndarray) -> np.ndarray:
        return half_len * np.abs(np.cos(g)) + half_wid * np.abs(np.sin(g))

    top = math.hypot(half_len, half_wid)
    g_star = math.atan2(half_wid, half_len)
    out = np.maximum(f(lo), f(hi))
    for g0 in (g_star, math.pi - g_star):  # maximisers mod pi
        # is there an m with lo <= g0 + m pi <= hi?
        m = np.ceil((lo - g0) / math.pi)
        out = np.where(g0 + m * math.pi <= hi, top, out)
    return out


def outside_grid_safe(
    states: np.ndarray, cfg: Config, a_h_max_mps2: Any = None, band_edges_s: Any = None
) -> np.ndarray:
    """True where the certificate of the module docstring proves a Cartesian state ``(x_rel, y_rel,
    psi_rel, v_r, v_h)`` (the human's position in the robot's frame) safe for a human whose
    acceleration is at most ``a_h_max_mps2`` (scalar or per state; default: the physical limit
    ``limits.a_h_mps2[1]``) and whose heading rate is within ``limits.omega_h_max_radps``.
    With ``band_edges_s`` (P+1,) over the horizon, ``a_h_max_mps2`` is (N, P): a per-piece top (a
    profile band's upper end, issue 19), and the human's reach follows it (:func:`band_top_speeds`)
    instead of the top held throughout; a state the band's largest top held throughout proves is
    proven too (the band's Riemann sums are upper bounds, a little looser than that closed form).
    Non-finite states and bounds are never safe.
    """
    safe = _certificate(states, cfg, a_h_max_mps2, band_edges_s)
    if band_edges_s is not None:
        top = np.asarray(a_h_max_mps2, dtype=np.float64)
        held = np.where(np.isfinite(top).all(axis=1), top.max(axis=1), np.nan)
        safe |= _certificate(states, cfg, held, None)
    return safe


def _certificate(states: np.ndarray, cfg: Config, a_h_max_mps2: Any, band_edges_s: Any) -> np.ndarray:
    """:func:`outside_grid_safe` for one form of the top (constant, or a band's with its edges)."""
    s = np.asarray(states, dtype=np.float64)
    if s.ndim != 2 or s.shape[1] != 5:
        raise ValueError(f"states must have shape (N, 5), got {s.shape}")
    T = float(cfg.grid.horizon_s)
    v_max = float(cfg.limits.v_max_mps)
    band_top: np.ndarray | None = None
    edges = np.zeros(0)
    if band_edges_s is not None:
        edges = np.asarray(band_edges_s, dtype=np.float64).reshape(-1)
        band_top = np.asarray(a_h_max_mps2, dtype=np.float64)
        if band_top.shape != (len(s), len(edges) - 1) or len(edges) < 2:
            raise ValueError(f"a band top needs shape (N, P) for {len(edges)} edges, got {band_top.shape}")
        if abs(edges[0]) > 1e-9 or abs(edges[-1] - T) > 1e-9 or np.any(np.diff(edges) <= 0):
            raise ValueError(f"band edges must rise from 0 to the horizon {T} s")
        a_h = np.where(np.isfinite(band_top).all(axis=1), band_top.max(axis=1), np.nan)
    else:
        top = float(cfg.limits.a_h_mps2[1]) if a_h_max_mps2 is None else a_h_max_mps2
        a_h = np.broadcast_to(np.asarray(top, dtype=np.float64), (len(s),))
    finite = np.all(np.isfinite(s), axis=1) & np.isfinite(a_h)
    s = np.where(np.isfinite(s), s, 0.0)
    if len(s) == 0:
        return np.zeros(0, dtype=bool)
    x, y = s[:, 0], s[:, 1]
    v_r, v_h = np.abs(s[:, 3]), np.abs(s[:, 4])
    t = np.linspace(0.0, T, _PIECES + 1)
    v_cap_h = np.maximum(v_max, v_h)
    v_top: np.ndarray | None = None
    if band_top is None:
        reach_h = _paths_by(v_h, np.where(np.isfinite(a_h), a_h, 0.0), t[1:], v_cap_h)
    else:  # the band's top: an upper Riemann sum of its upper speed bound, at the pieces' ends
        tf = _fine_times(t)
        v_top = band_top_speeds(v_h, np.where(np.isfinite(band_top), band_top, 0.0), edges, tf, v_cap_h)
        run = np.concatenate(
            [np.zeros((len(s), 1)), np.cumsum(np.maximum(v_top[:, :-1], v_top[:, 1:]) * np.diff(tf), axis=1)],
            axis=1,
        )
        reach_h = run[:, _SUBSTEPS::_SUBSTEPS]
    size = collision_size_m(cfg)
    a_lo, a_hi = (float(a) for a in cfg.limits.a_r_mps2)
    strategies = sorted({a_lo, 0.0, a_hi} if a_lo <= 0.0 <= a_hi else {a_lo, a_hi})
    robot = [
        _paths_by(v_r, np.full(len(s), a_r), t, np.maximum(v_max, v_r)) for a_r in strategies
    ]  # (N, K+1) each, non-decreasing in t
    safe = np.zeros(len(s), dtype=bool)
    disc_gap = []
    for path_r in robot:
        lo, hi = path_r[:, :-1], path_r[:, 1:]
        # distance from the human's start to the robot's segment [lo, hi] on its x axis
        gap_x = np.maximum(np.maximum(lo - x[:, None], x[:, None] - hi), 0.0)
        g = np.hypot(gap_x, y[:, None]) - reach_h
        disc_gap.append(g)
        safe |= np.all(g > size, axis=1)
    # the support bound (separating axes), for the states the disc leaves unproven
    todo = np.flatnonzero(finite & ~safe & (s[:, 4] >= 0.0))
    w = float(cfg.limits.omega_h_max_radps)
    if not (len(todo) and math.isfinite(w) and w >= 0.0):
        return safe & finite
    beta = np.linspace(-np.pi, np.pi, _DIRECTIONS, endpoint=False)
    a_top = np.where(np.isfinite(a_h[todo]), a_h[todo], 0.0)
    a_low = np.minimum(float(cfg.limits.a_h_mps2[0]), a_top)
    sup = _support_by_piece(
        s[todo, 2], v_h[todo], a_top, a_low, v_cap_h[todo], w, t, beta, None if v_top is None else v_top[todo]
    )
    cb, sb = np.cos(beta), np.sin(beta)
    human_top = (x[todo, None] * cb[None, :] + y[todo, None] * sb[None, :])[:, :, None] + sup
    # what the projections must be apart along each direction for the collision set to be out of
    # reach (separating axes of the two boxes; for a box or disc target around the human's point,
    # that set's own half-extent)
    from nabrt.brt_cache.targets import target_spec

    spec = target_spec(cfg.car)
    if spec["kind"] == "cars":
        r_robot = 0.5 * (spec["ego_length_m"] * np.abs(cb) + spec["ego_width_m"] * np.abs(sb))
        turn = w * t[1:]  # the human's heading within psi +- w t_k+1 over the piece
        rel = beta[None, :, None] - s[todo, 2][:, None, None]  # direction relative to its heading
        r_human = _box_extent(
            0.5 * spec["other_length_m"], 0.5 * spec["other_width_m"], rel - turn, rel + turn
        )
        need = r_robot[None, :, None] + r_human  # (n, D, K)
    elif spec["kind"] == "box":
        need = (spec["half_length_m"] * np.abs(cb) + spec["half_width_m"] * np.abs(sb))[None, :, None]
    else:
        need = np.full((1, 1, 1), float(spec["radius_m"]))
    for path_r, g in zip(robot, disc_gap):
        lo, hi = path_r[todo, :-1], path_r[todo, 1:]
        robot_min = np.minimum(cb[None, :, None] * lo[:, None, :], cb[None, :, None] * hi[:, None, :])
        # margin > 0: the piece is proven (by the disc, or along one direction)
        margin = np.maximum(g[todo] - size, (robot_min - human_top - need).max(axis=1))
        safe[todo] |= np.all(margin > 0.0, axis=1)
    return safe & finite
