"""The game along paths (paper Sec. III-B, s_{t+1} = g(s_t, a^r_t, a^h_t)).

Each car moves along its own fixed path (the human: the predictor's most-likely path; the robot:
its current plan) by its longitudinal acceleration profile; the state of one car is its arc length
and speed, so *one car's rollout does not depend on the other car's controller*. That is what
makes the 200 x 200 game cheap: roll out each set once, ``(K, N+1)`` arc lengths per car, turn them
into 2-D positions by interpolation along the path, and only the interaction features (distance
between the cars at each time) are computed per controller pair, by broadcasting.

Discretisation (dt = ``negotiation.dt_s``, N = T / dt steps, times tau_n = n dt):
``v_{n+1} = clip(v_n + a(tau_n) dt, 0, v_max)``, ``s_{n+1} = s_n + (v_n + v_{n+1}) dt / 2``.
Beyond either end a path is extended along its end tangent, so a controller that drives farther
than the predicted path still has positions.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

__all__ = ["PathError", "Polyline", "rollout", "Rollout", "pair_interaction", "plan_rollout"]

_MIN_SEG_M = 1e-6


class PathError(ValueError):
    """A path that cannot carry a car: too short, not finite, or without a direction."""


@dataclass(frozen=True)
class Polyline:
    """A path by arc length: vertices ``xy`` (M, 2) with cumulative arc length ``s`` (M,)."""

    xy: np.ndarray
    s: np.ndarray

    @classmethod
    def from_xy(cls, xy: np.ndarray, heading_rad: float | None = None,
                min_length_m: float = 0.0) -> "Polyline":
        """Drop repeated points; a path with no length needs ``heading_rad`` (a stopped car)."""
        xy = np.asarray(xy, dtype=np.float64)
        if xy.ndim != 2 or xy.shape[1] != 2 or xy.shape[0] < 1:
            raise PathError(f"path must be an (N, 2) array with N >= 1, got shape {xy.shape}")
        if not np.all(np.isfinite(xy)):
            raise PathError("path contains NaN or inf")
        seg = np.hypot(*np.diff(xy, axis=0).T) if len(xy) > 1 else np.zeros(0)
        keep = np.concatenate([[True], seg > _MIN_SEG_M])
        pts = xy[keep]
        if len(pts) < 2:
            if heading_rad is None or not math.isfinite(heading_rad):
                raise PathError("path has no length and no heading to extend it along")
            pts = np.stack([pts[0], pts[0] + np.array([math.cos(heading_rad), math.sin(heading_rad)])])
            s = np.array([0.0, 1.0])
            return cls(pts, s)
        s = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(pts, axis=0).T))])
        if s[-1] < min_length_m and heading_rad is None:
            raise PathError(f"path is only {s[-1]:.3f} m long (need {min_length_m} m)")
        return cls(pts, s)

    @property
    def length_m(self) -> float:
        return float(self.s[-1])

    def positions(self, s: np.ndarray) -> np.ndarray:
        """(..., 2) positions at arc lengths ``s`` (any shape), linear beyond both ends."""
        s = np.asarray(s, dtype=np.float64)
        x = np.interp(s, self.s, self.xy[:, 0])
        y = np.interp(s, self.s, self.xy[:, 1])
        # extension along the end tangents
        d0 = (self.xy[1] - self.xy[0]) / (self.s[1] - self.s[0])
        d1 = (self.xy[-1] - self.xy[-2]) / (self.s[-1] - self.s[-2])
        before = np.minimum(s - self.s[0], 0.0)
        after = np.maximum(s - self.s[-1], 0.0)
        x = x + before * d0[0] + after * d1[0]
        y = y + before * d0[1] + after * d1[1]
        return np.stack([x, y], axis=-1)

    def project_s(self, p: np.ndarray) -> float:
        """Arc length of the path point closest to ``p`` (2,)."""
        a, b = self.xy[:-1], self.xy[1:]
        d = b - a
        L2 = np.maximum((d * d).sum(1), 1e-18)
        t = np.clip(((p - a) * d).sum(1) / L2, 0.0, 1.0)
        q = a + t[:, None] * d
        i = int(np.argmin(((q - p) ** 2).sum(1)))
        return float(self.s[i] + t[i] * math.sqrt(L2[i]))


@dataclass(frozen=True)
class Rollout:
    """K rollouts on the time grid: speeds ``v`` (K, N+1), effective accelerations ``a`` (K, N),
    arc lengths ``s`` (K, N+1) and positions ``xy`` (K, N+1, 2)."""

    v: np.ndarray
    a: np.ndarray
    s: np.ndarray
    xy: np.ndarray


def speed_profiles(v0_mps: np.ndarray, accel_mps2: np.ndarray, dt_s: float, v_max_mps: float
                   ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Speeds (R, N+1), arc lengths from the start (R, N+1) and effective accelerations (R, N).

    Rows are independent rollouts (any mix of cars and pairs), each from its own ``v0_mps[r]``.
    ``v_{n+1} = clip(v_n + a_n dt, 0, v_max)`` with only the lower clip active is a reflection at
    0: ``v = S - min(0, running min of S)`` with S the unclipped sum (exact, a single pass); the
    rare rows that then exceed v_max are redone with the two-sided clip step by step.
    """
    acc = np.asarray(accel_mps2, dtype=np.float64)
    R, n1 = acc.shape
    v0 = np.clip(np.broadcast_to(np.asarray(v0_mps, dtype=np.float64), (R,)), 0.0, v_max_mps)
    S = np.empty((R, n1))
    S[:, 0] = v0
    np.cumsum(acc[:, :-1] * dt_s, axis=1, out=S[:, 1:])
    S[:, 1:] += v0[:, None]
    v = S - np.minimum(np.minimum.accumulate(S, axis=1), 0.0)
    over = np.nonzero(v.max(axis=1) > v_max_mps)[0]
    if over.size:
        vo = v[over]
        vo[:, 0] = v0[over]
        for i in range(n1 - 1):
            vo[:, i + 1] = np.minimum(np.maximum(vo[:, i] + acc[over, i] * dt_s, 0.0), v_max_mps)
        v[over] = vo
    s = np.zeros((R, n1))
    np.cumsum(0.5 * (v[:, 1:] + v[:, :-1]) * dt_s, axis=1, out=s[:, 1:])
    return v, s, np.diff(v, axis=1) / dt_s


def rollout(path: Polyline, s0_m: float, v0_mps: float, accel_mps2: np.ndarray, dt_s: float,
            v_max_mps: float) -> Rollout:
    """Roll out every acceleration profile (K, N+1) from (s0, v0) along ``path``."""
    v, s, a = speed_profiles(np.full(np.shape(accel_mps2)[0], float(v0_mps)), accel_mps2, dt_s, v_max_mps)
    s = s + s0_m
    return Rollout(v=v, a=a, s=s, xy=path.positions(s))


def plan_rollout(times_s: np.ndarray, path_xy: np.ndarray, speed_mps: np.ndarray, n_steps: int,
                 dt_s: float, v_max_mps: float, heading_rad: float | None = None
                 ) -> tuple[Polyline, Rollout]:
    """The robot's plan as one rollout on the game's time grid, and the plan's path.

    The plan gives positions and speeds at ``times_s`` (seconds from now). Its arc length over time
    is the cumulative path length; times before the first or after the last sample continue at the
    end speeds (linear extension of the path), so a plan shorter than T is still usable. A plan
    standing still has no direction of its own: ``heading_rad`` (default +x) gives the one along
    which the robot's other controllers would move.
    """
    t = np.asarray(times_s, dtype=np.float64)
    xy = np.asarray(path_xy, dtype=np.float64)
    sp = np.asarray(speed_mps, dtype=np.float64)
    if t.ndim != 1 or xy.shape != (t.size, 2) or sp.shape != t.shape:
        raise PathError(f"plan arrays disagree: times {t.shape}, path {xy.shape}, speed {sp.shape}")
    if t.size < 2:
        raise PathError(f"plan needs at least 2 samples, got {t.size}")
    if not (np.all(np.isfinite(t)) and np.all(np.isfinite(xy)) and np.all(np.isfinite(sp))):
        raise PathError("plan contains NaN or inf")
    if np.any(np.diff(t) <= 0):
        raise PathError("plan times must be strictly increasing")
    if np.any(sp < -1e-6):
        raise PathError("plan speeds must be >= 0")
    seg = np.hypot(*np.diff(xy, axis=0).T)
    s_at = np.concatenate([[0.0], np.cumsum(seg)])
    if s_at[-1] <= _MIN_SEG_M:  # a standing plan: no direction needed, it never moves
        h = float(heading_rad) if heading_rad is not None and math.isfinite(heading_rad) else 0.0
        poly = Polyline(np.stack([xy[0], xy[0] + np.array([math.cos(h), math.sin(h)])]), np.array([0.0, 1.0]))
        s_grid = np.zeros(n_steps + 1)
    else:
        poly = Polyline.from_xy(xy)
        # arc length of each plan sample on the de-duplicated polyline is s_at (same cumulative sum)
        tau = np.arange(n_steps + 1) * dt_s
        s_grid = np.interp(tau, t, s_at)
        s_grid = s_grid + np.minimum(tau - t[0], 0.0) * sp[0] + np.maximum(tau - t[-1], 0.0) * sp[-1]
    tau = np.arange(n_steps + 1) * dt_s
    v_grid = np.clip(np.interp(tau, t, sp), 0.0, v_max_mps)
    ro = Rollout(v=v_grid[None, :], a=(np.diff(v_grid) / dt_s)[None, :], s=s_grid[None, :],
                 xy=poly.positions(s_grid)[None, :, :])
    return poly, ro


def pair_interaction(xy_h: np.ndarray, xy_r: np.ndarray, prox_radius_m: float,
                     collision_radius_m: float) -> tuple[np.ndarray, np.ndarray]:
    """Interaction features of every (human k, robot m) rollout pair, (K, M) each.

    proximity = mean over the grid times of ``max(0, 1 - d^2 / R^2)`` (R = ``prox_radius_m``);
    collision = 1 if the centres come within ``collision_radius_m`` (< R) at any grid time, else 0.

    Why it is fast: per time, ``R^2 - d^2 = (R^2 - |p_h|^2) + 2 p_h . p_r - |p_r|^2`` is one matrix
    product of augmented vectors ``[2x_h, 2y_h, R^2 - |p_h|^2, 1] . [x_r, y_r, 1, -|p_r|^2]``; the
    (K, M) slab stays in cache while it is hinged, max-ed and summed in place. float32 on coordinates
    centred at the human's start keeps centimetres. Time 0 is the same for every pair (each set
    starts at one point) and is added once.
    """
    xy_h = np.asarray(xy_h, dtype=np.float64)
    xy_r = np.asarray(xy_r, dtype=np.float64)
    origin = xy_h[0, 0].copy()
    ph = (np.swapaxes(xy_h[:, 1:], 0, 1) - origin).astype(np.float32)  # (N, K, 2)
    pr = (np.swapaxes(xy_r[:, 1:], 0, 1) - origin).astype(np.float32)  # (N, M, 2)
    n, K, _ = ph.shape
    M = pr.shape[1]
    R2 = np.float32(prox_radius_m * prox_radius_m)
    A = np.empty((n, K, 4), np.float32)
    A[..., :2] = 2.0 * ph
    A[..., 2] = R2 - (ph * ph).sum(-1)
    A[..., 3] = 1.0
    B = np.empty((n, 4, M), np.float32)
    B[:, 0] = pr[..., 0]
    B[:, 1] = pr[..., 1]
    B[:, 2] = 1.0
    B[:, 3] = -(pr * pr).sum(-1)
    acc = np.zeros((K, M), np.float32)
    qmax = np.zeros((K, M), np.float32)  # max over time of the hinge (collision needs > 0 only)
    q = np.empty((K, M), np.float32)
    for t in range(n):
        np.matmul(A[t], B[t], out=q)
        np.maximum(q, 0.0, out=q)
        np.maximum(qmax, q, out=qmax)
        acc += q
    d0 = xy_h[0, 0] - xy_r[0, 0]
    q0 = max(float(R2) - float(d0 @ d0), 0.0)
    prox = (acc.astype(np.float64) + q0) / (float(R2) * (n + 1))
    coll = (np.maximum(qmax, np.float32(q0)) >= R2 - np.float32(collision_radius_m**2)).astype(np.float64)
    return prox, coll
