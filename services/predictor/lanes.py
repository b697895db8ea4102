"""Map features: the candidate lane paths ahead of an agent, in its own frame.

For every lane near the agent and roughly aligned with its heading (``LaneMap.lanes_near``), the
centreline from the agent's projection onwards is followed into its successors (each branch is a
candidate, so a lane that splits into left / straight / right gives three); the candidates closest to
the agent laterally are kept, up to ``N_LANES``, and each is sampled at ``LANE_POINTS`` points spaced
``LANE_SPACING_M`` along it (a straight continuation past the map's end).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from services.predictor.features import LANE_POINTS, LANE_SPACING_M, N_LANES

__all__ = ["candidate_lanes"]


def _centerline(lane_map: Any, lane: Any) -> np.ndarray | None:
    """The (M, 2) centreline of a lane given as an index, an id or an object with ``centerline``."""
    cl = getattr(lane, "centerline", None)
    if cl is None:
        try:
            cl = lane_map.centerline(lane) if hasattr(lane_map, "centerline") else lane_map.centerlines[lane]
        except (KeyError, IndexError, TypeError):
            return None
    cl = np.asarray(cl, dtype=np.float64)
    if cl.ndim != 2 or cl.shape[0] < 2 or cl.shape[1] < 2:
        return None
    return cl[:, :2]


def _successors(lane_map: Any, lane: Any) -> list[Any]:
    fn = getattr(lane_map, "successors", None)
    try:
        if callable(fn):
            return list(fn(getattr(lane, "id", lane)))
        if isinstance(fn, dict):
            return list(fn.get(getattr(lane, "id", lane), ()))
    except (KeyError, IndexError, TypeError):
        return []
    return []


def _project(poly: np.ndarray, x: float, y: float) -> tuple[float, float]:
    """(arc length of the closest point, distance) of (x, y) to a polyline."""
    a = poly[:-1]
    d = np.diff(poly, axis=0)
    seg2 = np.maximum((d ** 2).sum(1), 1e-12)
    t = np.clip(((x - a[:, 0]) * d[:, 0] + (y - a[:, 1]) * d[:, 1]) / seg2, 0.0, 1.0)
    px = a[:, 0] + t * d[:, 0]
    py = a[:, 1] + t * d[:, 1]
    dist = np.hypot(px - x, py - y)
    j = int(np.argmin(dist))
    cum = np.concatenate([[0.0], np.cumsum(np.sqrt(seg2))])
    return float(cum[j] + t[j] * math.sqrt(seg2[j])), float(dist[j])


def _resample(poly: np.ndarray, s0: float) -> np.ndarray:
    """LANE_POINTS points at s0, s0 + spacing, … along poly, extended straight past its end."""
    seg = np.hypot(*np.diff(poly, axis=0).T)
    cum = np.concatenate([[0.0], np.cumsum(seg)])
    s = s0 + LANE_SPACING_M * np.arange(LANE_POINTS)
    x = np.interp(s, cum, poly[:, 0])
    y = np.interp(s, cum, poly[:, 1])
    beyond = s > cum[-1]
    if beyond.any():
        d = poly[-1] - poly[-2]
        u = d / max(float(np.hypot(*d)), 1e-9)
        x[beyond] = poly[-1, 0] + u[0] * (s[beyond] - cum[-1])
        y[beyond] = poly[-1, 1] + u[1] * (s[beyond] - cum[-1])
    return np.stack([x, y], -1)


def candidate_lanes(lane_map: Any, x: float, y: float, psi: float, *,
                    radius_m: float = 6.0, depth: int = 2) -> tuple[np.ndarray, np.ndarray]:
    """(N_LANES, LANE_POINTS, 2) candidate lane paths in the agent frame and their (N_LANES,)
    validity flags; all-invalid when no lane is near (the agent is off the map)."""
    pts = np.zeros((N_LANES, LANE_POINTS, 2), np.float32)
    ok = np.zeros(N_LANES, np.float32)
    if not (math.isfinite(x) and math.isfinite(y) and math.isfinite(psi)):
        return pts, ok
    try:
        near = list(lane_map.lanes_near(x, y, psi, radius_m))
    except (ValueError, TypeError, KeyError):
        return pts, ok
    cands: list[tuple[float, np.ndarray]] = []
    need = LANE_SPACING_M * LANE_POINTS
    for lane in near[:8]:
        cl = _centerline(lane_map, lane)
        if cl is None:
            continue
        s0, dist = _project(cl, x, y)
        branches = [(cl, [lane])]
        for _ in range(depth):
            grown = []
            for poly, chain in branches:
                seg_len = float(np.hypot(*np.diff(poly, axis=0).T).sum())
                succ = _successors(lane_map, chain[-1]) if seg_len - s0 < need else []
                added = False
                for nxt in succ[:3]:
                    ncl = _centerline(lane_map, nxt)
                    if ncl is None or nxt in chain:
                        continue
                    grown.append((np.vstack([poly, ncl[1:] if np.allclose(ncl[0], poly[-1]) else ncl]),
                                  chain + [nxt]))
                    added = True
                if not added:
                    grown.append((poly, chain))
            branches = grown
        for poly, _ in branches:
            cands.append((dist, _resample(poly, s0)))
    cands.sort(key=lambda c: c[0])
    c, s = math.cos(psi), math.sin(psi)
    for k, (_, p) in enumerate(cands[:N_LANES]):
        dx, dy = p[:, 0] - x, p[:, 1] - y
        pts[k, :, 0] = c * dx + s * dy
        pts[k, :, 1] = -s * dx + c * dy
        ok[k] = 1.0
    return pts, ok
