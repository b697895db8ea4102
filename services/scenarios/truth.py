"""Ground truth of a log from its tracks: conflicts, who passed first, yields, collisions.

Pure geometry and time on the tracks (any objects with ``track_id, t_ms, x, y, psi, v, length,
width`` arrays, e.g. :class:`nabrt.services.scenarios.convert.Trajectory` or ``common.logs.Track``);
every threshold is a field of :class:`TruthRules`. The rules (also in ``SCENARIOS.md``):

- **Path.** A track's driven path is its positions resampled every ``step_m`` of arc length; the
  time a track *passes* an arc length is its first sample at or beyond it.
- **Conflict** (tracks A, B): P is the first point of B's path within ``join_m`` of A's path, and
  P_A its nearest point on A's path. Both must *approach* it from elsewhere: somewhere within
  ``approach_m`` before P (before P_A) B's path (A's path) is more than ``sep_m`` from the other's
  path, so car following, queueing, diverging paths and paths that never come near are no conflicts.
  The pair conflicts when both pass the point within ``time_gap_s`` of each other (or when they
  collide between ``pre_s`` before the first pass and the second pass); the one that
  passes earlier *passed first*. ``kind`` is ``merge`` when B stays within 1.5 ``join_m`` of A's
  path for ``merge_m`` after P, else ``cross``. Only the first such point of a pair counts.
- **Yield** (second car Y, first car X, X passes at t_X): in Y's samples before it reaches the
  point with times in [t_X - ``pre_s``, min(t_X + ``post_s``, t_Y)], Y's minimal speed v_min (first
  minimum) against its maximal speed v_ref in the ``ref_s`` before the slow stretch that holds the
  minimum (the samples just before it within ``plateau_mps`` of v_min: a car that stood waiting for
  several cars is compared with its speed before it stopped, so it yields to each). Y yielded when it
  dropped by at least ``min_drop_mps`` to at most ``ratio`` v_ref (or below ``stop_mps``: stopped),
  no other car but X was ahead on Y's path within ``leader_m`` of Y's front and short of the point at
  the minimum (else Y was queued behind that car), and the slowing mattered: driving on at its speed at the yield's
  start, Y would have reached the point no later than t_X + ``cf_margin_s``. The yield starts at
  the last sample before the slow stretch with v >= v_ref - 0.1 (v_ref - v_min) and ends at the first
  sample after it with v >= v_min + 0.5 (v_ref - v_min), or when Y reaches the point.
- **Collision**: the two footprints (rectangles length x width, centred, along psi) overlap at a
  common timestamp; each maximal run of overlapping frames of a pair is one collision, from its
  first to its last frame. A conflict whose two cars collide between ``pre_s`` before the first
  pass and ``time_gap_s`` after the second is resolved by the collision; else by a yield when
  there is one, else ``none``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from typing import Any, Protocol

import numpy as np
from scipy.spatial import cKDTree

from nabrt.common import logs

__all__ = [
    "TruthRules",
    "TrackLike",
    "Path",
    "Conflict",
    "Yield",
    "CollisionEvent",
    "driven_path",
    "find_conflicts",
    "find_yield",
    "find_collisions",
    "footprints_overlap",
    "extract_truth",
]


class TrackLike(logs.TrackLike, Protocol):
    """A track with its id (``common.logs.Track`` and hand-built tracks in the tests)."""

    @property
    def track_id(self) -> int: ...


@dataclass(frozen=True)
class TruthRules:
    step_m: float = 0.25
    join_m: float = 1.0
    sep_m: float = 2.0
    approach_m: float = 20.0
    merge_m: float = 5.0
    time_gap_s: float = 5.0
    pre_s: float = 6.0
    post_s: float = 1.0
    ref_s: float = 8.0
    min_drop_mps: float = 2.0
    ratio: float = 0.7
    stop_mps: float = 0.5
    plateau_mps: float = 0.5
    leader_m: float = 12.0
    cf_margin_s: float = 1.5
    min_path_m: float = 5.0

    def as_dict(self) -> dict[str, float]:
        return asdict(self)


@dataclass(frozen=True)
class Path:
    """A track's driven path: points every ``step_m`` (N, 2), their arc lengths, and the track's own
    arc length per sample (non-decreasing)."""

    xy: np.ndarray
    s: np.ndarray
    s_track: np.ndarray
    tree: cKDTree

    def pass_index(self, s: float) -> int:
        """Index of the track's first sample at or beyond arc length ``s`` (the last one if never)."""
        return min(int(np.searchsorted(self.s_track, s - 1e-9, side="left")), self.s_track.shape[0] - 1)


@dataclass(frozen=True)
class Conflict:
    a: int
    b: int
    kind: str  # "cross" or "merge"
    xy: tuple[float, float]  # the point P on b's path
    s_a: float
    s_b: float
    pass_a_ms: int
    pass_b_ms: int

    @property
    def first(self) -> int:
        return self.a if self.pass_a_ms <= self.pass_b_ms else self.b

    @property
    def second(self) -> int:
        return self.b if self.first == self.a else self.a

    @property
    def gap_s(self) -> float:
        return abs(self.pass_a_ms - self.pass_b_ms) / 1000.0


@dataclass(frozen=True)
class Yield:
    track: int
    other: int
    start_ms: int
    end_ms: int
    min_speed_mps: float
    ref_speed_mps: float
    stopped: bool


@dataclass(frozen=True)
class CollisionEvent:
    a: int
    b: int
    start_ms: int
    end_ms: int


def driven_path(track: TrackLike, step_m: float = 0.25) -> Path | None:
    """The track's path resampled every ``step_m`` (None for a track shorter than one step)."""
    xy = np.stack([np.asarray(track.x, dtype=np.float64), np.asarray(track.y, dtype=np.float64)], axis=1)
    if xy.shape[0] < 2:
        return None
    s_track = np.concatenate(([0.0], np.cumsum(np.hypot(*np.diff(xy, axis=0).T))))
    if s_track[-1] < step_m:
        return None
    uniq, first = np.unique(s_track, return_index=True)
    s = np.arange(0.0, s_track[-1] + 1e-9, step_m)
    pts = np.stack([np.interp(s, uniq, xy[first, 0]), np.interp(s, uniq, xy[first, 1])], axis=1)
    return Path(pts, s, s_track, cKDTree(pts))


def _approached(dist: np.ndarray, s: np.ndarray, s_star: float, rules: TruthRules) -> bool:
    window = (s >= s_star - rules.approach_m) & (s <= s_star)
    return bool(np.any(dist[window] > rules.sep_m))


def _conflict(
    ta: TrackLike, pa: Path, tb: TrackLike, pb: Path, rules: TruthRules, contacts_ms: Sequence[int] = ()
) -> Conflict | None:
    d_b, _ = pa.tree.query(pb.xy, distance_upper_bound=rules.approach_m + rules.sep_m)
    near = np.nonzero(d_b <= rules.join_m)[0]
    if near.size == 0:
        return None
    ib = int(near[0])
    s_b = float(pb.s[ib])
    _, ia = pa.tree.query(pb.xy[ib])
    s_a = float(pa.s[int(ia)])
    if not _approached(d_b, pb.s, s_b, rules):
        return None
    d_a, _ = pb.tree.query(pa.xy, distance_upper_bound=rules.approach_m + rules.sep_m)
    if not _approached(d_a, pa.s, s_a, rules):
        return None
    t_a = int(ta.t_ms[pa.pass_index(s_a)])
    t_b = int(tb.t_ms[pb.pass_index(s_b)])
    collided = any(min(t_a, t_b) - rules.pre_s * 1000 <= t <= max(t_a, t_b) for t in contacts_ms)
    if abs(t_a - t_b) > rules.time_gap_s * 1000.0 and not collided:
        return None
    after = (pb.s >= s_b) & (pb.s <= s_b + rules.merge_m)
    merge = pb.s[-1] >= s_b + rules.merge_m and bool(np.all(d_b[after] <= 1.5 * rules.join_m))
    return Conflict(
        int(ta.track_id),
        int(tb.track_id),
        "merge" if merge else "cross",
        (float(pb.xy[ib, 0]), float(pb.xy[ib, 1])),
        s_a,
        s_b,
        t_a,
        t_b,
    )


def find_conflicts(
    tracks: Sequence[TrackLike],
    rules: TruthRules = TruthRules(),
    paths: dict[int, Path | None] | None = None,
    collisions: Sequence[CollisionEvent] = (),
) -> list[Conflict]:
    """Every conflicting pair (rules in the module docstring), sorted by (first pass time, a, b).

    With ``collisions``, a pair that collided between ``pre_s`` before its first pass and its second
    pass conflicts whatever the time between the passes (the contact held them up)."""
    contacts: dict[tuple[int, int], list[int]] = {}
    for e in collisions:
        contacts.setdefault((min(e.a, e.b), max(e.a, e.b)), []).append(e.start_ms)
    paths = {} if paths is None else paths
    order = sorted(tracks, key=lambda t: int(t.track_id))
    for tr in order:
        if int(tr.track_id) not in paths:
            p = driven_path(tr, rules.step_m)
            paths[int(tr.track_id)] = p if p is not None and p.s[-1] >= rules.min_path_m else None
    slack = rules.time_gap_s * 1000.0
    boxes = {int(t.track_id): (np.min(t.x), np.max(t.x), np.min(t.y), np.max(t.y)) for t in order}
    out = []
    for i, ta in enumerate(order):
        pa = paths[int(ta.track_id)]
        if pa is None:
            continue
        for tb in order[i + 1 :]:
            pb = paths[int(tb.track_id)]
            if pb is None or ta.t_ms[-1] + slack < tb.t_ms[0] or tb.t_ms[-1] + slack < ta.t_ms[0]:
                continue
            ba, bb = boxes[int(ta.track_id)], boxes[int(tb.track_id)]
            if (
                ba[1] + rules.join_m < bb[0]
                or bb[1] + rules.join_m < ba[0]
                or ba[3] + rules.join_m < bb[2]
                or bb[3] + rules.join_m < ba[2]
            ):
                continue
            key = (min(int(ta.track_id), int(tb.track_id)), max(int(ta.track_id), int(tb.track_id)))
            c = _conflict(ta, pa, tb, pb, rules, contacts.get(key, ()))
            if c is not None:
                out.append(c)
    out.sort(key=lambda c: (min(c.pass_a_ms, c.pass_b_ms), c.a, c.b))
    return out


def _sample_at(track: TrackLike, t_ms: int) -> int | None:
    i = int(np.searchsorted(track.t_ms, t_ms))
    return i if i < track.t_ms.shape[0] and int(track.t_ms[i]) == t_ms else None


def _leader_ahead(
    y: TrackLike,
    py: Path,
    i: int,
    others: Sequence[TrackLike],
    exclude: int,
    rules: TruthRules,
    s_star: float = math.inf,
) -> bool:
    """Whether another car (not ``exclude``) is on Y's path ahead of Y's front within leader_m, and before
    the conflict point ``s_star``, at sample i (a car Y queues behind)."""
    t = int(y.t_ms[i])
    s_front = float(py.s_track[i]) + 0.5 * float(y.length[i])
    for z in others:
        if int(z.track_id) in (int(y.track_id), exclude):
            continue
        j = _sample_at(z, t)
        if j is None:
            continue
        dist, k = py.tree.query([float(z.x[j]), float(z.y[j])])
        if dist > 1.5 * rules.join_m:
            continue
        s_rear = float(py.s[int(k)]) - 0.5 * float(z.length[j])
        if s_front - 0.5 < s_rear <= min(s_front + rules.leader_m, s_star):
            return True
    return False


def find_yield(
    conflict: Conflict,
    tracks: dict[int, TrackLike],
    paths: dict[int, Path | None],
    rules: TruthRules = TruthRules(),
) -> Yield | None:
    """The second car's yield to the first in a conflict, or None (rules in the module docstring)."""
    x_id, y_id = conflict.first, conflict.second
    y, py = tracks[y_id], paths[y_id]
    if py is None:
        return None
    t_x = min(conflict.pass_a_ms, conflict.pass_b_ms)
    t_y = max(conflict.pass_a_ms, conflict.pass_b_ms)
    s_star = conflict.s_b if y_id == conflict.b else conflict.s_a
    t = np.asarray(y.t_ms, dtype=np.int64)
    v = np.asarray(y.v, dtype=np.float64)
    win = np.nonzero(
        (t >= t_x - rules.pre_s * 1000) & (t <= min(t_x + rules.post_s * 1000, t_y)) & (py.s_track < s_star)
    )[0]
    if win.size == 0:
        return None
    i_min = int(win[np.argmin(v[win])])
    v_min = float(v[i_min])
    i_0 = i_min  # back to the start of the slow stretch that holds the minimum
    while i_0 > 0 and v[i_0 - 1] <= v_min + rules.plateau_mps:
        i_0 -= 1
    ref = np.nonzero((t >= t[i_0] - rules.ref_s * 1000) & (t <= t[i_0]))[0]
    v_ref = float(np.max(v[ref]))
    drop = v_ref - v_min
    if drop < rules.min_drop_mps or not (v_min <= rules.stop_mps or v_min <= rules.ratio * v_ref):
        return None
    if _leader_ahead(y, py, i_min, list(tracks.values()), x_id, rules, s_star):
        return None
    i_s = i_0
    while i_s > ref[0] and v[i_s] < v_ref - 0.1 * drop:
        i_s -= 1
    v_s = max(float(v[i_s]), 0.1)
    t_cf = float(t[i_s]) + 1000.0 * (s_star - float(py.s_track[i_s])) / v_s
    if t_cf > t_x + rules.cf_margin_s * 1000.0:
        return None
    i_e = i_min
    while i_e < t.shape[0] - 1 and v[i_e] < v_min + 0.5 * drop and py.s_track[i_e] < s_star:
        i_e += 1
    return Yield(y_id, x_id, int(t[i_s]), int(t[i_e]), v_min, v_ref, v_min <= rules.stop_mps)


def _corners(
    x: np.ndarray, y: np.ndarray, psi: np.ndarray, length: np.ndarray, width: np.ndarray
) -> np.ndarray:
    """(N, 4, 2) footprint corners."""
    c, s = np.cos(psi), np.sin(psi)
    hl, hw = 0.5 * length, 0.5 * width
    fx, fy = np.array([1, 1, -1, -1]), np.array([1, -1, -1, 1])
    px = x[:, None] + fx[None] * (hl * c)[:, None] - fy[None] * (hw * s)[:, None]
    py = y[:, None] + fx[None] * (hl * s)[:, None] + fy[None] * (hw * c)[:, None]
    return np.stack([px, py], axis=2)


def footprints_overlap(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Separating-axis test of (N, 4, 2) rectangles a against b, per row: (N,) bool (touching = overlap)."""
    overlap = np.ones(a.shape[0], dtype=bool)
    for rect in (a, b):
        for k in range(2):
            axis = rect[:, k + 1] - rect[:, k]
            pa = np.einsum("nij,nj->ni", a, axis)
            pb = np.einsum("nij,nj->ni", b, axis)
            overlap &= (pa.max(axis=1) >= pb.min(axis=1)) & (pb.max(axis=1) >= pa.min(axis=1))
    return overlap


def find_collisions(tracks: Sequence[TrackLike], frame_ms: int = 100) -> list[CollisionEvent]:
    """Every run of overlapping footprints of a pair, sorted by (start, a, b)."""
    order = sorted(tracks, key=lambda t: int(t.track_id))
    out = []
    for i, ta in enumerate(order):
        for tb in order[i + 1 :]:
            common, ia, ib = np.intersect1d(ta.t_ms, tb.t_ms, assume_unique=True, return_indices=True)
            if common.size == 0:
                continue
            reach = 0.5 * (np.hypot(ta.length[ia], ta.width[ia]) + np.hypot(tb.length[ib], tb.width[ib]))
            close = np.hypot(ta.x[ia] - tb.x[ib], ta.y[ia] - tb.y[ib]) <= reach
            if not close.any():
                continue
            ia, ib, common = ia[close], ib[close], common[close]
            hit = footprints_overlap(
                _corners(ta.x[ia], ta.y[ia], ta.psi[ia], ta.length[ia], ta.width[ia]),
                _corners(tb.x[ib], tb.y[ib], tb.psi[ib], tb.length[ib], tb.width[ib]),
            )
            times = common[hit]
            if times.size == 0:
                continue
            cuts = np.nonzero(np.diff(times) > 1.5 * frame_ms)[0]
            starts = np.concatenate(([0], cuts + 1))
            ends = np.concatenate((cuts, [times.size - 1]))
            for s, e in zip(starts, ends):
                out.append(CollisionEvent(int(ta.track_id), int(tb.track_id), int(times[s]), int(times[e])))
    out.sort(key=lambda c: (c.start_ms, c.a, c.b))
    return out


def extract_truth(
    tracks: Sequence[TrackLike], rules: TruthRules = TruthRules(), frame_ms: int = 100
) -> dict[str, Any]:
    """Conflicts (with who passed first and how each was resolved), yields and collisions of a log,
    as plain JSON-ready data (times in ms, speeds in m/s, points in metres)."""
    by_id = {int(t.track_id): t for t in tracks}
    if len(by_id) != len(tracks):
        raise ValueError("duplicate track ids")
    for t in tracks:
        n = np.asarray(t.t_ms).shape[0]
        if any(np.asarray(getattr(t, k)).shape != (n,) for k in ("x", "y", "psi", "v", "length", "width")):
            raise ValueError(f"track {t.track_id}: arrays of different lengths")
        if n and np.any(np.diff(np.asarray(t.t_ms)) <= 0):
            raise ValueError(f"track {t.track_id}: times must increase")
    paths: dict[int, Path | None] = {}
    collisions = find_collisions(tracks, frame_ms)
    conflicts = find_conflicts(tracks, rules, paths, collisions)
    yields_out, conflicts_out = [], []
    for idx, c in enumerate(conflicts):
        t_first = min(c.pass_a_ms, c.pass_b_ms)
        t_second = max(c.pass_a_ms, c.pass_b_ms)
        hit = [
            k
            for k, e in enumerate(collisions)
            if {e.a, e.b} == {c.a, c.b}
            and t_first - rules.pre_s * 1000 <= e.start_ms <= t_second + rules.time_gap_s * 1000
        ]
        y = find_yield(c, by_id, paths, rules)
        resolution = "collision" if hit else ("yield" if y is not None else "none")
        if y is not None:
            yields_out.append(
                {
                    "track": y.track,
                    "for": y.other,
                    "conflict": idx,
                    "start_ms": y.start_ms,
                    "end_ms": y.end_ms,
                    "min_speed_mps": round(y.min_speed_mps, 3),
                    "ref_speed_mps": round(y.ref_speed_mps, 3),
                    "stopped": y.stopped,
                }
            )
        conflicts_out.append(
            {
                "tracks": [c.a, c.b],
                "kind": c.kind,
                "x": round(c.xy[0], 3),
                "y": round(c.xy[1], 3),
                "pass_ms": [c.pass_a_ms, c.pass_b_ms],
                "first": c.first,
                "second": c.second,
                "gap_s": round(c.gap_s, 3),
                "resolution": resolution,
                "collision": hit[0] if hit else None,
            }
        )
    return {
        "conflicts": conflicts_out,
        "yields": yields_out,
        "collisions": [
            {"tracks": [e.a, e.b], "start_ms": e.start_ms, "end_ms": e.end_ms} for e in collisions
        ],
        "counts": {
            "conflicts": len(conflicts_out),
            "yield_resolved": sum(c["resolution"] == "yield" for c in conflicts_out),
            "collision_resolved": sum(c["resolution"] == "collision" for c in conflicts_out),
            "yields": len(yields_out),
            "collisions": len(collisions),
        },
    }
