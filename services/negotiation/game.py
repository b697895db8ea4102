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

from nabrt.services.negotiation import kernel as _kernel

__all__ = ["PathError", "Polyline", "rollout", "Rollout", "pair_interaction", "plan_rollout"]

_MIN_SEG_M = 1e-6
_EXTEND_M = 1e5  # beyond a path, positions continue straight this far (a car covers < 100 m in T)
# Polyline.from_xy/_extended/project_s and plan_rollout's grid compiled (kernel: the same numbers)
_COMPILED = _kernel.available()


class PathError(ValueError):
    """A path that cannot carry a car: too short, not finite, or without a direction."""


@dataclass(frozen=True)
class Polyline:
    """A path by arc length: vertices ``xy`` (M, 2) with cumulative arc length ``s`` (M,)."""

    xy: np.ndarray
    s: np.ndarray

    @classmethod
    def from_xy(cls, xy: np.ndarray, heading_rad: float | None = None, min_length_m: float = 0.0) -> Polyline:
        """Drop repeated points; a path with no length needs ``heading_rad`` (a stopped car)."""
        xy = np.asarray(xy, dtype=np.float64)
        if xy.ndim != 2 or xy.shape[1] != 2 or xy.shape[0] < 1:
            raise PathError(f"path must be an (N, 2) array with N >= 1, got shape {xy.shape}")
        if not np.isfinite(xy).all():
            raise PathError("path contains NaN or inf")
        if _COMPILED and len(xy) > 1:  # the same numbers, compiled; fewer than 2 points left: below
            pts = np.empty_like(xy)
            s = np.empty(len(xy))
            m = _kernel._polyline(xy, pts, s)
            if m >= 2:
                return cls(pts[:m], s[:m])
        seg = np.hypot(*np.diff(xy, axis=0).T) if len(xy) > 1 else np.zeros(0)
        keep_seg = seg > _MIN_SEG_M
        every = bool(keep_seg.all())
        pts = xy.copy() if every else xy[np.concatenate([[True], keep_seg])]
        if len(pts) < 2:
            if heading_rad is None or not math.isfinite(heading_rad):
                raise PathError("path has no length and no heading to extend it along")
            pts = np.stack([pts[0], pts[0] + np.array([math.cos(heading_rad), math.sin(heading_rad)])])
            s = np.array([0.0, 1.0])
            return cls(pts, s)
        # no point dropped: the segment lengths are ``seg`` (the same numbers)
        s = np.concatenate([[0.0], np.cumsum(seg if every else np.hypot(*np.diff(pts, axis=0).T))])
        if s[-1] < min_length_m and heading_rad is None:
            raise PathError(f"path is only {s[-1]:.3f} m long (need {min_length_m} m)")
        return cls(pts, s)

    @property
    def length_m(self) -> float:
        return float(self.s[-1])

    def positions(self, s: np.ndarray) -> np.ndarray:
        """(..., 2) positions at arc lengths ``s`` (any shape), linear beyond both ends."""
        z = self.positions_complex(s)
        return np.stack([z.real, z.imag], axis=-1)

    def positions_complex(self, s: np.ndarray) -> np.ndarray:
        """Positions ``x + i y`` at arc lengths ``s`` (any shape), linear beyond both ends."""
        s = np.asarray(s, dtype=np.float64)
        if s.ndim == 2 and s.shape[0] < s.shape[1]:
            # (times, rollouts): queried rollout by rollout, each one's arc lengths in order, so
            # np.interp's guess of the segment holds (about 1.5x faster; every value is the same:
            # each query's segment is the one that contains it, whatever the order)
            return np.interp(np.ascontiguousarray(s.T), *self._extended()).T
        return np.interp(s, *self._extended())

    def _extended(self) -> tuple[np.ndarray, np.ndarray]:
        """Arc lengths and complex vertices with the end tangents continued for _EXTEND_M: one
        complex ``np.interp`` then gives x and y, inside and beyond the path, in a single pass."""
        ext = self.__dict__.get("_ext")
        if ext is None and _COMPILED:
            ss = np.empty(len(self.s) + 2)
            pts = np.empty((len(self.s) + 2, 2))
            _kernel._extend(np.ascontiguousarray(self.xy, np.float64), np.ascontiguousarray(self.s, np.float64),
                            _EXTEND_M, ss, pts)  # fmt: skip
            ext = (ss, pts[:, 0] + 1j * pts[:, 1])
            object.__setattr__(self, "_ext", ext)
        if ext is None:
            d0 = (self.xy[1] - self.xy[0]) / (self.s[1] - self.s[0])
            d1 = (self.xy[-1] - self.xy[-2]) / (self.s[-1] - self.s[-2])
            pts = np.concatenate([[self.xy[0] - _EXTEND_M * d0], self.xy, [self.xy[-1] + _EXTEND_M * d1]])
            ss = np.concatenate([[self.s[0] - _EXTEND_M], self.s, [self.s[-1] + _EXTEND_M]])
            ext = (ss, pts[:, 0] + 1j * pts[:, 1])
            object.__setattr__(self, "_ext", ext)
        return ext

    def project_s(self, p: np.ndarray) -> float:
        """Arc length of the path point closest to ``p`` (2,)."""
        if _COMPILED:
            p = np.asarray(p, dtype=np.float64).reshape(2)
            xy = np.ascontiguousarray(self.xy, np.float64)
            return float(
                _kernel._project_s(xy, np.ascontiguousarray(self.s, np.float64), float(p[0]), float(p[1]))
            )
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


def speed_profiles(
    v0_mps: np.ndarray, accel_mps2: np.ndarray, dt_s: float, v_max_mps: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Speeds (R, N+1), arc lengths from the start (R, N+1) and effective accelerations (R, N).

    Rows are independent rollouts (any mix of cars and pairs), each from its own ``v0_mps[r]``.
    """
    acc = np.asarray(accel_mps2, dtype=np.float64)
    v, s, a = speed_profiles_tm(
        np.broadcast_to(np.asarray(v0_mps, dtype=np.float64), acc.shape[:1]), acc.T, dt_s, v_max_mps
    )
    return v.T, s.T, a.T


def speed_profiles_tm(
    v0_mps: np.ndarray, accel_tm: np.ndarray, dt_s: float, v_max_mps: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Time-major :func:`speed_profiles`: ``accel_tm`` (N+1, R) -> v, s (N+1, R), a (N, R).

    Time-major because every step of the clipped recurrence is then one vector operation over all
    rollouts of all pairs at once, on contiguous memory.
    """
    n1, R = accel_tm.shape
    v = np.empty((n1, R))
    np.clip(v0_mps, 0.0, v_max_mps, out=v[0])
    adt = accel_tm[:-1] * dt_s
    for n in range(n1 - 1):
        x = np.add(v[n], adt[n], out=v[n + 1])
        np.maximum(x, 0.0, out=x)
        np.minimum(x, v_max_mps, out=x)
    s = np.empty((n1, R))
    s[0] = 0.0
    mid = v[1:] + v[:-1]
    mid *= 0.5 * dt_s
    np.cumsum(mid, axis=0, out=s[1:])
    a = np.diff(v, axis=0)
    a *= 1.0 / dt_s
    return v, s, a


def rollout(
    path: Polyline, s0_m: float, v0_mps: float, accel_mps2: np.ndarray, dt_s: float, v_max_mps: float
) -> Rollout:
    """Roll out every acceleration profile (K, N+1) from (s0, v0) along ``path``."""
    v, s, a = speed_profiles(np.full(np.shape(accel_mps2)[0], float(v0_mps)), accel_mps2, dt_s, v_max_mps)
    s = s + s0_m
    return Rollout(v=v, a=a, s=s, xy=path.positions(s))


def plan_rollout(
    times_s: np.ndarray,
    path_xy: np.ndarray,
    speed_mps: np.ndarray,
    n_steps: int,
    dt_s: float,
    v_max_mps: float,
    heading_rad: float | None = None,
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
    if not (np.isfinite(t).all() and np.isfinite(xy).all() and np.isfinite(sp).all()):
        raise PathError("plan contains NaN or inf")
    if (np.diff(t) <= 0).any():
        raise PathError("plan times must be strictly increasing")
    if (sp < -1e-6).any():
        raise PathError("plan speeds must be >= 0")
    if _COMPILED:  # the moving plan's grid, compiled (the same numbers); standing: below
        s_grid = np.empty(n_steps + 1)
        v_grid = np.empty(n_steps + 1)
        a_grid = np.empty(n_steps)
        if (
            _kernel._plan_grid(t, xy, sp, int(n_steps), float(dt_s), float(v_max_mps), s_grid, v_grid, a_grid)
            > _MIN_SEG_M
        ):
            poly = Polyline.from_xy(xy)
            return poly, Rollout(
                v=v_grid[None, :], a=a_grid[None, :], s=s_grid[None, :], xy=poly.positions(s_grid)[None, :, :]
            )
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
    ro = Rollout(
        v=v_grid[None, :],
        a=(np.diff(v_grid) / dt_s)[None, :],
        s=s_grid[None, :],
        xy=poly.positions(s_grid)[None, :, :],
    )
    return poly, ro


def pair_interaction(
    xy_h: np.ndarray, xy_r: np.ndarray, prox_radius_m: float, collision_radius_m: float
) -> tuple[np.ndarray, np.ndarray]:
    """Interaction features of every (human k, robot m) rollout pair, (K, M) each, as float64.

    proximity = mean over the grid times of ``max(0, 1 - d^2 / R^2)`` (R = ``prox_radius_m``);
    collision = 1 if the centres come within ``collision_radius_m`` (< R) at any grid time, else 0.
    """
    prox, coll = interaction_features(xy_h, xy_r, prox_radius_m, collision_radius_m)
    return prox.astype(np.float64), coll.astype(np.float64)


def interaction_features(
    xy_h: np.ndarray, xy_r: np.ndarray, prox_radius_m: float, collision_radius_m: float
) -> tuple[np.ndarray, np.ndarray]:
    """(proximity float32 (K, M), collision bool (K, M)) of rollouts ``xy_h`` (K, N+1, 2) and
    ``xy_r`` (M, N+1, 2); see :func:`pair_interaction` and :func:`interaction_features_tm`."""
    zh = np.asarray(xy_h, dtype=np.float64)
    zr = np.asarray(xy_r, dtype=np.float64)
    return interaction_features_tm(
        (zh[..., 0] + 1j * zh[..., 1]).T, (zr[..., 0] + 1j * zr[..., 1]).T, prox_radius_m, collision_radius_m
    )


def interaction_features_tm(
    z_h: np.ndarray, z_r: np.ndarray, prox_radius_m: float, collision_radius_m: float
) -> tuple[np.ndarray, np.ndarray]:
    """Time-major kernel on complex positions ``x + i y``: ``z_h`` (N+1, K), ``z_r`` (N+1, M)
    -> (proximity float32 (K, M), collision bool (K, M)).

    Why it is fast: per time, ``R^2 - d^2 = (R^2 - |p_h|^2) + 2 p_h . p_r - |p_r|^2`` is one matrix
    product of augmented vectors ``[2x_h, 2y_h, R^2 - |p_h|^2, 1] . [x_r, y_r, 1, -|p_r|^2]``; the
    (K, M) slab stays in cache while it is hinged, max-ed and summed in place. float32 on coordinates
    centred at the human's start keeps centimetres. Times (and rows, columns) that bounding boxes
    prove to be farther apart than R are skipped: they add exactly nothing. Time 0 is the same for
    every pair (each set starts at one point) and is added once.
    """
    z_h = np.asarray(z_h)
    z_r = np.asarray(z_r)
    o = complex(z_h[0, 0])
    dh = z_h[1:] - o
    dr = z_r[1:] - o
    # separate contiguous x and y planes (N, K): reductions over K are then fast
    hx, hy = dh.real.astype(np.float32), dh.imag.astype(np.float32)
    rx, ry = dr.real.astype(np.float32), dr.imag.astype(np.float32)
    n, K = hx.shape
    M = rx.shape[1]
    R2 = np.float32(prox_radius_m * prox_radius_m)
    acc = np.zeros((K, M), np.float32)
    qmax = np.zeros((K, M), np.float32)  # max over time of the hinge (collision needs > 0 only)
    # exact pruning: a time at which the two sets' bounding boxes are R apart adds nothing; within
    # an active time only the rows (cols) within R of the other set's box can contribute
    hx0, hx1, hy0, hy1 = hx.min(1), hx.max(1), hy.min(1), hy.max(1)  # (N,)
    rx0, rx1, ry0, ry1 = rx.min(1), rx.max(1), ry.min(1), ry.max(1)
    gx = np.maximum(0.0, np.maximum(rx0 - hx1, hx0 - rx1))
    gy = np.maximum(0.0, np.maximum(ry0 - hy1, hy0 - ry1))
    active = np.nonzero(gx * gx + gy * gy < R2)[0]
    if active.size:
        ax, ay, bx, by = hx[active], hy[active], rx[active], ry[active]
        A = np.empty((active.size, K, 4), np.float32)
        A[..., 0] = 2.0 * ax
        A[..., 1] = 2.0 * ay
        A[..., 2] = R2 - (ax * ax + ay * ay)
        A[..., 3] = 1.0
        B = np.empty((active.size, 4, M), np.float32)
        B[:, 0] = bx
        B[:, 1] = by
        B[:, 2] = 1.0
        B[:, 3] = -(bx * bx + by * by)
        ga = np.maximum(0.0, np.maximum(rx0[active, None] - ax, ax - rx1[active, None]))
        gb = np.maximum(0.0, np.maximum(ry0[active, None] - ay, ay - ry1[active, None]))
        row_ok = ga * ga + gb * gb < R2  # (n_active, K)
        ga = np.maximum(0.0, np.maximum(hx0[active, None] - bx, bx - hx1[active, None]))
        gb = np.maximum(0.0, np.maximum(hy0[active, None] - by, by - hy1[active, None]))
        col_ok = ga * ga + gb * gb < R2  # (n_active, M)
        n_rows, n_cols = np.count_nonzero(row_ok, axis=1), np.count_nonzero(col_ok, axis=1)
        q = zero = None
        for i in range(active.size):
            if n_rows[i] * n_cols[i] > 0.4 * K * M:
                if q is None or zero is None:  # both set together, on first use
                    q = np.empty((K, M), np.float32)
                    zero = np.zeros((K, M), np.float32)  # array-array maximum: ~2x a scalar one
                np.matmul(A[i], B[i], out=q)
                np.maximum(q, zero, out=q)
                np.maximum(qmax, q, out=qmax)
                acc += q
            elif n_rows[i] and n_cols[i]:
                rows, cols = np.nonzero(row_ok[i])[0], np.nonzero(col_ok[i])[0]
                sub = A[i, rows] @ B[i][:, cols]
                np.maximum(sub, 0.0, out=sub)
                ix = np.ix_(rows, cols)
                acc[ix] += sub
                qmax[ix] = np.maximum(qmax[ix], sub)
    d0 = complex(z_h[0, 0]) - complex(z_r[0, 0])
    q0 = np.float32(max(float(R2) - abs(d0) ** 2, 0.0))
    if q0 > 0:
        acc += q0
        np.maximum(qmax, q0, out=qmax)
    acc *= np.float32(1.0 / (float(R2) * (n + 1)))
    return acc, qmax >= R2 - np.float32(collision_radius_m**2)
