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

__all__ = ["candidate_lanes", "candidate_lanes_batch", "N_LANES", "LANE_POINTS", "LANE_SPACING_M"]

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


def _segment_index(lane_map: Any) -> dict[str, np.ndarray] | None:
    """The map's flat centreline-segment arrays (``common.maps.LaneMap``), or None for another map type."""
    sg = getattr(lane_map, "_seg", None)
    need = ("ax", "ay", "dx", "dy", "len", "s0", "psi", "lane")
    if not isinstance(sg, dict) or not all(k in sg for k in need):
        return None
    return sg


def candidate_lanes_batch(
    lane_map: Any,
    x: np.ndarray,
    y: np.ndarray,
    psi: np.ndarray,
    *,
    radius_m: float = 6.0,
    max_lanes: int = 4,
    max_heading_diff_rad: float = math.pi / 3,
) -> tuple[np.ndarray, np.ndarray]:
    """:func:`candidate_lanes` for N agents at once: (N, N_LANES, LANE_POINTS, 2) and (N, N_LANES).

    The distances from every agent to every centreline segment are one vectorised computation (in
    chunks), instead of one ``lanes_near`` call per agent: the per-agent cost that made a batch of
    one take milliseconds. The result is the same as calling :func:`candidate_lanes` per agent (a
    test checks it); maps without the segment index fall back to that loop."""
    x = np.asarray(x, np.float64).reshape(-1)
    y = np.asarray(y, np.float64).reshape(-1)
    psi = np.asarray(psi, np.float64).reshape(-1)
    n = x.shape[0]
    pts = np.zeros((n, N_LANES, LANE_POINTS, 2), np.float32)
    ok = np.zeros((n, N_LANES), np.float32)
    sg = _segment_index(lane_map)
    if sg is None or sg["ax"].shape[0] == 0:
        if sg is None:
            for i in range(n):
                pts[i], ok[i] = candidate_lanes(
                    lane_map, x[i], y[i], psi[i], radius_m=radius_m, max_lanes=max_lanes
                )
        return pts, ok
    finite = np.isfinite(x) & np.isfinite(y) & np.isfinite(psi)
    n_seg = sg["ax"].shape[0]
    step = max(1, 1_000_000 // n_seg)
    lane_of = sg["lane"]
    for lo in range(0, n, step):
        hi = min(n, lo + step)
        sel = np.arange(lo, hi)[finite[lo:hi]]
        if sel.size == 0:
            continue
        px = x[sel, None] - sg["ax"][None, :]
        py = y[sel, None] - sg["ay"][None, :]
        L = sg["len"][None, :]
        u = np.clip((px * sg["dx"][None, :] + py * sg["dy"][None, :]) / np.maximum(L * L, 1e-12), 0.0, 1.0)
        dist = np.hypot(px - u * sg["dx"][None, :], py - u * sg["dy"][None, :])
        hd = np.abs((sg["psi"][None, :] - psi[sel, None] + math.pi) % (2 * math.pi) - math.pi)
        good = (dist <= radius_m) & (hd <= max_heading_diff_rad)
        rows, cols = np.nonzero(good)
        if rows.size == 0:
            continue
        d_sel = dist[rows, cols]
        s_sel = sg["s0"][cols] + u[rows, cols] * sg["len"][cols]
        lanes_sel = lane_of[cols]
        # per (agent, lane) the nearest segment, then per agent nearest lanes first (ties by lane id),
        # exactly the order of LaneMap.lanes_near
        order = np.lexsort((lanes_sel, d_sel, rows))
        rows, d_sel, s_sel, lanes_sel = rows[order], d_sel[order], s_sel[order], lanes_sel[order]
        key = rows.astype(np.int64) * (int(lane_of.max()) + 1) + lanes_sel
        _, first = np.unique(key, return_index=True)
        first = np.sort(first)  # keeps the (row, distance, lane) order
        rows, d_sel, s_sel, lanes_sel = rows[first], d_sel[first], s_sel[first], lanes_sel[first]
        bounds = np.searchsorted(rows, np.arange(sel.size + 1))
        for r in range(sel.size):
            a, b = bounds[r], bounds[r + 1]
            if a == b:
                continue
            i = sel[r]
            cands: list[tuple[float, np.ndarray]] = []
            try:
                for j in range(a, min(b, a + max_lanes)):
                    for poly, cum in _branches(lane_map, int(lanes_sel[j])):
                        cands.append((float(d_sel[j]), _resample(poly, float(s_sel[j]), cum)))
                    if len(cands) >= N_LANES:
                        break
            except (ValueError, TypeError, KeyError, IndexError):
                continue
            cands.sort(key=lambda c: c[0])
            c, s = math.cos(psi[i]), math.sin(psi[i])
            for k, (_, p) in enumerate(cands[:N_LANES]):
                dx, dy = p[:, 0] - x[i], p[:, 1] - y[i]
                pts[i, k, :, 0] = c * dx + s * dy
                pts[i, k, :, 1] = -s * dx + c * dy
                ok[i, k] = 1.0
    return pts, ok
