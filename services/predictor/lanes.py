"""Map features: the candidate lane paths ahead of an agent, in its own frame.

For every lane near the agent and roughly aligned with its heading (``LaneMap.lanes_near``), the
centreline from the agent's projection onwards is followed into its successors
(``LaneMap.lane_sequences``: each branch is a candidate, so a lane that splits into left / straight /
right gives three); the candidates of the nearest lanes are kept, up to ``N_LANES``, and each is
sampled at ``LANE_POINTS`` points spaced ``LANE_SPACING_M`` along it (a straight continuation past
the map's end).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

__all__ = ["candidate_lanes", "N_LANES", "LANE_POINTS", "LANE_SPACING_M"]

#: Map input: this many candidate lane paths, each sampled at LANE_POINTS points LANE_SPACING_M apart
#: (the model's input shape; ``features`` and ``model`` take them from here).
N_LANES = 3
LANE_POINTS = 12
LANE_SPACING_M = 4.0


def _resample(poly: np.ndarray, s0: float, cum: np.ndarray) -> np.ndarray:
    """LANE_POINTS points at s0, s0 + spacing, … along poly, extended straight past its end."""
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


_CACHE: dict[int, tuple[Any, dict[int, list[tuple[np.ndarray, np.ndarray]]]]] = {}


def _branches(lane_map: Any, lane_id: int) -> list[tuple[np.ndarray, np.ndarray]]:
    """(polyline, cumulative arc length) of every successor chain of a lane, long enough for any
    start point on it; cached per map (maps are immutable)."""
    entry = _CACHE.get(id(lane_map))
    if entry is None or entry[0] is not lane_map:
        if len(_CACHE) > 16:
            _CACHE.clear()
        entry = (lane_map, {})
        _CACHE[id(lane_map)] = entry
    cache = entry[1]
    if lane_id not in cache:
        own = float(lane_map.lanes[lane_id].length_m) if hasattr(lane_map, "lanes") else 0.0
        out = []
        for seq in lane_map.lane_sequences(lane_id, own + LANE_SPACING_M * LANE_POINTS, max_branches=N_LANES):
            poly = np.asarray(lane_map.centerline_of(seq), dtype=np.float64)
            if poly.ndim == 2 and poly.shape[0] >= 2:
                poly = poly[:, :2]
                cum = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(poly, axis=0).T))])
                out.append((poly, cum))
        cache[lane_id] = out
    return cache[lane_id]


def candidate_lanes(
    lane_map: Any, x: float, y: float, psi: float, *, radius_m: float = 6.0, max_lanes: int = 4
) -> tuple[np.ndarray, np.ndarray]:
    """(N_LANES, LANE_POINTS, 2) candidate lane paths in the agent frame and their (N_LANES,)
    validity flags; all-invalid when no lane is near (the agent is off the map).

    ``lane_map`` is a :class:`common.maps.LaneMap` (``lanes_near`` → ``LaneMatch`` nearest first,
    ``lane_sequences``, ``centerline_of``); a map error counts as no lane.
    """
    pts = np.zeros((N_LANES, LANE_POINTS, 2), np.float32)
    ok = np.zeros(N_LANES, np.float32)
    if not (math.isfinite(x) and math.isfinite(y) and math.isfinite(psi)):
        return pts, ok
    cands: list[tuple[float, np.ndarray]] = []
    try:
        near = list(lane_map.lanes_near(x, y, psi, radius_m))
        for m in near[:max_lanes]:
            for poly, cum in _branches(lane_map, int(m.lane_id)):
                cands.append((float(m.distance_m), _resample(poly, float(m.s_m), cum)))
            if len(cands) >= N_LANES:
                break
    except (ValueError, TypeError, KeyError, IndexError):
        return pts, ok
    cands.sort(key=lambda c: c[0])
    c, s = math.cos(psi), math.sin(psi)
    for k, (_, p) in enumerate(cands[:N_LANES]):
        dx, dy = p[:, 0] - x, p[:, 1] - y
        pts[k, :, 0] = c * dx + s * dy
        pts[k, :, 1] = -s * dx + c * dy
        ok[k] = 1.0
    return pts, ok
