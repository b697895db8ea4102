"""Time-to-collision, box overlap and box distance between two cars' oriented rectangles (pure geometry:
the pair extraction and the evaluation's ground truth both use it).

Definition (Jansson 2005, *Collision avoidance theory with application to automotive collision
mitigation*, the reference the paper cites for its ground-truth TTC): at time t0 each car keeps its
current velocity vector (speed ``v`` along heading ``psi``) and its heading; the time-to-collision
is the earliest ``t >= 0`` at which the two cars' rectangles (``length`` x ``width``, centred at
``(x, y)``) overlap. Cars that already overlap have TTC 0; cars whose constant-velocity motions
never make the rectangles meet have TTC ``inf``.

Computed exactly, with no time stepping: with fixed headings, the rectangles overlap at time t iff
their projections overlap on each of the four separating axes (the edge normals of both boxes,
which suffice for two convex polygons in the plane). On axis n the centre offset moves linearly,
``n.c(t) = n.c0 + (n.w) t`` with ``w = v_other - v_ego``, and the sum of the projected half-extents
``R_n`` is constant, so the overlap times on that axis form the interval
``{t : |n.c0 + (n.w) t| <= R_n}``. The overlap times are the intersection of the four intervals
(a convex set, since a ray meets a convex Minkowski sum in an interval); the TTC is the larger of 0
and its lower end, when it is not empty. Touching boxes count as contact.

Everything is vectorised over a leading axis of N box pairs.
"""

from __future__ import annotations

import numpy as np

__all__ = ["box_corners", "boxes_overlap", "box_distance", "ttc_const_velocity"]

_EPS = 1e-12


def _arr(*xs: np.ndarray | float) -> list[np.ndarray]:
    out = np.broadcast_arrays(*[np.asarray(x, dtype=np.float64) for x in xs])
    return [np.atleast_1d(o) for o in out]


def _check_finite(name: str, a: np.ndarray) -> None:
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{name} must be finite")


def box_corners(
    x: np.ndarray, y: np.ndarray, psi: np.ndarray, length: np.ndarray, width: np.ndarray
) -> np.ndarray:
    """Corners (N, 4, 2) of oriented rectangles, counter-clockwise from front-left."""
    x, y, psi, length, width = _arr(x, y, psi, length, width)
    c, s = np.cos(psi), np.sin(psi)
    hl, hw = 0.5 * length, 0.5 * width
    signs = np.array([[1.0, 1.0], [-1.0, 1.0], [-1.0, -1.0], [1.0, -1.0]])
    ax = signs[None, :, 0] * hl[:, None]
    ay = signs[None, :, 1] * hw[:, None]
    cx = x[:, None] + ax * c[:, None] - ay * s[:, None]
    cy = y[:, None] + ax * s[:, None] + ay * c[:, None]
    return np.stack([cx, cy], axis=-1)


def _axes_and_radii(psi_a, la, wa, psi_b, lb, wb):
    """The four separating axes (N, 4, 2) and the summed projected half-extents (N, 4)."""
    ua = np.stack([np.cos(psi_a), np.sin(psi_a)], -1)
    va = np.stack([-np.sin(psi_a), np.cos(psi_a)], -1)
    ub = np.stack([np.cos(psi_b), np.sin(psi_b)], -1)
    vb = np.stack([-np.sin(psi_b), np.cos(psi_b)], -1)
    axes = np.stack([ua, va, ub, vb], axis=1)
    radii = np.zeros(axes.shape[:2])
    for u, v, hl, hw in ((ua, va, 0.5 * la, 0.5 * wa), (ub, vb, 0.5 * lb, 0.5 * wb)):
        radii += hl[:, None] * np.abs(np.einsum("nkd,nd->nk", axes, u))
        radii += hw[:, None] * np.abs(np.einsum("nkd,nd->nk", axes, v))
    return axes, radii


def boxes_overlap(a: tuple, b: tuple) -> np.ndarray:
    """(N,) bool: rectangles ``a`` and ``b`` (each ``(x, y, psi, length, width)``) overlap or touch."""
    xa, ya, pa, la, wa, xb, yb, pb, lb, wb = _arr(*a, *b)
    axes, radii = _axes_and_radii(pa, la, wa, pb, lb, wb)
    c0 = np.stack([xb - xa, yb - ya], -1)
    proj = np.einsum("nkd,nd->nk", axes, c0)
    return np.all(np.abs(proj) <= radii + 1e-9, axis=1)


def ttc_const_velocity(ego: tuple, other: tuple, horizon_s: float = np.inf) -> np.ndarray:
    """(N,) constant-velocity time-to-collision in s (``inf`` when none within ``horizon_s``).

    ``ego`` and ``other`` are ``(x, y, psi, v, length, width)``: centre in m, heading in rad,
    speed in m/s along the heading, box length and width in m; each entry scalar or (N,).
    """
    xa, ya, pa, va, la, wa, xb, yb, pb, vb, lb, wb = _arr(*ego, *other)
    for name, arr in (
        ("ego", np.stack([xa, ya, pa, va, la, wa])),
        ("other", np.stack([xb, yb, pb, vb, lb, wb])),
    ):
        _check_finite(name, arr)
    if np.any(la <= 0) or np.any(wa <= 0) or np.any(lb <= 0) or np.any(wb <= 0):
        raise ValueError("box length and width must be positive")
    axes, radii = _axes_and_radii(pa, la, wa, pb, lb, wb)
    c0 = np.stack([xb - xa, yb - ya], -1)
    w = np.stack([vb * np.cos(pb) - va * np.cos(pa), vb * np.sin(pb) - va * np.sin(pa)], -1)
    p0 = np.einsum("nkd,nd->nk", axes, c0)
    pd = np.einsum("nkd,nd->nk", axes, w)
    moving = np.abs(pd) > _EPS
    safe_pd = np.where(moving, pd, 1.0)
    t1 = (-radii - p0) / safe_pd
    t2 = (radii - p0) / safe_pd
    lo = np.where(moving, np.minimum(t1, t2), np.where(np.abs(p0) <= radii, -np.inf, np.inf))
    hi = np.where(moving, np.maximum(t1, t2), np.where(np.abs(p0) <= radii, np.inf, -np.inf))
    t_in = np.maximum(lo.max(axis=1), 0.0)
    t_out = hi.min(axis=1)
    hit = (t_in <= t_out) & (t_in <= horizon_s)
    return np.where(hit, t_in, np.inf)


def _point_segment_distance(p: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    ab = b - a
    t = np.clip(np.sum((p - a) * ab, -1) / np.maximum(np.sum(ab * ab, -1), _EPS), 0.0, 1.0)
    return np.linalg.norm(p - (a + t[..., None] * ab), axis=-1)


def box_distance(a: tuple, b: tuple) -> np.ndarray:
    """(N,) Euclidean distance in m between rectangles ``a`` and ``b`` (0 when they overlap)."""
    ca = box_corners(*a)
    cb = box_corners(*b)
    overlap = boxes_overlap(a, b)
    best = np.full(ca.shape[0], np.inf)
    for pts, poly in ((ca, cb), (cb, ca)):
        for k in range(4):
            s0 = poly[:, k][:, None, :]
            s1 = poly[:, (k + 1) % 4][:, None, :]
            d = _point_segment_distance(pts, s0, s1).min(axis=1)
            best = np.minimum(best, d)
    return np.where(overlap, 0.0, best)
