"""The (ego, other) pairs of a log that we verify, and the window of each.

``extract_pairs`` keeps the ordered pairs of vehicle tracks that come within ``range_m`` of each
other for at least ``min_overlap_s``; with ``interacting=True`` only those whose paths cross or merge
within a few seconds of each other (the rule is in ``_interacting``) or whose boxes come within
``contact_m`` of each other (rear-ends and other same-path conflicts: never dropped).
"""

from __future__ import annotations

from typing import TYPE_CHECKING, NamedTuple

import numpy as np

from nabrt.common.boxes import box_distance
from nabrt.common.logs import Log, LogError, Track

if TYPE_CHECKING:
    from nabrt.common.frenet import FrenetPath

__all__ = ["PairSpec", "extract_pairs", "driven_path"]


class PairSpec(NamedTuple):
    """An ordered (ego, other) pair and the window [t_start_ms, t_end_ms] in which it is verified."""

    ego: int
    other: int
    t_start_ms: int
    t_end_ms: int

    @property
    def duration_s(self) -> float:
        return (self.t_end_ms - self.t_start_ms) / 1000.0


def _runs(mask: np.ndarray, t_ms: np.ndarray, gap_ms: float) -> list[tuple[int, int]]:
    """Maximal [start, stop) index runs where mask holds and consecutive times are within gap_ms."""
    m = np.asarray(mask, dtype=bool)
    if m.size == 0:
        return []
    t = np.asarray(t_ms, dtype=np.float64)
    gap = np.zeros(m.shape[0] + 1, dtype=bool)  # gap[i]: a time gap between samples i-1 and i
    gap[1:-1] = np.diff(t) > gap_ms
    before = np.concatenate(([False], m[:-1]))
    after = np.concatenate((m[1:], [False]))
    starts = np.flatnonzero(m & (~before | gap[:-1]))
    stops = np.flatnonzero(m & (~after | gap[1:])) + 1
    return list(zip(starts.tolist(), stops.tolist()))


def driven_path(track: Track, spacing_m: float = 1.0) -> np.ndarray:
    """The track's positions thinned to points at least ``spacing_m`` apart (N, 2).

    Removes the jitter of a standing car so the path can carry a Frenet frame.
    """
    pts = np.stack([track.x, track.y], axis=1)
    keep = [0]
    last = pts[0]
    for i in range(1, pts.shape[0]):
        if np.hypot(*(pts[i] - last)) >= spacing_m:
            keep.append(i)
            last = pts[i]
    return pts[keep]


def _conflict_points(
    path_a: FrenetPath,
    tb: Track,
    lo_ms: float,
    hi_ms: float,
    join_m: float,
    sep_m: float,
    join_s: float,
    approach_s: float,
    gap_ms: float,
) -> list[tuple[float, float]]:
    """Where and when b crosses or merges into a's driven path: [(s_on_a_path_m, t_b_ms), ...]."""
    ib = np.nonzero((tb.t_ms >= lo_ms) & (tb.t_ms <= hi_ms))[0]
    if ib.size < 2:
        return []
    s, d = path_a.project(tb.x[ib], tb.y[ib])
    t = tb.t_ms[ib].astype(np.float64)
    valid = (s >= 0.0) & (s <= path_a.length)
    hold_ms, approach_ms = join_s * 1000.0, approach_s * 1000.0

    def held(mask: np.ndarray) -> list[tuple[int, int]]:
        return [(a, b) for a, b in _runs(mask, t, gap_ms) if t[b - 1] - t[a] >= hold_ms]

    sides = sorted(
        [(a, b, 1) for a, b in held(valid & (d >= sep_m))]
        + [(a, b, -1) for a, b in held(valid & (d <= -sep_m))]
    )
    out: list[tuple[float, float]] = []
    # crossing: held on one side, then held on the other, the switch within approach_s
    for (_a1, b1, side1), (a2, _b2, side2) in zip(sides[:-1], sides[1:]):
        if side1 == side2 or t[a2] - t[b1 - 1] > approach_ms or not valid[b1 - 1 : a2 + 1].all():
            continue
        seg = np.arange(b1 - 1, a2 + 1)
        j = int(seg[np.argmax(np.sign(d[seg]) != side1)])  # first sample past d = 0
        w = d[j - 1] / (d[j - 1] - d[j])
        out.append((float(s[j - 1] + w * (s[j] - s[j - 1])), float(t[j - 1] + w * (t[j] - t[j - 1]))))
    # merge: held beside the path, then onto it (|d| <= join_m) and held there
    for r0, _ in held(valid & (np.abs(d) <= join_m)):
        if any(b <= r0 and t[r0] - t[b - 1] <= approach_ms for _, b, _ in sides):
            out.append((float(s[r0]), float(t[r0])))
    return out


def _interacting(
    ta: Track,
    tb: Track,
    t0: int,
    t1: int,
    paths: dict[int, FrenetPath | None],
    time_gap_s: float,
    lookahead_s: float,
    join_m: float,
    sep_m: float,
    join_s: float,
    approach_s: float,
    gap_ms: float,
) -> bool:
    """The rule of extract_pairs(interacting=True) for one window [t0, t1] (see there)."""
    lo, hi = t0 - lookahead_s * 1000.0, t1 + lookahead_s * 1000.0
    for first, second in ((ta, tb), (tb, ta)):
        path = paths[first.track_id]
        if path is None:
            continue
        s_first = None
        for s_star, t_second in _conflict_points(
            path, second, lo, hi, join_m, sep_m, join_s, approach_s, gap_ms
        ):
            # when does `first` pass the conflict point on its own path?
            if s_first is None:
                s_first, _ = path.project(first.x, first.y)
            reached = np.nonzero(s_first >= s_star)[0]
            if reached.size and abs(float(first.t_ms[reached[0]]) - t_second) <= time_gap_s * 1000.0:
                return True
    return False


def _come_close(ta: Track, tb: Track, ia: np.ndarray, ib: np.ndarray, contact_m: float) -> bool:
    """Whether the two cars' boxes (logged length x width at their heading) come within ``contact_m``
    of each other at one of the shared samples ``ia``/``ib``: contact is an interaction whatever the
    paths do (a rear-end is car following until it is not)."""
    if ia.size == 0:
        return False
    # only samples where the centres are close enough for the boxes to be within contact_m
    reach = 0.5 * (np.hypot(ta.length[ia], ta.width[ia]) + np.hypot(tb.length[ib], tb.width[ib])) + contact_m
    near = np.hypot(ta.x[ia] - tb.x[ib], ta.y[ia] - tb.y[ib]) <= reach
    if not near.any():
        return False
    ja, jb = ia[near], ib[near]
    d = box_distance(
        (ta.x[ja], ta.y[ja], ta.psi[ja], ta.length[ja], ta.width[ja]),
        (tb.x[jb], tb.y[jb], tb.psi[jb], tb.length[jb], tb.width[jb]),
    )
    return bool(np.any(d <= contact_m))


def _path_or_none(track: Track, min_length_m: float) -> FrenetPath | None:
    from nabrt.common.frenet import FrenetError, FrenetPath

    pts = driven_path(track)
    if pts.shape[0] < 2:
        return None
    try:
        path = FrenetPath(pts)
    except FrenetError:
        return None
    return path if path.length >= min_length_m else None


def extract_pairs(
    log: Log,
    range_m: float = 30.0,
    interacting: bool = True,
    ego: int | None = None,
    min_overlap_s: float = 2.0,
    *,
    time_gap_s: float = 4.0,
    lookahead_s: float = 3.0,
    join_m: float = 1.0,
    sep_m: float = 2.0,
    join_s: float = 0.5,
    approach_s: float = 5.0,
    min_path_m: float = 5.0,
    contact_m: float = 0.0,
) -> list[PairSpec]:
    """Ordered (ego, other) vehicle pairs worth verifying, with the window in which to verify them.

    Co-presence: both are vehicles (VEHICLE_TYPES, so no pedestrians or bicycles) and present at the
    same log timestamps with centre distance <= ``range_m``; every maximal run of such timestamps
    (never across a gap in either track) lasting at least ``min_overlap_s`` is one window
    ``[t_start_ms, t_end_ms]``; a shorter run is kept only when the boxes come within
    ``contact_m`` in it.

    Interacting (``interacting=True``) means the paths cross or merge, close in time. Take car A's
    whole driven path (its positions thinned to 1 m steps, at least ``min_path_m`` long) as a Frenet
    frame and car B's positions within the window extended by ``lookahead_s`` on both sides, in
    that frame, restricted to A's extent (0 <= s <= length):
      * B *crosses* A's path if it stays on one side (d >= ``sep_m``) for ``join_s``, then on the
        other (d <= -``sep_m``) for ``join_s``, switching within ``approach_s``; the conflict point
        is where d = 0;
      * B *merges* into A's path if it stays ``sep_m`` or more to the side for ``join_s``, then
        within ``approach_s`` comes onto it (|d| <= ``join_m``) and stays there for ``join_s``; the
        conflict point is where it first is on the path.
    (Holding each state for ``join_s`` keeps tracking artefacts, such as hooks where a track starts
    at the border of the sensor view, from counting.)
    The pair interacts if, for A, B or for B, A, there is such a conflict point and A passes it within
    ``time_gap_s`` of B. A window in which the two boxes come within ``contact_m`` of each other at
    a shared timestamp interacts too, whatever the paths do: rear-ends and same-path conflicts are
    never dropped (a pair whose boxes touch is always verified). Otherwise car following (B on A's
    path all along), queueing in one lane, side-by-side driving in adjacent lanes (never within
    ``join_m``) and diverging paths are not interactions.

    Each unordered pair yields both orders unless ``ego`` is given (then only pairs with that ego).
    The result is sorted by (t_start_ms, ego, other, t_end_ms): deterministic for a given log.
    """
    if range_m <= 0 or min_overlap_s < 0 or not contact_m >= 0:
        raise ValueError("range_m must be > 0, min_overlap_s >= 0 and contact_m >= 0")
    vehicles = log.vehicles()
    if ego is not None and (ego not in log.tracks or not log.tracks[ego].is_vehicle):
        raise LogError(f"{log.name}: ego {ego} is not a vehicle track of this log")
    gap_ms = 2.5 * log.frame_interval_ms
    paths: dict[int, FrenetPath | None] = {}
    out: list[PairSpec] = []
    for ai, ta in enumerate(vehicles):
        for tb in vehicles[ai + 1 :]:
            if ego is not None and ego not in (ta.track_id, tb.track_id):
                continue
            if ta.t_end_ms < tb.t_start_ms or tb.t_end_ms < ta.t_start_ms:
                continue
            common, ia, ib = np.intersect1d(ta.t_ms, tb.t_ms, assume_unique=True, return_indices=True)
            if common.size == 0:
                continue
            near = np.hypot(ta.x[ia] - tb.x[ib], ta.y[ia] - tb.y[ib]) <= range_m
            # a step that crosses a gap in either track breaks the run as well
            seg_a = np.searchsorted([s for s, _ in ta.segments], ia, side="right")
            seg_b = np.searchsorted([s for s, _ in tb.segments], ib, side="right")
            seg_key = seg_a * 100_003 + seg_b
            for s, e in _runs(near, common, gap_ms):
                cuts = [s, *(np.nonzero(np.diff(seg_key[s:e]) != 0)[0] + s + 1).tolist(), e]
                for s2, e2 in zip(cuts[:-1], cuts[1:]):
                    t0, t1 = int(common[s2]), int(common[e2 - 1])
                    close = _come_close(ta, tb, ia[s2:e2], ib[s2:e2], contact_m)
                    if (t1 - t0) / 1000.0 < min_overlap_s and not close:
                        continue
                    if interacting and not close:
                        for tr in (ta, tb):
                            if tr.track_id not in paths:
                                paths[tr.track_id] = _path_or_none(tr, min_path_m)
                        if not _interacting(
                            ta,
                            tb,
                            t0,
                            t1,
                            paths,
                            time_gap_s,
                            lookahead_s,
                            join_m,
                            sep_m,
                            join_s,
                            approach_s,
                            gap_ms,
                        ):
                            continue
                    for e_id, o_id in ((ta.track_id, tb.track_id), (tb.track_id, ta.track_id)):
                        if ego is None or e_id == ego:
                            out.append(PairSpec(e_id, o_id, t0, t1))
    out.sort(key=lambda p: (p.t_start_ms, p.ego, p.other, p.t_end_ms))
    return out
