"""Collision targets l(s) of the BRT: the two cars' boxes, a box or a disc (l <= 0 inside)."""

from __future__ import annotations

import math

import numpy as np

from nabrt.brt_cache.grid import Grid

__all__ = ["car_pair_signed_distance", "target_reach_m", "target_spec", "target_values"]


def target_spec(car) -> dict:
    """The collision target of a ``CarConfig`` as a plain dict (what the manifest records and
    :func:`target_values` takes): ``{"kind": "cars"|"box"|"disc", ...its sizes}``."""
    if car.target == "cars":
        return {
            "kind": "cars",
            "ego_length_m": car.length_m,
            "ego_width_m": car.width_m,
            "other_length_m": car.other_length_m,
            "other_width_m": car.other_width_m,
        }
    if car.target == "box":
        return {
            "kind": "box",
            "half_length_m": car.collision_half_length_m,
            "half_width_m": car.collision_half_width_m,
        }
    return {"kind": "disc", "radius_m": car.collision_radius_m}


def target_reach_m(spec: dict) -> float:
    """Largest centre distance at which the target can hold (l <= 0 only within it)."""
    if spec["kind"] == "disc":
        return float(spec["radius_m"])
    if spec["kind"] == "box":
        return float(math.hypot(spec["half_length_m"], spec["half_width_m"]))
    return 0.5 * (
        math.hypot(spec["ego_length_m"], spec["ego_width_m"])
        + math.hypot(spec["other_length_m"], spec["other_width_m"])
    )


def car_pair_signed_distance(
    x: np.ndarray,
    y: np.ndarray,
    psi: float,
    ego_half_m: tuple[float, float],
    other_half_m: tuple[float, float],
) -> np.ndarray:
    """Signed distance between the ego's box (centred, axis-aligned) and the other car's box centred
    at (x, y) with heading psi: the distance between them when apart, minus the penetration depth
    when they overlap. It is the signed distance from (x, y) to the Minkowski sum of the two boxes,
    a convex polygon (an octagon at oblique psi), computed exactly.
    """
    from scipy.spatial import ConvexHull

    a, b = ego_half_m
    c, d = other_half_m
    corners = np.array([[1, 1], [-1, 1], [-1, -1], [1, -1]], dtype=np.float64)
    rot = np.array([[math.cos(psi), -math.sin(psi)], [math.sin(psi), math.cos(psi)]])
    sums = (corners * (a, b))[:, None, :] + ((corners * (c, d)) @ rot.T)[None, :, :]
    pts = sums.reshape(-1, 2)
    poly = pts[ConvexHull(pts).vertices]  # counter-clockwise
    p = np.stack(np.broadcast_arrays(np.asarray(x, float), np.asarray(y, float)), -1)
    v0, v1 = poly, np.roll(poly, -1, axis=0)
    edge = v1 - v0
    length = np.linalg.norm(edge, axis=1)
    normal = np.stack([edge[:, 1], -edge[:, 0]], -1) / length[:, None]  # outward for CCW
    rel = p[..., None, :] - v0
    plane = np.einsum("...ke,ke->...k", rel, normal)
    inside_value = plane.max(-1)
    t = np.clip(np.einsum("...ke,ke->...k", rel, edge) / (length**2), 0.0, 1.0)
    closest = v0 + t[..., None] * edge
    seg = np.linalg.norm(p[..., None, :] - closest, axis=-1).min(-1)
    return np.where(inside_value <= 0.0, inside_value, seg)


def target_values(
    grid: Grid,
    kind: str,
    *,
    half_length_m: float = 3.5,
    half_width_m: float = 1.5,
    radius_m: float = 3.0,
    ego_length_m: float = 4.6,
    ego_width_m: float = 2.1,
    other_length_m: float = 4.6,
    other_width_m: float = 2.1,
) -> np.ndarray:
    """l(s) on the grid (float64). ``cars``: signed distance between the two cars' boxes (depends on
    x, y and psi; zero at contact); ``box``: signed distance to |x|<=hl, |y|<=hw; ``disc``: to a disc."""
    cv = grid.coordinate_vectors()
    x = cv[0].reshape((-1,) + (1,) * (grid.ndim - 1))
    y = cv[1].reshape((1, -1) + (1,) * (grid.ndim - 2))
    if kind == "disc":
        l2 = np.sqrt(x * x + y * y) - radius_m
    elif kind == "box":
        qx, qy = np.abs(x) - half_length_m, np.abs(y) - half_width_m
        outside = np.sqrt(np.maximum(qx, 0) ** 2 + np.maximum(qy, 0) ** 2)
        l2 = outside + np.minimum(np.maximum(qx, qy), 0.0)
    elif kind == "cars":
        if grid.ndim < 3:
            raise ValueError("the cars target needs a psi dimension")
        xx, yy = np.meshgrid(cv[0], cv[1], indexing="ij")
        slabs = [
            car_pair_signed_distance(
                xx, yy, float(p), (ego_length_m / 2, ego_width_m / 2), (other_length_m / 2, other_width_m / 2)
            )
            for p in cv[2]
        ]
        l2 = np.stack(slabs, -1).reshape(xx.shape + (len(cv[2]),) + (1,) * (grid.ndim - 3))
    else:
        raise ValueError(f"unknown target {kind!r} (cars, box or disc)")
    return np.broadcast_to(l2, grid.shape).copy()
