"""Lanelet2 maps (OSM XML) as lane centerlines in a log's metric frame.

Two backends give the same :class:`LaneMap`:

- ``"lanelet2"``: the ``lanelet2`` package (``lanelet2.io.load`` with a ``UtmProjector`` at the
  origin; centerlines from Lanelet2; successors from its routing graph for German vehicle rules).
- ``"osm"``: a small reader of the OSM XML for machines without lanelet2: nodes projected with our
  own UTM (transverse Mercator, WGS84, Snyder 1987 series) relative to the origin, which is what
  Lanelet2's ``UtmProjector`` does; centerlines as the mean of the two bounds resampled to a
  common arc-length parameter; successors where a lanelet's bounds end at the nodes where the other's
  bounds start.

The origin is the recording's ``originLat/originLon`` (``common.logs.map_origin``); with that, the
TAF-BW logs' x, y are the map's x, y. INTERACTION maps use the origin (0, 0).
``backend="auto"`` uses lanelet2 when it imports, else the XML reader.
"""

from __future__ import annotations

import math
import xml.etree.ElementTree as ET
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np

__all__ = [
    "MapError",
    "Lane",
    "LaneMatch",
    "LaneMap",
    "load_map",
    "load_map_for_log",
    "map_warnings",
    "MAP_MISMATCH_M",
    "utm_project",
    "lanelet2_available",
    "VEHICLE_SUBTYPES",
]

#: lanelet subtypes a car drives on (Lanelet2 default subtype is "road")
VEHICLE_SUBTYPES = frozenset({"road", "highway", "play_street", "emergency_lane", "bus_lane"})
MAX_MAP_BYTES = 64 * 1024 * 1024
_CENTERLINE_STEP_M = 1.0


class MapError(ValueError):
    """A map cannot be read or used; the message names the file."""


def lanelet2_available() -> bool:
    """Whether the lanelet2 package imports here."""
    try:
        import lanelet2
        import lanelet2.io  # noqa: F401
    except Exception:  # ImportError, or a broken binary wheel
        return False
    return True


# -------------------------------------------------------------------------------- projection

_A = 6378137.0
_F = 1.0 / 298.257223563
_E2 = _F * (2.0 - _F)
_EP2 = _E2 / (1.0 - _E2)
_K0 = 0.9996


def _utm_zone(lon_deg: float) -> int:
    return int(math.floor((lon_deg + 180.0) / 6.0)) % 60 + 1


def _tm_forward(lat_deg: np.ndarray, lon_deg: np.ndarray, lon0_deg: float) -> tuple[np.ndarray, np.ndarray]:
    """Transverse Mercator (Snyder 1987, eqs. 8-9 to 8-13), WGS84, scale k0; metres, no offsets."""
    phi = np.radians(lat_deg)
    lam = np.radians(lon_deg - lon0_deg)
    e2, ep2 = _E2, _EP2
    sin, cos, tan = np.sin(phi), np.cos(phi), np.tan(phi)
    n = _A / np.sqrt(1.0 - e2 * sin * sin)
    t = tan * tan
    c = ep2 * cos * cos
    a = cos * lam
    e4, e6 = e2 * e2, e2 * e2 * e2
    m = _A * (
        (1 - e2 / 4 - 3 * e4 / 64 - 5 * e6 / 256) * phi
        - (3 * e2 / 8 + 3 * e4 / 32 + 45 * e6 / 1024) * np.sin(2 * phi)
        + (15 * e4 / 256 + 45 * e6 / 1024) * np.sin(4 * phi)
        - (35 * e6 / 3072) * np.sin(6 * phi)
    )
    x = _K0 * n * (a + (1 - t + c) * a**3 / 6 + (5 - 18 * t + t * t + 72 * c - 58 * ep2) * a**5 / 120)
    y = _K0 * (
        m
        + n
        * tan
        * (
            a * a / 2
            + (5 - t + 9 * c + 4 * c * c) * a**4 / 24
            + (61 - 58 * t + t * t + 600 * c - 330 * ep2) * a**6 / 720
        )
    )
    return x, y


def utm_project(lat_deg: Any, lon_deg: Any, origin: tuple[float, float]) -> tuple[np.ndarray, np.ndarray]:
    """Metric (x east, y north) of lat/lon in the UTM zone of ``origin``, relative to the origin."""
    lat0, lon0 = origin
    zone_lon0 = (_utm_zone(lon0) - 1) * 6 - 180 + 3
    x, y = _tm_forward(
        np.asarray(lat_deg, dtype=np.float64), np.asarray(lon_deg, dtype=np.float64), zone_lon0
    )
    x0, y0 = _tm_forward(np.array(lat0, dtype=np.float64), np.array(lon0, dtype=np.float64), zone_lon0)
    return x - x0, y - y0


# -------------------------------------------------------------------------------- the map


@dataclass(frozen=True)
class Lane:
    """One lanelet: centerline, left and right bounds (m, map frame), and its graph neighbours."""

    id: int
    centerline: np.ndarray
    left: np.ndarray
    right: np.ndarray
    subtype: str
    successors: tuple[int, ...]
    predecessors: tuple[int, ...]

    @property
    def length_m(self) -> float:
        return float(np.sum(np.hypot(*np.diff(self.centerline, axis=0).T)))


class LaneMatch(NamedTuple):
    """A lane near a pose: distance (m) to its centerline, arc length there, heading difference."""

    lane_id: int
    distance_m: float
    s_m: float
    heading_diff_rad: float


@dataclass(frozen=True)
class LaneMap:
    """Vehicle lanes of one map, in a metric frame with the given (lat, lon) origin."""

    path: Path
    origin: tuple[float, float]
    backend: str
    lanes: dict[int, Lane]
    _seg: dict[str, np.ndarray] = field(repr=False, compare=False)

    @property
    def lane_ids(self) -> list[int]:
        """Lane ids in the order of :attr:`centerlines`."""
        return sorted(self.lanes)

    @property
    def centerlines(self) -> list[np.ndarray]:
        """Centerline polylines (N, 2), in the order of :attr:`lane_ids`."""
        return [self.lanes[k].centerline for k in self.lane_ids]

    def successors(self, lane_id: int) -> tuple[int, ...]:
        return self._lane(lane_id).successors

    def predecessors(self, lane_id: int) -> tuple[int, ...]:
        return self._lane(lane_id).predecessors

    def _lane(self, lane_id: int) -> Lane:
        try:
            return self.lanes[lane_id]
        except KeyError:
            raise MapError(f"{self.path}: no lane {lane_id}") from None

    def _nearest(self, x: np.ndarray, y: np.ndarray) -> dict[str, np.ndarray]:
        """Per query point and lane: distance to the centerline, arc length and segment heading."""
        sg = self._seg
        ax, ay = sg["ax"][None, :], sg["ay"][None, :]
        dx, dy, L = sg["dx"][None, :], sg["dy"][None, :], sg["len"][None, :]
        px, py = x[:, None] - ax, y[:, None] - ay
        u = np.clip((px * dx + py * dy) / np.maximum(L * L, 1e-12), 0.0, 1.0)
        dist = np.hypot(px - u * dx, py - u * dy)
        return {"dist": dist, "s": sg["s0"][None, :] + u * L}

    def distance_to_centerlines(
        self, x: Any, y: Any, psi: Any = None, max_heading_diff_rad: float = math.pi / 4
    ) -> np.ndarray:
        """Distance (m) from each point to the nearest centerline of any lane; vectorised.

        With headings ``psi`` (rad), only centerline segments whose direction is within
        ``max_heading_diff_rad`` of the point's heading count (inf where none does): a car must lie on
        a lane running its way, which is a much sharper test of map alignment than any lane at all.
        """
        x = np.atleast_1d(np.asarray(x, dtype=np.float64))
        y = np.atleast_1d(np.asarray(y, dtype=np.float64))
        h = None if psi is None else np.broadcast_to(np.asarray(psi, dtype=np.float64), x.shape)
        out = np.empty(x.shape[0])
        step = max(1, 2_000_000 // max(1, self._seg["ax"].shape[0]))
        for lo in range(0, x.shape[0], step):
            dist = self._nearest(x[lo : lo + step], y[lo : lo + step])["dist"]
            if h is not None:
                diff = np.abs(
                    (self._seg["psi"][None, :] - h[lo : lo + step, None] + math.pi) % (2 * math.pi) - math.pi
                )
                dist = np.where(diff <= max_heading_diff_rad, dist, np.inf)
            out[lo : lo + step] = np.min(dist, axis=1)
        return out

    def lanes_near(
        self,
        x: float,
        y: float,
        psi: float | None = None,
        radius: float = 3.0,
        max_heading_diff_rad: float = math.pi / 3,
    ) -> list[LaneMatch]:
        """Lanes whose centerline passes within ``radius`` (m) of (x, y), nearest first.

        With a heading ``psi`` (rad), lanes whose direction there differs by more than
        ``max_heading_diff_rad`` are left out (the oncoming lane is not the car's lane).
        """
        if not all(math.isfinite(v) for v in (x, y, radius)) or radius <= 0:
            raise MapError("lanes_near needs finite x, y and radius > 0")
        if psi is not None and not math.isfinite(psi):
            raise MapError("lanes_near needs a finite psi")
        sg = self._seg
        near = self._nearest(np.array([x]), np.array([y]))
        dist, s = near["dist"][0], near["s"][0]
        best: dict[int, LaneMatch] = {}
        for j in np.nonzero(dist <= radius)[0]:
            lane = int(sg["lane"][j])
            hd = 0.0 if psi is None else float((sg["psi"][j] - psi + math.pi) % (2 * math.pi) - math.pi)
            if psi is not None and abs(hd) > max_heading_diff_rad:
                continue
            m = LaneMatch(lane, float(dist[j]), float(s[j]), hd)
            if lane not in best or m.distance_m < best[lane].distance_m:
                best[lane] = m
        return sorted(best.values(), key=lambda m: (m.distance_m, m.lane_id))

    def lane_sequences(self, lane_id: int, length_m: float, max_branches: int = 64) -> list[tuple[int, ...]]:
        """Successor chains starting at ``lane_id`` until they cover ``length_m`` or end."""
        out: list[tuple[int, ...]] = []
        stack: list[tuple[tuple[int, ...], float]] = [((lane_id,), self._lane(lane_id).length_m)]
        while stack and len(out) < max_branches:
            seq, covered = stack.pop()
            nxt = [n for n in self.successors(seq[-1]) if n not in seq]
            if covered >= length_m or not nxt:
                out.append(seq)
                continue
            for n in sorted(nxt, reverse=True):
                stack.append((seq + (n,), covered + self.lanes[n].length_m))
        return sorted(out)

    def centerline_of(self, lane_ids: tuple[int, ...] | list[int]) -> np.ndarray:
        """The joined centerline (N, 2) of a chain of lanes (repeated joint points dropped)."""
        parts = [self._lane(k).centerline for k in lane_ids]
        pts = np.vstack(parts)
        keep = np.ones(pts.shape[0], dtype=bool)
        keep[1:] = np.hypot(*np.diff(pts, axis=0).T) > 1e-6
        return pts[keep]


def _build_index(lanes: dict[int, Lane]) -> dict[str, np.ndarray]:
    cols: dict[str, list[np.ndarray]] = {k: [] for k in ("ax", "ay", "dx", "dy", "len", "s0", "psi", "lane")}
    for lid in sorted(lanes):
        c = lanes[lid].centerline
        d = np.diff(c, axis=0)
        L = np.hypot(d[:, 0], d[:, 1])
        cols["ax"].append(c[:-1, 0])
        cols["ay"].append(c[:-1, 1])
        cols["dx"].append(d[:, 0])
        cols["dy"].append(d[:, 1])
        cols["len"].append(L)
        cols["s0"].append(np.concatenate(([0.0], np.cumsum(L)[:-1])))
        cols["psi"].append(np.arctan2(d[:, 1], d[:, 0]))
        cols["lane"].append(np.full(L.shape[0], lid, dtype=np.int64))
    return {k: np.concatenate(v) if v else np.zeros(0) for k, v in cols.items()}


def _resample(poly: np.ndarray, n: int) -> np.ndarray:
    d = np.hypot(*np.diff(poly, axis=0).T)
    s = np.concatenate(([0.0], np.cumsum(d)))
    if s[-1] <= 0:
        return np.repeat(poly[:1], n, axis=0)
    q = np.linspace(0.0, s[-1], n)
    return np.stack([np.interp(q, s, poly[:, 0]), np.interp(q, s, poly[:, 1])], axis=1)


def _centerline(left: np.ndarray, right: np.ndarray) -> np.ndarray:
    """Mean of the two bounds at equal fractions of their arc lengths (about 1 m steps)."""
    length = max(float(np.sum(np.hypot(*np.diff(b, axis=0).T))) for b in (left, right))
    n = max(2, int(math.ceil(length / _CENTERLINE_STEP_M)) + 1)
    return 0.5 * (_resample(left, n) + _resample(right, n))


# -------------------------------------------------------------------------------- backends


def _load_osm_xml(path: Path, origin: tuple[float, float], vehicle_only: bool) -> dict[int, Lane]:
    if path.stat().st_size > MAX_MAP_BYTES:
        raise MapError(f"{path}: larger than {MAX_MAP_BYTES} bytes")
    try:
        root = ET.parse(path).getroot()
    except ET.ParseError as e:
        raise MapError(f"{path}: not valid XML: {e}") from None
    if root.tag != "osm":
        raise MapError(f"{path}: root element is <{root.tag}>, expected <osm>")
    ids, lats, lons = [], [], []
    for nd in root.iter("node"):
        try:
            ids.append(int(nd.attrib["id"]))
            lats.append(float(nd.attrib["lat"]))
            lons.append(float(nd.attrib["lon"]))
        except (KeyError, ValueError):
            raise MapError(f"{path}: node {nd.attrib.get('id', '?')} lacks a valid id/lat/lon") from None
    if not all(math.isfinite(v) for v in lats + lons):
        raise MapError(f"{path}: non-finite node coordinates")
    x, y = utm_project(np.array(lats), np.array(lons), origin)
    node_xy = {i: (float(a), float(b)) for i, a, b in zip(ids, x, y)}
    ways: dict[int, list[int]] = {}
    for w in root.iter("way"):
        try:
            ways[int(w.attrib["id"])] = [int(n.attrib["ref"]) for n in w.iter("nd")]
        except (KeyError, ValueError):
            raise MapError(f"{path}: way {w.attrib.get('id', '?')} is malformed") from None
    raw: dict[int, tuple[list[int], list[int], str]] = {}
    for rel in root.iter("relation"):
        tags = {t.attrib.get("k"): t.attrib.get("v") for t in rel.iter("tag")}
        if tags.get("type") != "lanelet":
            continue
        rid = int(rel.attrib["id"])
        subtype = tags.get("subtype") or "road"
        if vehicle_only and subtype not in VEHICLE_SUBTYPES:
            continue
        members = {
            m.attrib.get("role"): m.attrib.get("ref", "")
            for m in rel.iter("member")
            if m.attrib.get("type") == "way"
        }
        try:
            left_w, right_w = ways[int(members["left"])], ways[int(members["right"])]
        except (KeyError, TypeError, ValueError):
            raise MapError(f"{path}: lanelet {rid} lacks a left or right bound way") from None
        if len(left_w) < 2 or len(right_w) < 2 or any(n not in node_xy for n in left_w + right_w):
            raise MapError(f"{path}: lanelet {rid} has a bound with < 2 points or unknown nodes")
        # like Lanelet2: make the bounds run the same way, then orient the lanelet so that its left
        # bound is on the left of the direction of travel (checked against lanelet2 1.2 on the
        # TAF-BW maps: same bounds, same successors)
        L0, L1 = np.array(node_xy[left_w[0]]), np.array(node_xy[left_w[-1]])
        R0, R1 = np.array(node_xy[right_w[0]]), np.array(node_xy[right_w[-1]])
        if np.hypot(*(L0 - R0)) + np.hypot(*(L1 - R1)) > np.hypot(*(L0 - R1)) + np.hypot(*(L1 - R0)):
            right_w = right_w[::-1]
        left = np.array([node_xy[n] for n in left_w])
        right = np.array([node_xy[n] for n in right_w])
        n = 16
        lr, rr = _resample(left, n), _resample(right, n)
        tangent = np.gradient(0.5 * (lr + rr), axis=0)
        side = lr - rr
        if np.sum(tangent[:, 0] * side[:, 1] - tangent[:, 1] * side[:, 0]) < 0:
            left_w, right_w = left_w[::-1], right_w[::-1]
        raw[rid] = (left_w, right_w, subtype)
    # successors: b follows a where a's bounds end at the nodes where b's bounds start
    starts: dict[tuple[int, int], list[int]] = {}
    for rid, (lw, rw, _) in raw.items():
        starts.setdefault((lw[0], rw[0]), []).append(rid)
    succ = {rid: tuple(sorted(starts.get((lw[-1], rw[-1]), []))) for rid, (lw, rw, _) in raw.items()}
    pred: dict[int, list[int]] = {rid: [] for rid in raw}
    for a, bs in succ.items():
        for b in bs:
            pred[b].append(a)
    lanes = {}
    for rid, (lw, rw, subtype) in raw.items():
        left = np.array([node_xy[n] for n in lw])
        right = np.array([node_xy[n] for n in rw])
        lanes[rid] = Lane(
            rid, _centerline(left, right), left, right, subtype, succ[rid], tuple(sorted(pred[rid]))
        )
    return lanes


def _load_lanelet2(path: Path, origin: tuple[float, float], vehicle_only: bool) -> dict[int, Lane]:
    import lanelet2
    import lanelet2.io
    from lanelet2.projection import UtmProjector

    projector = UtmProjector(lanelet2.io.Origin(origin[0], origin[1]))
    try:
        lmap, errors = lanelet2.io.loadRobust(str(path), projector)
    except Exception as e:  # lanelet2 raises its own RuntimeError subclasses
        raise MapError(f"{path}: lanelet2 cannot load it: {e}") from None
    if len(lmap.laneletLayer) == 0 and errors:
        raise MapError(f"{path}: lanelet2: {errors[0]}")
    rules = lanelet2.traffic_rules.create(
        lanelet2.traffic_rules.Locations.Germany, lanelet2.traffic_rules.Participants.Vehicle
    )
    graph = lanelet2.routing.RoutingGraph(lmap, rules)
    lanes = {}
    for ll in lmap.laneletLayer:
        subtype = ll.attributes["subtype"] if "subtype" in ll.attributes else "road"
        if vehicle_only and subtype not in VEHICLE_SUBTYPES:
            continue
        cl = np.array([(p.x, p.y) for p in ll.centerline], dtype=np.float64)
        left = np.array([(p.x, p.y) for p in ll.leftBound], dtype=np.float64)
        right = np.array([(p.x, p.y) for p in ll.rightBound], dtype=np.float64)
        lanes[int(ll.id)] = Lane(
            int(ll.id),
            cl,
            left,
            right,
            subtype,
            tuple(sorted(int(n.id) for n in graph.following(ll))),
            tuple(sorted(int(n.id) for n in graph.previous(ll))),
        )
    return lanes


def load_map(
    osm_path: str | Path,
    origin: tuple[float, float] | None = None,
    *,
    backend: str = "auto",
    vehicle_only: bool = True,
) -> LaneMap:
    """Read a Lanelet2 OSM map; ``origin`` is (lat, lon) of the metric frame (default (0, 0))."""
    path = Path(osm_path)
    if not path.is_file():
        raise MapError(f"{path}: no such map file")
    origin = (0.0, 0.0) if origin is None else (float(origin[0]), float(origin[1]))
    if not (-90 <= origin[0] <= 90 and -180 <= origin[1] <= 180):
        raise MapError(f"{path}: origin {origin} is not a valid (lat, lon)")
    if backend == "auto":
        backend = "lanelet2" if lanelet2_available() else "osm"
    if backend == "lanelet2":
        lanes = _load_lanelet2(path, origin, vehicle_only)
    elif backend == "osm":
        lanes = _load_osm_xml(path, origin, vehicle_only)
    else:
        raise ValueError(f"backend must be 'auto', 'lanelet2' or 'osm', not {backend!r}")
    lanes = {k: v for k, v in lanes.items() if v.centerline.shape[0] >= 2}
    keep = set(lanes)  # neighbours only among the lanes kept
    lanes = {
        k: replace(
            v,
            successors=tuple(n for n in v.successors if n in keep),
            predecessors=tuple(n for n in v.predecessors if n in keep),
        )
        for k, v in lanes.items()
    }
    if not lanes:
        raise MapError(f"{path}: no lanelets")
    for lane in lanes.values():
        for a in (lane.centerline, lane.left, lane.right):
            a.setflags(write=False)
    return LaneMap(path=path, origin=origin, backend=backend, lanes=lanes, _seg=_build_index(lanes))


def load_map_for_log(log_path: str | Path, *, backend: str = "auto") -> LaneMap | None:
    """The map of a log file in the log's frame (origin from meta_data.csv), or None if it has none."""
    from nabrt.common.logs import find_map, map_origin

    osm = find_map(log_path)
    return None if osm is None else load_map(osm, map_origin(log_path), backend=backend)


#: median distance (m) of a log's vehicle positions to the nearest lane centreline above which a map
#: is reported as not matching the log (vehicles on their lanes: well under 2 m)
MAP_MISMATCH_M = 5.0


def map_warnings(log_path: str | Path, map_path: str | Path, max_points: int = 4000) -> list[str]:
    """Warnings about using ``map_path`` with the log at ``log_path``: an origin that defaulted to
    (0, 0) (no ``meta_data.csv`` beside the log), and a map whose lanes are far from the log's tracks
    (median distance of vehicle positions to the nearest centreline > :data:`MAP_MISMATCH_M`).
    Raises ``common.maps.MapError`` / ``common.logs.LogError`` for unreadable files."""
    from nabrt.common.logs import load_log, map_origin, read_meta

    out = []
    log_path = Path(log_path)
    if read_meta(log_path) is None:
        out.append(
            f"{log_path} has no meta_data.csv beside it: its origin defaulted to (0, 0) (lat, lon), so "
            f"the map is projected as if the log's frame were centred there"
        )
    lane_map = load_map(map_path, map_origin(log_path))
    log = load_log(log_path)
    xs = [np.asarray(t.x, dtype=np.float64) for t in log.vehicles()]
    ys = [np.asarray(t.y, dtype=np.float64) for t in log.vehicles()]
    if not xs:
        return out
    x, y = np.concatenate(xs), np.concatenate(ys)
    if x.size > max_points:  # an even subsample: the median does not need every sample
        idx = np.linspace(0, x.size - 1, max_points).astype(np.int64)
        x, y = x[idx], y[idx]
    d = lane_map.distance_to_centerlines(x, y)
    med, p90 = float(np.median(d)), float(np.percentile(d, 90))
    if med > MAP_MISMATCH_M:
        out.append(
            f"map {map_path} does not match {log_path.name}: the median distance of its vehicle positions "
            f"to the nearest lane centreline is {med:.1f} m (90th percentile {p90:.1f} m, {x.size} "
            f"positions; above {MAP_MISMATCH_M:g} m): predictions fall back to the full bound (off map)"
        )
    return out
