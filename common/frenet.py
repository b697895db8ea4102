"""Frenet (curvilinear) frames along polyline paths, and the relative state of paper eq. 3.

Why our own frame construction: the textbook "nearest point on the polyline" projection jumps at
every vertex (points inside a bend flip to the next segment), so project/to_cartesian would not be
inverse to each other and the relative state would jump as a car passes a vertex. Here each segment
i is a quadrilateral strip bounded by the *vertex normals* (the bisectors of neighbouring segment
normals, scaled to have unit component along each neighbouring segment normal). In segment
coordinates (along t_i, along n_i) a point is

    p = P_i + u h_i t_i + d (alpha(u) t_i + n_i),   alpha(u) = (1 - u) alpha_i + u alpha_{i+1},

so d is exactly the perpendicular offset from the segment's line (left of the direction of travel
positive), s = s_i + u h_i is arc length along the polyline, and the map (s, d) -> (x, y) is
continuous across vertices and, for |d| below the local radius of curvature, one-to-one. Both
directions are closed-form (u solves a linear equation). Beyond the ends the first and last
segments extend as straight lines (alpha = 0 there), so s < 0 and s > length are valid.

Heading along the path is interpolated linearly in angle between segment midpoints (continuous);
curvature is its derivative (piecewise constant, 0 on the end half-segments and beyond).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

__all__ = [
    "FrenetError",
    "FrenetPath",
    "prediction_frame",
    "relative_state_cartesian",
    "relative_state_frenet",
    "wrap_angle",
]

_CHUNK_ELEMS = 2_000_000  # queries x segments per block in project()


class FrenetError(ValueError):
    """A path or a state cannot be used (too few points, non-finite values, bad shapes)."""


def wrap_angle(a: Any) -> np.ndarray:
    """Wrap angles (rad) to [-pi, pi)."""
    return (np.asarray(a, dtype=np.float64) + np.pi) % (2.0 * np.pi) - np.pi


def _unwrap(psi: np.ndarray) -> np.ndarray:
    """``np.unwrap(psi)``, with its common case (no step of pi or more) short-cut: there its phase
    correction is all zeros, and ``psi[1:] + cumsum(zeros)`` is ``psi[1:] + 0.0``."""
    dd = np.diff(psi)
    if psi.ndim != 1 or not bool((np.abs(dd) < np.pi).all()):
        return np.unwrap(psi)
    up = psi.copy()
    up[1:] = psi[1:] + 0.0
    return up


class FrenetPath:
    """The Frenet frame of a polyline ``xy`` (N, 2), N >= 2 distinct consecutive points (m)."""

    def __init__(self, xy: Any) -> None:
        pts = np.asarray(xy, dtype=np.float64)
        if pts.ndim != 2 or pts.shape[1] != 2:
            raise FrenetError(f"path must have shape (N, 2), got {pts.shape}")
        if not np.all(np.isfinite(pts)):
            raise FrenetError("path has non-finite coordinates")
        # drop zero-length steps (repeated points of a stationary car)
        keep = np.ones(pts.shape[0], dtype=bool)
        if pts.shape[0] > 1:
            keep[1:] = np.hypot(*np.diff(pts, axis=0).T) > 1e-6
        pts = pts[keep]
        if pts.shape[0] < 2:
            raise FrenetError("path needs at least two distinct points")
        seg = np.diff(pts, axis=0)
        h = np.hypot(seg[:, 0], seg[:, 1])
        t = seg / h[:, None]
        n = np.stack([-t[:, 1], t[:, 0]], axis=1)
        # vertex normals: alpha_k such that the vertex normal is alpha t_i + n_i in segment i's frame.
        # At interior vertex k between segments k-1 and k with turn angle theta (left positive), the
        # bisector makes angle theta/2 with both normals: alpha_end(k-1) = -tan(theta/2) ... see
        # _alphas(); at the two path ends alpha = 0 (straight extension).
        theta = np.arctan2(t[:-1, 0] * t[1:, 1] - t[:-1, 1] * t[1:, 0], np.sum(t[:-1] * t[1:], axis=1))
        if np.any(np.abs(theta) > np.pi * 0.95):
            raise FrenetError("path reverses direction (a turn of more than 171 degrees)")
        half = np.tan(theta / 2.0)
        # in segment i (incoming to vertex i+1) the bisector normal is n_i - tan(theta/2) t_i;
        # in segment i+1 (outgoing) it is n_{i+1} + tan(theta/2) t_{i+1}.
        a_start = np.concatenate(([0.0], half))  # alpha at u = 0 of each segment
        a_end = np.concatenate((-half, [0.0]))  # alpha at u = 1 of each segment
        self._p = pts
        self._t, self._n, self._h = t, n, h
        self._a0, self._a1 = a_start, a_end
        self._s = np.concatenate(([0.0], np.cumsum(h)))
        self._psi_seg = _unwrap(np.arctan2(t[:, 1], t[:, 0]))
        self._s_mid = self._s[:-1] + h / 2.0

    @classmethod
    def robust(
        cls,
        xy: Any,
        psi_rad: float,
        *,
        min_length_m: float = 1.0,
        spacing_m: float = 0.25,
        max_turn_rad: float = 2.0,
        straight_length_m: float = 20.0,
    ) -> FrenetPath:
        """A frame for a predicted or recorded path that may be degenerate (e.g. a standing car).

        Points closer than ``spacing_m`` to the last kept one are dropped (jitter), the path is cut
        at the first turn sharper than ``max_turn_rad``, and if what is left is shorter than
        ``min_length_m`` the frame is the straight line from the first point along ``psi_rad`` (then
        the Frenet relative state equals the Cartesian one, as it should for a car that stands).
        """
        pts = np.asarray(xy, dtype=np.float64)
        if pts.ndim != 2 or pts.shape[1] != 2 or pts.shape[0] < 1:
            raise FrenetError(f"path must have shape (N, 2) with N >= 1, got {pts.shape}")
        if not (np.all(np.isfinite(pts)) and np.isfinite(psi_rad)):
            raise FrenetError("path or heading has non-finite values")
        kept = pts[_thin(np.ascontiguousarray(pts), float(spacing_m), float(max_turn_rad))]
        length = float(np.sum(np.hypot(*np.diff(kept, axis=0).T))) if kept.shape[0] > 1 else 0.0
        if length < min_length_m:
            direction = np.array([math.cos(psi_rad), math.sin(psi_rad)])
            kept = np.stack([pts[0], pts[0] + straight_length_m * direction])
        return cls(kept)

    # -- geometry ------------------------------------------------------------------------------
    @property
    def length(self) -> float:
        """Arc length (m) from the first to the last point."""
        return float(self._s[-1])

    @property
    def points(self) -> np.ndarray:
        """The (deduplicated) polyline (N, 2)."""
        return self._p.copy()

    def _segment_of(self, s: np.ndarray) -> np.ndarray:
        return np.clip(np.searchsorted(self._s, s, side="right") - 1, 0, self._h.shape[0] - 1)

    def to_cartesian(self, s: Any, d: Any) -> tuple[np.ndarray, np.ndarray]:
        """(x, y) of arc length s and lateral offset d (m, left positive); broadcasts."""
        s, d = np.broadcast_arrays(np.asarray(s, dtype=np.float64), np.asarray(d, dtype=np.float64))
        i = self._segment_of(s)
        u = (s - self._s[i]) / self._h[i]
        alpha = (1.0 - u) * self._a0[i] + u * self._a1[i]
        alpha = np.where((u < 0.0) | (u > 1.0), 0.0, alpha)  # straight extensions beyond the ends
        along = u * self._h[i] + d * alpha
        x = self._p[i, 0] + along * self._t[i, 0] + d * self._n[i, 0]
        y = self._p[i, 1] + along * self._t[i, 1] + d * self._n[i, 1]
        return x, y

    def project(self, x: Any, y: Any) -> tuple[np.ndarray, np.ndarray]:
        """(s, d) of points (x, y) (m); broadcasts; the inverse of to_cartesian near the path."""
        x, y = np.broadcast_arrays(np.asarray(x, dtype=np.float64), np.asarray(y, dtype=np.float64))
        shape = x.shape
        qx, qy = x.ravel(), y.ravel()
        if not (np.all(np.isfinite(qx)) and np.all(np.isfinite(qy))):
            raise FrenetError("project() got non-finite coordinates")
        if _project_compiled is not None:
            s_out, d_out = _project_compiled(
                np.ascontiguousarray(qx),
                np.ascontiguousarray(qy),
                self._p,
                self._t,
                self._n,
                self._h,
                self._a0,
                self._a1,
                self._s,
            )
            return s_out.reshape(shape), d_out.reshape(shape)
        m = self._h.shape[0]
        s_out = np.empty(qx.shape[0])
        d_out = np.empty(qx.shape[0])
        step = max(1, _CHUNK_ELEMS // m)
        for lo in range(0, qx.shape[0], step):
            s_out[lo : lo + step], d_out[lo : lo + step] = self._project_block(
                qx[lo : lo + step], qy[lo : lo + step]
            )
        return s_out.reshape(shape), d_out.reshape(shape)

    def _project_block(self, qx: np.ndarray, qy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        px = qx[:, None] - self._p[None, :-1, 0]
        py = qy[:, None] - self._p[None, :-1, 1]
        pt = px * self._t[None, :, 0] + py * self._t[None, :, 1]
        pn = px * self._n[None, :, 0] + py * self._n[None, :, 1]
        den = self._h[None, :] + pn * (self._a1 - self._a0)[None, :]
        with np.errstate(divide="ignore", invalid="ignore"):
            u = (pt - pn * self._a0[None, :]) / den
        ok = (den > 1e-9) & (u >= 0.0) & (u <= 1.0)
        # straight extensions beyond the ends (alpha = 0 there, so u = pt / h)
        u_ext = pt[:, 0] / self._h[0]
        before = u_ext < 0.0
        u[before, 0], ok[before, 0] = u_ext[before], True
        u_ext = pt[:, -1] / self._h[-1]
        after = u_ext > 1.0
        u[after, -1], ok[after, -1] = u_ext[after], True
        cost = np.where(ok, np.abs(pn), np.inf)
        j = np.argmin(cost, axis=1)
        rows = np.arange(qx.shape[0])
        found = np.isfinite(cost[rows, j])
        s = self._s[j] + u[rows, j] * self._h[j]
        d = pn[rows, j]
        if not np.all(found):  # far from a tight bend: fall back to the nearest point
            miss = ~found
            uc = np.clip(pt[miss] / self._h[None, :], 0.0, 1.0)
            fx = px[miss] - uc * self._h[None, :] * self._t[None, :, 0]
            fy = py[miss] - uc * self._h[None, :] * self._t[None, :, 1]
            k = np.argmin(fx * fx + fy * fy, axis=1)
            r = np.arange(k.shape[0])
            s[miss] = self._s[k] + uc[r, k] * self._h[k]
            d[miss] = pn[miss][r, k]
        return s, d

    def heading(self, s: Any) -> np.ndarray:
        """Path heading (rad, wrapped) at arc length s, continuous in s."""
        s = np.asarray(s, dtype=np.float64)
        if self._h.shape[0] == 1:
            return wrap_angle(np.full(s.shape, self._psi_seg[0]))
        return wrap_angle(np.interp(s, self._s_mid, self._psi_seg))

    def curvature(self, s: Any) -> np.ndarray:
        """Curvature (1/m, left turn positive) at arc length s: d heading / ds."""
        s = np.asarray(s, dtype=np.float64)
        if self._h.shape[0] == 1:
            return np.zeros(s.shape)
        k = np.diff(self._psi_seg) / np.diff(self._s_mid)
        i = np.searchsorted(self._s_mid, s, side="right") - 1
        inside = (i >= 0) & (i < k.shape[0])
        return np.where(inside, k[np.clip(i, 0, k.shape[0] - 1)], 0.0)


def _compile_project() -> Any:
    """``FrenetPath._project_block`` compiled (numba, disk cache): the same float operations in the
    same order per query (no fastmath), so the same bits, without the (queries x segments) numpy
    temporaries; ``None`` where numba is missing (the numpy blocks are used)."""
    try:
        import numba
    except ImportError:  # pragma: no cover - numba is a dependency
        return None

    def project(qx, qy, p, t, n, h, a0, a1, s_cum):  # pragma: no cover - compiled
        nq, m = qx.shape[0], h.shape[0]
        s_out = np.empty(nq)
        d_out = np.empty(nq)
        for q in range(nq):
            best, j_best, u_best = np.inf, 0, 0.0
            for j in range(m):
                px = qx[q] - p[j, 0]
                py = qy[q] - p[j, 1]
                pt = px * t[j, 0] + py * t[j, 1]
                pn = px * n[j, 0] + py * n[j, 1]
                den = h[j] + pn * (a1[j] - a0[j])
                u = (pt - pn * a0[j]) / den
                ok = den > 1e-9 and u >= 0.0 and u <= 1.0
                if j == 0:
                    ue = pt / h[0]
                    if ue < 0.0:
                        u, ok = ue, True
                if j == m - 1:
                    ue = pt / h[m - 1]
                    if ue > 1.0:
                        u, ok = ue, True
                if ok and abs(pn) < best:
                    best, j_best, u_best = abs(pn), j, u
            if best < np.inf:
                px = qx[q] - p[j_best, 0]
                py = qy[q] - p[j_best, 1]
                s_out[q] = s_cum[j_best] + u_best * h[j_best]
                d_out[q] = px * n[j_best, 0] + py * n[j_best, 1]
                continue
            # far from a tight bend: the nearest point (as _project_block's fallback)
            best, k_best, uc_best = np.inf, 0, 0.0
            for j in range(m):
                px = qx[q] - p[j, 0]
                py = qy[q] - p[j, 1]
                uc = min(max((px * t[j, 0] + py * t[j, 1]) / h[j], 0.0), 1.0)
                fx = px - uc * h[j] * t[j, 0]
                fy = py - uc * h[j] * t[j, 1]
                dd = fx * fx + fy * fy
                if dd < best:
                    best, k_best, uc_best = dd, j, uc
            px = qx[q] - p[k_best, 0]
            py = qy[q] - p[k_best, 1]
            s_out[q] = s_cum[k_best] + uc_best * h[k_best]
            d_out[q] = px * n[k_best, 0] + py * n[k_best, 1]
        return s_out, d_out

    try:
        return numba.njit(cache=True, nogil=True, error_model="numpy")(project)
    except RuntimeError:  # no writable cache directory: compile once per process
        return numba.njit(nogil=True, error_model="numpy")(project)


#: the compiled projection (``None``: numpy blocks); tests compare it with ``_project_block``
_project_compiled = _compile_project()


def _thin_reference(pts: np.ndarray, spacing_m: float, max_turn_rad: float) -> np.ndarray:
    """Indices of the points ``FrenetPath.robust`` keeps: each at least ``spacing_m`` from the last
    kept one, up to the first turn sharper than ``max_turn_rad`` (the plain-Python definition)."""
    keep = [0]
    for i in range(1, pts.shape[0]):
        last = pts[keep[-1]]
        if math.hypot(pts[i, 0] - last[0], pts[i, 1] - last[1]) >= spacing_m:
            if len(keep) >= 2:
                prev = pts[keep[-2]]
                a0, a1 = last[0] - prev[0], last[1] - prev[1]
                b0, b1 = pts[i, 0] - last[0], pts[i, 1] - last[1]
                if abs(math.atan2(a0 * b1 - a1 * b0, a0 * b0 + a1 * b1)) > max_turn_rad:
                    break
            keep.append(i)
    return np.asarray(keep, dtype=np.int64)


def _compile_thin() -> Any:
    """The greedy thinning compiled (numba, disk cache), or the reference where numba is missing."""
    try:
        import numba
    except ImportError:  # pragma: no cover - numba is a dependency
        return _thin_reference

    def thin(pts, spacing_m, max_turn_rad):  # pragma: no cover - compiled
        keep = np.empty(pts.shape[0], np.int64)
        keep[0] = 0
        n = 1
        for i in range(1, pts.shape[0]):
            j = keep[n - 1]
            if math.hypot(pts[i, 0] - pts[j, 0], pts[i, 1] - pts[j, 1]) >= spacing_m:
                if n >= 2:
                    k = keep[n - 2]
                    a0, a1 = pts[j, 0] - pts[k, 0], pts[j, 1] - pts[k, 1]
                    b0, b1 = pts[i, 0] - pts[j, 0], pts[i, 1] - pts[j, 1]
                    if abs(math.atan2(a0 * b1 - a1 * b0, a0 * b0 + a1 * b1)) > max_turn_rad:
                        break
                keep[n] = i
                n += 1
        return keep[:n].copy()

    try:
        return numba.njit(cache=True, nogil=True)(thin)
    except RuntimeError:  # no writable cache directory: compile once per process
        return numba.njit(nogil=True)(thin)


#: the greedy point thinning of ``FrenetPath.robust``: one compiled pass, not a Python loop per point
_thin = _compile_thin()


#: the predicted path's frame (``prediction_frame``): points closer than this are merged, and a
#: path shorter than ``PREDICTION_MIN_LENGTH_M`` (a car that crawls or stops within the horizon)
#: becomes the straight line along the car's heading. Why: a stopping car's predicted points are
#: centimetres apart and wiggle, and a polyline with centimetre segments turning by tenths of a
#: radian has radii of curvature far below the ego's lateral offset, where the Frenet map is not
#: one-to-one; measured on a synthetic yield (benchmarks/yield_scan.py), the raw path put the ego
#: 1.7 m off its Cartesian place for one step (a false breach), 0.25 m spacing left heading errors
#: up to 0.26 rad, 1 m spacing with a 2 m minimum none. Curves of real lanes (radii >= 10 m) keep
#: their shape at 1 m spacing.
PREDICTION_SPACING_M = 1.0
PREDICTION_MIN_LENGTH_M = 2.0


def prediction_frame(path_xy: Any, heading_rad: float) -> FrenetPath:
    """The Frenet frame of a predicted path for the lookup (``FrenetPath.robust`` with the
    ``PREDICTION_*`` settings); ``heading_rad`` is the car's own, used when the path is too short."""
    return FrenetPath.robust(
        path_xy, heading_rad, min_length_m=PREDICTION_MIN_LENGTH_M, spacing_m=PREDICTION_SPACING_M
    )


def _as_states(a: Any, name: str) -> np.ndarray:
    arr = np.asarray(a, dtype=np.float64)
    if arr.ndim == 0 or arr.shape[-1] != 4:
        raise FrenetError(f"{name} must be (x, y, psi, v) with shape (..., 4), got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise FrenetError(f"{name} has non-finite values")
    return arr


def relative_state_cartesian(ego: Any, other: Any) -> np.ndarray:
    """s = (x_rel, y_rel, psi_rel, v_r, v_h) (paper eq. 3): ``other`` in the ego's body frame.

    ``ego`` and ``other`` are (x, y, psi, v) in a common metric frame, shape (..., 4) (broadcast);
    the result has shape (..., 5). x_rel is along the ego heading, y_rel to its left,
    psi_rel = wrap(psi_other - psi_ego).
    """
    e, o = np.broadcast_arrays(_as_states(ego, "ego"), _as_states(other, "other"))
    dx, dy = o[..., 0] - e[..., 0], o[..., 1] - e[..., 1]
    c, sn = np.cos(e[..., 2]), np.sin(e[..., 2])
    return np.stack(
        [c * dx + sn * dy, -sn * dx + c * dy, wrap_angle(o[..., 2] - e[..., 2]), e[..., 3], o[..., 3]],
        axis=-1,
    )


def to_frenet_state(state: Any, path: FrenetPath) -> np.ndarray:
    """(s, d, psi - path heading at s, v) of (x, y, psi, v) states, shape (..., 4)."""
    st = _as_states(state, "state")
    s, d = path.project(st[..., 0], st[..., 1])
    return np.stack([s, d, wrap_angle(st[..., 2] - path.heading(s)), st[..., 3]], axis=-1)


def relative_state_frenet(ego: Any, other: Any, path: FrenetPath) -> np.ndarray:
    """Relative state in the curvilinear frame of ``path`` (the human's reference path).

    Both cars become (s, d, heading relative to the path tangent, v); the path is then treated as
    if it were straight (s along x, d along y) and relative_state_cartesian applied (docs/DESIGN.md §1.7).
    """
    e, o = _as_states(ego, "ego"), _as_states(other, "other")
    if e.ndim == 2 and o.ndim == 1:
        # the arbiter's case (many egos, one other car): one projection for all the rows, the
        # other's last; each row is computed independently, so the result is the same (and the
        # same operations as relative_state_cartesian's, without re-validating and broadcasting)
        both = to_frenet_state(np.concatenate([e, o[None, :]], axis=0), path)
        if not np.isfinite(both).all():
            raise FrenetError("Frenet state has non-finite values")
        ee, oo = both[:-1], both[-1]
        dx, dy = oo[0] - ee[:, 0], oo[1] - ee[:, 1]
        c, sn = np.cos(ee[:, 2]), np.sin(ee[:, 2])
        out = np.empty((ee.shape[0], 5))
        out[:, 0] = c * dx + sn * dy
        out[:, 1] = -sn * dx + c * dy
        out[:, 2] = wrap_angle(oo[2] - ee[:, 2])
        out[:, 3] = ee[:, 3]
        out[:, 4] = oo[3]
        return out
    return relative_state_cartesian(to_frenet_state(e, path), to_frenet_state(o, path))


__all__.append("to_frenet_state")


def _group_counts(flags: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """How many of ``flags[lo[j]:hi[j]]`` are true, for every j (empty ranges count 0)."""
    c = np.concatenate(([0], np.cumsum(flags, dtype=np.int64)))
    return c[hi] - c[lo]


def relative_states_in_prediction_frames(
    groups: list[tuple[Any, float, Any, Any]],
) -> list[np.ndarray | Exception]:
    """``relative_state_frenet(egos, other, prediction_frame(path_xy, heading_rad))`` for many
    ``(path_xy, heading_rad, egos (k, 4), other (4,))`` groups at once: the arbiter's batch (one
    group per prediction), with the frames' construction and the relative states vectorised over
    all groups (element-wise the same float operations, so the same bits; a test compares them).

    Each result is the (k, 5) array or the exception the one-group call raises. A group that is not
    plain (a malformed path, repeated points, a sharp turn, non-finite values) is computed by that
    one-group call itself."""
    out: list[np.ndarray | Exception | None] = [None] * len(groups)
    pts_l: list[np.ndarray] = []
    ego_l: list[np.ndarray] = []
    oth_l: list[np.ndarray] = []
    psi_l: list[float] = []
    idx: list[int] = []
    for g, (xy, psi, egos, other) in enumerate(groups):
        try:
            pts = np.asarray(xy, dtype=np.float64)
            e = np.asarray(egos, dtype=np.float64)
            o = np.asarray(other, dtype=np.float64)
            psi = float(psi)
        except (TypeError, ValueError):
            continue  # the one-group call reports it
        if (
            pts.ndim != 2
            or pts.shape[1] != 2
            or pts.shape[0] < 1
            or e.ndim != 2
            or e.shape[1] != 4
            or o.shape != (4,)
            or not math.isfinite(psi)
        ):
            continue
        pts_l.append(pts)
        ego_l.append(e)
        oth_l.append(o)
        psi_l.append(psi)
        idx.append(g)
    if idx:
        # finite values, checked for all the groups at once (a group with one is left to its own call)
        n_pts = np.array([p.shape[0] for p in pts_l])
        n_ego = np.array([e.shape[0] for e in ego_l])
        p_off = np.concatenate(([0], np.cumsum(n_pts)))
        e_off = np.concatenate(([0], np.cumsum(n_ego)))
        pts_cat = np.concatenate(pts_l)
        bad = _group_counts(~np.isfinite(pts_cat).all(axis=1), p_off[:-1], p_off[1:])
        bad += _group_counts(~np.isfinite(np.concatenate(ego_l)).all(axis=1), e_off[:-1], e_off[1:])
        bad += ~np.isfinite(np.stack(oth_l)).all(axis=1)
        keep = np.flatnonzero(bad == 0).tolist()
        if len(keep) < len(idx):
            idx = [idx[j] for j in keep]
            pts_l = [pts_l[j] for j in keep]
            ego_l = [ego_l[j] for j in keep]
            oth_l = [oth_l[j] for j in keep]
            psi_l = [psi_l[j] for j in keep]
            n_pts = n_pts[keep]
            pts_cat = np.concatenate(pts_l) if pts_l else np.zeros((0, 2))
            p_off = np.concatenate(([0], np.cumsum(n_pts)))
    if idx:
        kept_list = _thin_groups(pts_l, pts_cat, p_off)
        m1 = np.array([k.shape[0] for k in kept_list])
        cat = np.concatenate(kept_list)
        d1 = np.diff(cat, axis=0)
        h1 = np.hypot(d1[:, 0], d1[:, 1])
        o1 = np.concatenate(([0], np.cumsum(m1)))
        # each kept path's length against PREDICTION_MIN_LENGTH_M: from one running sum, exact (each
        # path's own np.sum, as FrenetPath.robust takes it) only where the two could fall on either side
        run = np.concatenate(([0.0], np.cumsum(h1)))
        last = np.maximum(o1[1:] - 1, o1[:-1])  # a path's segments are h1[o1[j] : o1[j] + m - 1]
        approx = np.where(m1 > 1, run[last] - run[o1[:-1]], 0.0)
        near = np.abs(approx - PREDICTION_MIN_LENGTH_M) <= 1e-6
        for j in np.flatnonzero(near | (approx < PREDICTION_MIN_LENGTH_M)).tolist():
            lo, m = o1[j], m1[j]
            length = float(np.sum(h1[lo : lo + m - 1])) if m > 1 else 0.0
            if length < PREDICTION_MIN_LENGTH_M:  # FrenetPath.robust's straight line
                p0 = kept_list[j][0]
                psi = psi_l[j]
                direction = np.array([math.cos(psi), math.sin(psi)])
                kept_list[j] = np.stack([p0, p0 + 20.0 * direction])
        _frames_batch(idx, kept_list, ego_l, oth_l, out)
    for g, grp in enumerate(groups):
        if out[g] is None:
            out[g] = _one_group(*grp)
    return out  # type: ignore[return-value]


def _thin_groups(pts_l: list[np.ndarray], pts_cat: np.ndarray, p_off: np.ndarray) -> list[np.ndarray]:
    """``pts[_thin(pts, PREDICTION_SPACING_M, 2.0)]`` of every group (one compiled call for all)."""
    if _thin_many is not None:
        cat = np.ascontiguousarray(pts_cat)
        keep, counts = _thin_many(cat, p_off.astype(np.int64), PREDICTION_SPACING_M, 2.0)
        k_off = np.concatenate(([0], np.cumsum(counts)))
        rows = cat[keep]
        return [rows[k_off[j] : k_off[j + 1]] for j in range(len(pts_l))]
    return [p[_thin(np.ascontiguousarray(p), PREDICTION_SPACING_M, 2.0)] for p in pts_l]


def _one_group(xy: Any, psi: float, egos: Any, other: Any) -> np.ndarray | Exception:
    try:
        path = prediction_frame(np.asarray(xy, dtype=np.float64), psi)
        return np.asarray(
            relative_state_frenet(
                np.asarray(egos, dtype=np.float64), np.asarray(other, dtype=np.float64), path
            ),
            dtype=np.float64,
        )
    except Exception as exc:  # the caller reports it per group
        return exc


def _frames_batch(
    idx: list[int],
    kept_list: list[np.ndarray],
    ego_l: list[np.ndarray],
    oth_l: list[np.ndarray],
    out: list[np.ndarray | Exception | None],
) -> None:
    """FrenetPath.__init__ + project + heading + the relative state for the plain groups ``idx``
    (their final point sets ``kept_list``, egos ``ego_l`` and other cars ``oth_l``), results into
    ``out``; others are left ``None``."""
    m = np.array([k.shape[0] for k in kept_list])
    po = np.concatenate(([0], np.cumsum(m)))  # point offsets
    cat = np.concatenate(kept_list)
    seg = np.diff(cat, axis=0)  # rows po[j+1]-1 cross from group j to j+1: never used
    h = np.hypot(seg[:, 0], seg[:, 1])
    with np.errstate(divide="ignore", invalid="ignore"):  # only on the crossing rows, never used
        t = seg / h[:, None]
    nrm = np.stack([-t[:, 1], t[:, 0]], axis=1)
    cross = t[:-1, 0] * t[1:, 1] - t[:-1, 1] * t[1:, 0]
    theta = np.arctan2(cross, np.sum(t[:-1] * t[1:], axis=1))
    half = np.tan(theta / 2.0)
    psi_raw = np.arctan2(t[:, 1], t[:, 0])
    dd = np.diff(psi_raw)
    # the checks of FrenetPath.__init__ for every group at once: group j's segments are
    # [lo, lo + nseg), its vertices (and heading steps) [lo, lo + nseg - 1)
    lo_a = po[:-1]
    nseg_a = m - 1
    seg_hi = lo_a + np.maximum(nseg_a, 0)
    vtx_hi = lo_a + np.maximum(nseg_a - 1, 0)
    short_h = _group_counts(~(h > 1e-6), lo_a, seg_hi)
    sharp = _group_counts(np.abs(theta) > np.pi * 0.95, lo_a, vtx_hi)
    wraps = _group_counts(~(np.abs(dd) < np.pi), lo_a, vtx_hi)
    # repeated points or too few: the one-group call (it deduplicates / raises); a sharp turn raises
    # "path reverses direction" there
    plain_j = np.flatnonzero((nseg_a >= 1) & (short_h == 0) & ((nseg_a <= 1) | (sharp == 0))).tolist()
    if not plain_j:
        return
    psi_fix = psi_raw + 0.0  # _unwrap's short-cut: every heading but a path's first gets + 0.0
    first = lo_a[lo_a < psi_raw.shape[0]]
    psi_fix[first] = psi_raw[first]
    q_parts: list[np.ndarray] = []
    for j in plain_j:
        q_parts.append(ego_l[j])
        q_parts.append(oth_l[j][None])
    q_all = np.concatenate(q_parts)
    sizes = np.array([ego_l[j].shape[0] + 1 for j in plain_j])
    qo = np.concatenate(([0], np.cumsum(sizes)))
    lo_p = lo_a[plain_j].astype(np.int64)
    ns_p = nseg_a[plain_j].astype(np.int64)
    if _project_groups is not None:
        s_c, d_c, s_cum_all = _project_groups(
            np.ascontiguousarray(q_all[:, 0]),
            np.ascontiguousarray(q_all[:, 1]),
            qo.astype(np.int64),
            cat,
            t,
            nrm,
            h,
            half,
            lo_p,
            ns_p,
        )
        c_off = np.concatenate(([0], np.cumsum(ns_p + 1)))
    raw_heading: list[np.ndarray] = []
    s_all: list[np.ndarray] = []
    d_all: list[np.ndarray] = []
    for k, j in enumerate(plain_j):
        lo, nseg = int(lo_p[k]), int(ns_p[k])
        hg = h[lo : lo + nseg]
        if wraps[j] and nseg > 1:
            psi_seg = np.unwrap(psi_raw[lo : lo + nseg])
        else:
            psi_seg = psi_fix[lo : lo + nseg]
        if _project_groups is not None:
            sq = s_c[qo[k] : qo[k + 1]]
            s_cum = s_cum_all[c_off[k] : c_off[k + 1]]
        else:  # pragma: no cover - numba is a dependency
            a0 = np.zeros(nseg)
            a1 = np.zeros(nseg)
            if nseg > 1:
                a0[1:] = half[lo : lo + nseg - 1]
                a1[:-1] = -half[lo : lo + nseg - 1]
            s_cum = np.concatenate(([0.0], np.cumsum(hg)))
            fp = FrenetPath.__new__(FrenetPath)
            fp._p, fp._t, fp._n, fp._h, fp._a0, fp._a1, fp._s = (
                cat[lo : lo + nseg + 1],
                t[lo : lo + nseg],
                nrm[lo : lo + nseg],
                hg,
                a0,
                a1,
                s_cum,
            )
            q = q_all[qo[k] : qo[k + 1]]
            sq, dq = fp.project(q[:, 0], q[:, 1])
            s_all.append(sq)
            d_all.append(dq)
        if nseg == 1:
            raw_heading.append(np.full(sq.shape, psi_seg[0]))
        else:
            raw_heading.append(np.interp(sq, s_cum[:-1] + hg / 2.0, psi_seg))
    if _project_groups is None:  # pragma: no cover - numba is a dependency
        s_c, d_c = np.concatenate(s_all), np.concatenate(d_all)
    head = wrap_angle(np.concatenate(raw_heading))
    fr = np.stack([s_c, d_c, wrap_angle(q_all[:, 2] - head), q_all[:, 3]], axis=-1)  # to_frenet_state
    other_row = np.repeat(qo[1:] - 1, sizes)  # each query's group's other car (its last row)
    is_ego = np.ones(fr.shape[0], dtype=bool)
    is_ego[qo[1:] - 1] = False
    ee, oo = fr[is_ego], fr[other_row[is_ego]]
    dx, dy = oo[:, 0] - ee[:, 0], oo[:, 1] - ee[:, 1]
    c, sn = np.cos(ee[:, 2]), np.sin(ee[:, 2])
    rel = np.empty((ee.shape[0], 5))
    rel[:, 0] = c * dx + sn * dy
    rel[:, 1] = -sn * dx + c * dy
    rel[:, 2] = wrap_angle(oo[:, 2] - ee[:, 2])
    rel[:, 3] = ee[:, 3]
    rel[:, 4] = oo[:, 3]
    not_fin = _group_counts(~np.isfinite(fr).all(axis=1), qo[:-1], qo[1:]).tolist()
    eo = np.concatenate(([0], np.cumsum(sizes - 1))).tolist()
    for k, j in enumerate(plain_j):
        if not_fin[k]:
            out[idx[j]] = FrenetError("Frenet state has non-finite values")
        else:
            out[idx[j]] = rel[eo[k] : eo[k + 1]]


def _compile_groups() -> tuple[Any, Any]:
    """Batch forms of the compiled thinning and projection (numba, disk cache): one call for many
    groups, each group computed by the very same compiled ``_thin`` / ``_project_compiled`` as alone;
    ``(None, None)`` where numba (or either of them) is missing."""
    if _project_compiled is None or _thin is _thin_reference:
        return None, None
    try:
        import numba
    except ImportError:  # pragma: no cover - numba is a dependency
        return None, None
    # the compiled _thin and _project_compiled are called as module globals (a closure over them
    # would defeat numba's disk cache: it would compile, and write a new cache entry, in every process)

    def thin_many(cat, off, spacing_m, max_turn_rad):  # pragma: no cover - compiled
        g = off.shape[0] - 1
        counts = np.empty(g, np.int64)
        keep = np.empty(cat.shape[0], np.int64)
        n = 0
        for j in range(g):
            k = _thin(cat[off[j] : off[j + 1]], spacing_m, max_turn_rad)
            counts[j] = k.shape[0]
            for i in range(k.shape[0]):
                keep[n + i] = off[j] + k[i]
            n += k.shape[0]
        return keep[:n].copy(), counts

    def project_groups(qx, qy, qo, p, t, nrm, h, half, lo_a, ns_a):  # pragma: no cover - compiled
        g = lo_a.shape[0]
        s_out = np.empty(qx.shape[0])
        d_out = np.empty(qx.shape[0])
        total = 0
        for j in range(g):
            total += ns_a[j] + 1
        s_cum_all = np.empty(total)
        c = 0
        for j in range(g):
            lo, ns = lo_a[j], ns_a[j]
            a0 = np.zeros(ns)
            a1 = np.zeros(ns)
            for i in range(ns - 1):
                a0[i + 1] = half[lo + i]
                a1[i] = -half[lo + i]
            s_cum = np.empty(ns + 1)
            s_cum[0] = 0.0
            acc = 0.0
            for i in range(ns):  # np.cumsum: a running sum, element by element
                acc = h[lo + i] if i == 0 else acc + h[lo + i]
                s_cum[i + 1] = acc
            sq, dq = _project_compiled(
                np.ascontiguousarray(qx[qo[j] : qo[j + 1]]),
                np.ascontiguousarray(qy[qo[j] : qo[j + 1]]),
                np.ascontiguousarray(p[lo : lo + ns + 1]),
                np.ascontiguousarray(t[lo : lo + ns]),
                np.ascontiguousarray(nrm[lo : lo + ns]),
                np.ascontiguousarray(h[lo : lo + ns]),
                a0,
                a1,
                s_cum,
            )
            s_out[qo[j] : qo[j + 1]] = sq
            d_out[qo[j] : qo[j + 1]] = dq
            s_cum_all[c : c + ns + 1] = s_cum
            c += ns + 1
        return s_out, d_out, s_cum_all

    try:
        return (
            numba.njit(cache=True, nogil=True)(thin_many),
            numba.njit(cache=True, nogil=True, error_model="numpy")(project_groups),
        )
    except RuntimeError:  # no writable cache directory: compile once per process
        return numba.njit(nogil=True)(thin_many), numba.njit(nogil=True, error_model="numpy")(project_groups)


#: one compiled call for the thinning / the projections of many groups (``None``: one call per group)
_thin_many, _project_groups = _compile_groups()


__all__.append("relative_states_in_prediction_frames")
