"""A Lanelet2 map (OSM XML) from lane centre lines, widths and lane-to-lane links.

Rules (also in ``SCENARIOS.md``):

- One lanelet per lane, SUMO's internal (junction) lanes included; a lane shorter than
  :data:`MIN_LANE_M` is contracted (its predecessors link straight to its successors).
- The lane ends that a link joins (the end of ``a`` and the start of ``b`` for every link ``a -> b``,
  closed transitively) form a *port*: one centre point (the mean of the lanes' end points), one
  direction (the mean of their end tangents), one width (the mean), hence one left and one right
  node that all those lanelets share. Sharing the nodes is what makes Lanelet2 (and
  ``common.maps``' XML reader) see ``b`` as a successor of ``a``.
- Between the ports, each bound is the centre line offset by half the width along the left/right
  normal (mitred at the vertices), so the map's centre line is SUMO's lane shape.
- Nodes carry lat/lon: the metric points are inverted through ``common.maps.utm_project`` (the
  projection Lanelet2's ``UtmProjector`` uses) at the given origin, to about a micrometre, so the
  map loads back onto the same x, y with the recording's ``meta_data.csv`` origin.
- Tags as in the INTERACTION maps: bounds ``type=line_thin, subtype=dashed``; lanelets
  ``type=lanelet, subtype=road, location=urban, one_way=yes`` and ``sumo:lane=<id>``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from xml.sax.saxutils import quoteattr

import numpy as np

from nabrt.common.maps import utm_project

__all__ = [
    "LaneGeom",
    "MapBuild",
    "build_lanelets",
    "to_osm_xml",
    "latlon_of",
    "bound_problems",
    "MIN_LANE_M",
]

MIN_LANE_M = 0.5
_PORT_TOL_M = 1.0


@dataclass(frozen=True)
class LaneGeom:
    """One lane: id, centre polyline (N, 2) in metres, width (m)."""

    id: str
    shape: np.ndarray
    width_m: float


@dataclass(frozen=True)
class MapBuild:
    """Lanelets as node-id lists: ``nodes`` id -> (x, y); per lane ``(left ids, right ids)``; the links kept."""

    nodes: dict[int, tuple[float, float]]
    bounds: dict[str, tuple[list[int], list[int]]]
    links: tuple[tuple[str, str], ...]


def _length(p: np.ndarray) -> float:
    return float(np.sum(np.hypot(*np.diff(p, axis=0).T)))


def _clean(p: np.ndarray) -> np.ndarray:
    keep = np.ones(p.shape[0], dtype=bool)
    keep[1:] = np.hypot(*np.diff(p, axis=0).T) > 1e-6
    return p[keep]


def _unit(v: np.ndarray) -> np.ndarray:
    n = np.linalg.norm(v)
    if n < 1e-12:
        raise ValueError("zero-length direction")
    return v / n


def _left_normal(t: np.ndarray) -> np.ndarray:
    return np.array([-t[1], t[0]])


def _interior_offsets(p: np.ndarray, half_w: float) -> tuple[np.ndarray, np.ndarray]:
    """Left and right offsets of the interior vertices p[1:-1] (mitred, the miter capped at 2x)."""
    if p.shape[0] <= 2:
        return np.zeros((0, 2)), np.zeros((0, 2))
    seg = np.diff(p, axis=0)
    seg /= np.linalg.norm(seg, axis=1, keepdims=True)
    n = np.stack([-seg[:, 1], seg[:, 0]], axis=1)
    m = n[:-1] + n[1:]
    m /= np.maximum(np.linalg.norm(m, axis=1, keepdims=True), 1e-12)
    cos_half = np.sum(m * n[:-1], axis=1, keepdims=True)
    off = m * half_w / np.maximum(cos_half, 0.5)
    return p[1:-1] + off, p[1:-1] - off


def _forward(pts: np.ndarray, start: tuple[float, float], end: tuple[float, float]) -> list[np.ndarray]:
    """The interior bound points that keep the bound moving forward: each kept point lies ahead of the
    last kept one (towards the end) and turns by less than 90 degrees on to the end, so a bound never
    doubles back where a short, curved lane end meets its port."""
    kept: list[np.ndarray] = []
    last, stop = np.asarray(start, dtype=np.float64), np.asarray(end, dtype=np.float64)
    for p in pts:
        if np.dot(p - last, stop - last) > 0 and np.dot(stop - p, p - last) > 0:
            kept.append(p)
            last = p
    return kept


def build_lanelets(
    lanes: list[LaneGeom], links: list[tuple[str, str]] | tuple[tuple[str, str], ...]
) -> MapBuild:
    """Shared-node lanelet bounds for ``lanes`` connected by ``links`` (rules in the module docstring)."""
    geo = {}
    for ln in lanes:
        shape = _clean(np.asarray(ln.shape, dtype=np.float64))
        if shape.ndim != 2 or shape.shape[1] != 2 or not np.isfinite(shape).all():
            raise ValueError(f"lane {ln.id}: shape must be finite (N, 2)")
        if not (ln.width_m > 0 and math.isfinite(ln.width_m)):
            raise ValueError(f"lane {ln.id}: width must be finite and > 0")
        if ln.id in geo:
            raise ValueError(f"lane {ln.id}: duplicate id")
        geo[ln.id] = (shape, float(ln.width_m))
    succ: dict[str, set[str]] = {k: set() for k in geo}
    for a, b in links:
        if a not in geo or b not in geo:
            raise ValueError(f"link {a} -> {b} names an unknown lane")
        if a != b:
            succ[a].add(b)
    # contract lanes too short to carry a lanelet
    for lid in sorted(geo):
        shape, _ = geo[lid]
        if shape.shape[0] >= 2 and _length(shape) >= MIN_LANE_M:
            continue
        preds = [k for k, s in succ.items() if lid in s]
        for p in preds:
            succ[p].discard(lid)
            succ[p].update(s for s in succ[lid] if s != p)
        del succ[lid], geo[lid]
    keep_links = tuple(sorted((a, b) for a in succ for b in succ[a]))

    # ports: union-find over (lane, end) with end 0 = start, 1 = end
    parent: dict[tuple[str, int], tuple[str, int]] = {(k, e): (k, e) for k in geo for e in (0, 1)}

    def find(x: tuple[str, int]) -> tuple[str, int]:
        while parent[x] != x:
            parent[x] = parent[parent[x]]
            x = parent[x]
        return x

    for a, b in keep_links:
        ra, rb = find((a, 1)), find((b, 0))
        if ra != rb:
            parent[max(ra, rb)] = min(ra, rb)
    groups: dict[tuple[str, int], list[tuple[str, int]]] = {}
    for key in sorted(parent):
        groups.setdefault(find(key), []).append(key)

    nodes: dict[int, tuple[float, float]] = {}
    next_id = [1]

    def new_node(pt: np.ndarray) -> int:
        nid = next_id[0]
        next_id[0] += 1
        nodes[nid] = (float(pt[0]), float(pt[1]))
        return nid

    port_nodes: dict[tuple[str, int], tuple[int, int]] = {}
    for root in sorted(groups):
        members = groups[root]
        pts, dirs, widths = [], [], []
        for lid, end in members:
            shape, w = geo[lid]
            pts.append(shape[-1] if end else shape[0])
            dirs.append(_unit(shape[-1] - shape[-2]) if end else _unit(shape[1] - shape[0]))
            widths.append(w)
        centre = np.mean(pts, axis=0)
        spread = max(float(np.hypot(*(p - centre))) for p in pts)
        if spread > _PORT_TOL_M:
            raise ValueError(
                f"lanes {sorted({m[0] for m in members})} are linked but their ends are {spread:.2f} m apart"
            )
        normal = _left_normal(_unit(np.sum(dirs, axis=0)))
        half = 0.5 * float(np.mean(widths))
        ids = (new_node(centre + half * normal), new_node(centre - half * normal))
        for m in members:
            port_nodes[m] = ids
    bounds: dict[str, tuple[list[int], list[int]]] = {}
    for lid in sorted(geo):
        shape, w = geo[lid]
        (l0, r0), (l1, r1) = port_nodes[(lid, 0)], port_nodes[(lid, 1)]
        # vertices closer to an end than the half width would bend the offset backwards there
        arc = np.concatenate(([0.0], np.cumsum(np.hypot(*np.diff(shape, axis=0).T))))
        inner = (arc > 0.5 * w) & (arc < arc[-1] - 0.5 * w)
        inner[[0, -1]] = True
        inner_l, inner_r = _interior_offsets(shape[inner], 0.5 * w)
        left = [l0, *(new_node(p) for p in _forward(inner_l, nodes[l0], nodes[l1])), l1]
        right = [r0, *(new_node(p) for p in _forward(inner_r, nodes[r0], nodes[r1])), r1]
        bounds[lid] = (left, right)
    return MapBuild(nodes, bounds, keep_links)


def latlon_of(x: np.ndarray, y: np.ndarray, origin: tuple[float, float]) -> tuple[np.ndarray, np.ndarray]:
    """(lat, lon) whose ``utm_project`` at ``origin`` is (x, y): Newton steps on the forward projection."""
    x = np.asarray(x, dtype=np.float64)
    y = np.asarray(y, dtype=np.float64)
    lat0, lon0 = origin
    lat = lat0 + y / 111_320.0
    lon = lon0 + x / (111_320.0 * math.cos(math.radians(lat0)))
    h = 1e-6
    for _ in range(8):
        fx, fy = utm_project(lat, lon, origin)
        ex, ey = fx - x, fy - y
        if max(float(np.max(np.abs(ex), initial=0.0)), float(np.max(np.abs(ey), initial=0.0))) < 1e-7:
            break
        xa, ya = utm_project(lat + h, lon, origin)
        xo, yo = utm_project(lat, lon + h, origin)
        j11, j21 = (xa - fx) / h, (ya - fy) / h  # d(x, y)/d lat
        j12, j22 = (xo - fx) / h, (yo - fy) / h  # d(x, y)/d lon
        det = j11 * j22 - j12 * j21
        lat = lat - (j22 * ex - j12 * ey) / det
        lon = lon - (-j21 * ex + j11 * ey) / det
    return lat, lon


def to_osm_xml(build: MapBuild, origin: tuple[float, float]) -> str:
    """The Lanelet2 OSM XML of a build; ids: nodes 1..N, then ways, then lanelets (one id space)."""
    ids = sorted(build.nodes)
    xy = np.array([build.nodes[i] for i in ids], dtype=np.float64).reshape(-1, 2)
    lat, lon = latlon_of(xy[:, 0], xy[:, 1], origin)
    rows = ["<?xml version='1.0' encoding='UTF-8'?>", "<osm version='0.6' generator='nabrt-scenarios'>"]
    for i, la, lo in zip(ids, lat, lon):
        rows.append(f"  <node id='{i}' visible='true' lat='{la:.11f}' lon='{lo:.11f}' />")
    nid = (max(ids) if ids else 0) + 1
    lanelet_rows = []
    for lid in sorted(build.bounds):
        left, right = build.bounds[lid]
        way_ids = []
        for refs in (left, right):
            rows.append(f"  <way id='{nid}' visible='true'>")
            rows.extend(f"    <nd ref='{r}' />" for r in refs)
            rows.append("    <tag k='type' v='line_thin' />")
            rows.append("    <tag k='subtype' v='dashed' />")
            rows.append("  </way>")
            way_ids.append(nid)
            nid += 1
        lanelet_rows.append((lid, way_ids))
    for lid, (wl, wr) in lanelet_rows:
        rows.append(f"  <relation id='{nid}' visible='true'>")
        rows.append(f"    <member type='way' ref='{wl}' role='left' />")
        rows.append(f"    <member type='way' ref='{wr}' role='right' />")
        for k, v in (
            ("location", "urban"),
            ("one_way", "yes"),
            ("subtype", "road"),
            ("sumo:lane", lid),
            ("type", "lanelet"),
        ):
            rows.append(f"    <tag k='{k}' v={quoteattr(v)} />")
        rows.append("  </relation>")
        nid += 1
    rows.append("</osm>")
    return "\n".join(rows) + "\n"


def _segments_cross(p: np.ndarray, q: np.ndarray) -> bool:
    """Whether any segment of polyline p properly intersects any segment of polyline q."""
    a, b = p[:-1][:, None, :], p[1:][:, None, :]
    c, d = q[:-1][None, :, :], q[1:][None, :, :]

    def orient(u: np.ndarray, v: np.ndarray, w: np.ndarray) -> np.ndarray:
        return (v[..., 0] - u[..., 0]) * (w[..., 1] - u[..., 1]) - (v[..., 1] - u[..., 1]) * (
            w[..., 0] - u[..., 0]
        )

    o1, o2 = orient(a, b, c), orient(a, b, d)
    o3, o4 = orient(c, d, a), orient(c, d, b)
    return bool(np.any((o1 * o2 < 0) & (o3 * o4 < 0)))


def bound_problems(left: np.ndarray, right: np.ndarray, centerline: np.ndarray | None = None) -> list[str]:
    """What is wrong with one lanelet's bounds: crossing each other, or the left bound not on the left."""
    out = []
    left = np.asarray(left, dtype=np.float64)
    right = np.asarray(right, dtype=np.float64)
    if left.shape[0] < 2 or right.shape[0] < 2:
        return ["a bound has fewer than 2 points"]
    if _segments_cross(left, right):
        out.append("left and right bounds cross")
    c = 0.5 * (left[[0, -1]] + right[[0, -1]]) if centerline is None else np.asarray(centerline)[[0, -1]]
    t = c[1] - c[0]
    for name, i in (("start", 0), ("end", -1)):
        side = left[i] - right[i]
        if t[0] * side[1] - t[1] * side[0] <= 0:
            out.append(f"left bound not left of the direction of travel at the {name}")
    return out
