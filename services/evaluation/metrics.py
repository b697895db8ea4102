"""Per-pair ground truth and per-monitor breach statistics: the paper's Sec. IV measures.

Ground truth of a pair (both cars execute their logged motion) over the timestamps where both are
present inside the pair's window:

- ``min_ttc_s``: the minimum over those timestamps of the constant-velocity TTC between the two
  boxes (:func:`common.boxes.ttc_const_velocity`, Jansson 2005); ``inf`` when the
  constant-velocity motions never meet at any timestamp;
- ``min_distance_m``: the minimum Euclidean distance between the two boxes;
- ``collided``: the boxes overlap at some logged timestamp; ``first_contact_ms`` the first one.

A monitor flags a pair when the other car breaches the ego's BRT (``breach`` true, V < 0 or the
fail-unsafe verdict) at any step. At the first breach we record the centre-to-centre distance
``rel_distance_m`` and the magnitude of the velocity difference ``rel_speed_mps`` (both from the
log), and ``lead_time_s``: from the first breach to the first contact, or to the time of minimal box
distance when there is no contact (negative when the breach comes later than that).
"""

from __future__ import annotations

import math
from collections import Counter
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np

from nabrt.common.boxes import box_distance, boxes_overlap, ttc_const_velocity
from nabrt.common.identity import MONITORS
from nabrt.common.logs import TrackLike

if TYPE_CHECKING:
    from nabrt.common.messages import Verdict

__all__ = [
    "MONITORS",
    "PairTruth",
    "MonitorOutcome",
    "PairResult",
    "align_tracks",
    "pair_ground_truth",
    "monitor_outcomes",
    "evaluate_pair",
    "summarise_monitors",
    "ttc_stats",
    "TTC_CAP_S",
    "diagnostics",
    "reason_categories",
]


@dataclass(frozen=True)
class PairTruth:
    """Ground truth of one pair over its window (see module docstring)."""

    min_ttc_s: float
    min_ttc_ms: int | None
    min_distance_m: float
    min_distance_ms: int | None
    collided: bool
    first_contact_ms: int | None
    n_steps: int


@dataclass(frozen=True)
class MonitorOutcome:
    """One monitor on one pair."""

    flagged: bool
    first_breach_ms: int | None = None
    rel_distance_m: float | None = None
    rel_speed_mps: float | None = None
    lead_time_s: float | None = None


@dataclass(frozen=True)
class PairResult:
    """A pair's ground truth and each monitor's outcome, plus verdict diagnostics."""

    log: str
    ego: int
    other: int
    truth: PairTruth
    monitors: Mapping[str, MonitorOutcome]
    steps: int = 0
    breach_steps: Mapping[str, int] = field(default_factory=dict)
    degraded_steps: Mapping[str, int] = field(default_factory=dict)
    reasons: Mapping[str, Mapping[str, int]] = field(default_factory=dict)
    #: first breach that is not the outside-grid fail-safe (the BRT itself, or a failed lookup)
    first_grid_breach_ms: Mapping[str, int | None] = field(default_factory=dict)

    def to_json(self) -> dict[str, Any]:
        """The ``"pairs"`` entry of summary.json (SCHEMA.md)."""
        return {
            "log": self.log,
            "ego": int(self.ego),
            "other": int(self.other),
            "min_ttc_s": _num(self.truth.min_ttc_s),
            "min_distance_m": _num(self.truth.min_distance_m),
            "collided": bool(self.truth.collided),
            "monitors": {
                name: {
                    "flagged": bool(m.flagged),
                    "first_breach_ms": None if m.first_breach_ms is None else int(m.first_breach_ms),
                    "rel_distance_m": _num(m.rel_distance_m),
                    "rel_speed_mps": _num(m.rel_speed_mps),
                    "lead_time_s": _num(m.lead_time_s),
                }
                for name, m in self.monitors.items()
            },
        }


def _num(x: float | None, ndigits: int = 4) -> float | None:
    """JSON-safe number: ``None`` for missing, inf or NaN."""
    if x is None or not math.isfinite(float(x)):
        return None
    return round(float(x), ndigits)


def align_tracks(
    ego: TrackLike, other: TrackLike, t_start_ms: int | None = None, t_end_ms: int | None = None
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Timestamps both tracks share inside the window, and the index of each in either track."""
    te = np.asarray(ego.t_ms, dtype=np.int64)
    to = np.asarray(other.t_ms, dtype=np.int64)
    common, ie, io = np.intersect1d(te, to, assume_unique=False, return_indices=True)
    keep = np.ones(common.shape, bool)
    if t_start_ms is not None:
        keep &= common >= t_start_ms
    if t_end_ms is not None:
        keep &= common <= t_end_ms
    return common[keep], ie[keep], io[keep]


def _boxes(tr: TrackLike, idx: np.ndarray) -> tuple:
    return (
        np.asarray(tr.x)[idx],
        np.asarray(tr.y)[idx],
        np.asarray(tr.psi)[idx],
        np.asarray(tr.length)[idx],
        np.asarray(tr.width)[idx],
    )


def _movers(tr: TrackLike, idx: np.ndarray) -> tuple:
    return (
        np.asarray(tr.x)[idx],
        np.asarray(tr.y)[idx],
        np.asarray(tr.psi)[idx],
        np.asarray(tr.v)[idx],
        np.asarray(tr.length)[idx],
        np.asarray(tr.width)[idx],
    )


def pair_ground_truth(
    ego: TrackLike, other: TrackLike, t_start_ms: int | None = None, t_end_ms: int | None = None
) -> PairTruth:
    """Minimal TTC, minimal box distance and contact over the shared timestamps of the window."""
    t, ie, io = align_tracks(ego, other, t_start_ms, t_end_ms)
    if t.size == 0:
        return PairTruth(math.inf, None, math.inf, None, False, None, 0)
    ttc = ttc_const_velocity(_movers(ego, ie), _movers(other, io))
    dist = box_distance(_boxes(ego, ie), _boxes(other, io))
    overlap = boxes_overlap(_boxes(ego, ie), _boxes(other, io))
    k_ttc = int(np.argmin(ttc))
    k_d = int(np.argmin(dist))
    contact = np.flatnonzero(overlap)
    return PairTruth(
        min_ttc_s=float(ttc[k_ttc]),
        min_ttc_ms=int(t[k_ttc]) if math.isfinite(ttc[k_ttc]) else None,
        min_distance_m=float(dist[k_d]),
        min_distance_ms=int(t[k_d]),
        collided=bool(contact.size),
        first_contact_ms=int(t[contact[0]]) if contact.size else None,
        n_steps=int(t.size),
    )


def _state_at(tr: TrackLike, t_ms: int) -> tuple[float, float, float, float] | None:
    ts = np.asarray(tr.t_ms, dtype=np.int64)
    k = int(np.searchsorted(ts, t_ms))
    if k >= ts.size or ts[k] != t_ms:
        return None
    return float(tr.x[k]), float(tr.y[k]), float(tr.psi[k]), float(tr.v[k])


def relative_measures(ego: TrackLike, other: TrackLike, t_ms: int) -> tuple[float, float] | None:
    """Centre distance (m) and |velocity difference| (m/s) at ``t_ms``, or None if a car is absent."""
    a = _state_at(ego, t_ms)
    b = _state_at(other, t_ms)
    if a is None or b is None:
        return None
    dist = math.hypot(b[0] - a[0], b[1] - a[1])
    dvx = b[3] * math.cos(b[2]) - a[3] * math.cos(a[2])
    dvy = b[3] * math.sin(b[2]) - a[3] * math.sin(a[2])
    return dist, math.hypot(dvx, dvy)


def _first_breaches(verdicts: Iterable[Verdict], monitors: Sequence[str]) -> dict[str, int | None]:
    first: dict[str, int | None] = {m: None for m in monitors}
    for v in verdicts:
        for mv in v.monitors:
            if mv.monitor in first and mv.breach:
                t = int(v.timestamp_ms)
                seen = first[mv.monitor]
                if seen is None or t < seen:
                    first[mv.monitor] = t
    return first


def monitor_outcomes(
    ego: TrackLike,
    other: TrackLike,
    truth: PairTruth,
    verdicts: Sequence[Verdict],
    monitors: Sequence[str] = MONITORS,
) -> dict[str, MonitorOutcome]:
    """Each monitor's flag, first breach and the relative measures and lead time there."""
    out: dict[str, MonitorOutcome] = {}
    reference_ms = truth.first_contact_ms if truth.collided else truth.min_distance_ms
    for name, t_ms in _first_breaches(verdicts, monitors).items():
        if t_ms is None:
            out[name] = MonitorOutcome(flagged=False)
            continue
        rel = relative_measures(ego, other, t_ms)
        lead = None if reference_ms is None else (reference_ms - t_ms) / 1000.0
        out[name] = MonitorOutcome(True, t_ms, rel[0] if rel else None, rel[1] if rel else None, lead)
    return out


def evaluate_pair(
    log_name: str,
    ego_id: int,
    other_id: int,
    ego: TrackLike,
    other: TrackLike,
    verdicts: Sequence[Verdict],
    t_start_ms: int | None = None,
    t_end_ms: int | None = None,
    monitors: Sequence[str] = MONITORS,
) -> PairResult:
    """Ground truth plus per-monitor outcomes and diagnostics for one pair's verdicts.

    ``verdicts`` are ``common.messages.Verdict`` (anything with ``timestamp_ms`` and ``monitors``
    of objects with ``monitor``, ``breach``, ``degraded``, ``reason``).
    """
    truth = pair_ground_truth(ego, other, t_start_ms, t_end_ms)
    outcomes = monitor_outcomes(ego, other, truth, verdicts, monitors)
    breach: Counter[str] = Counter()
    grid_breach: dict[str, int | None] = {m: None for m in monitors}
    degraded: Counter[str] = Counter()
    reasons: dict[str, Counter] = {m: Counter() for m in monitors}
    for v in verdicts:
        for mv in v.monitors:
            if mv.monitor not in reasons:
                continue
            breach[mv.monitor] += int(bool(mv.breach))
            if mv.breach and "outside grid" not in str(mv.reason) and grid_breach[mv.monitor] is None:
                grid_breach[mv.monitor] = int(v.timestamp_ms)
            degraded[mv.monitor] += int(bool(mv.degraded))
            for part in reason_categories(str(mv.reason)):
                reasons[mv.monitor][part] += 1
    return PairResult(
        log_name,
        ego_id,
        other_id,
        truth,
        outcomes,
        steps=len(verdicts),
        breach_steps=dict(breach),
        degraded_steps=dict(degraded),
        reasons={m: dict(c) for m, c in reasons.items()},
        first_grid_breach_ms=grid_breach,
    )


def reason_categories(reason: str) -> list[str]:
    """A verdict reason cut into its clauses, each without its details (what follows ':' or '(')
    so that counts aggregate: "prediction degraded: short history: 3 of 11 ...; outside grid" ->
    ["prediction degraded", "outside grid"]."""
    out = []
    for part in reason.split(";"):
        part = part.strip()
        if not part:
            continue
        arrow = part.find("→")
        tail = part[arrow:].strip() if arrow >= 0 else ""
        head = part[:arrow] if arrow >= 0 else part
        head = head.split(":")[0].split("(")[0].strip()
        out.append(f"{head} {tail}".strip())
    return out


def _mean(xs: Sequence[float | None]) -> float | None:
    kept = [x for x in xs if x is not None and math.isfinite(x)]
    return float(np.mean(kept)) if kept else None


#: A constant-velocity TTC beyond this counts as "never" in the summaries: two cars 30 m apart
#: (``pairs.range_m``) closing at 0.5 m/s meet within it; a longer TTC only says that two headings are
#: not exactly parallel (measured: one such pair made a mean of 5.6e9 s on a real recording).
TTC_CAP_S = 60.0


def ttc_stats(ttcs: Sequence[float]) -> dict[str, Any]:
    """Mean and median of the TTCs that are finite and at most :data:`TTC_CAP_S`, and how many are
    not (infinite or beyond the cap): a mean is meaningless once one "never" is averaged in."""
    vals = [float(t) for t in ttcs]
    finite = [t for t in vals if math.isfinite(t) and t <= TTC_CAP_S]
    return {
        "mean_min_ttc_s": _num(float(np.mean(finite))) if finite else None,
        "median_min_ttc_s": _num(float(np.median(finite))) if finite else None,
        "n_pairs_inf_ttc": len(vals) - len(finite),
    }


def summarise_monitors(
    results: Sequence[PairResult], monitors: Sequence[str] = MONITORS
) -> dict[str, dict[str, Any]]:
    """The ``"monitors"`` section of summary.json.

    ``mean_min_ttc_s`` and ``median_min_ttc_s`` are over the flagged pairs whose ground-truth minimal
    TTC is finite and at most :data:`TTC_CAP_S`; ``n_pairs_inf_ttc`` counts the other flagged pairs.
    ``flagged_brt`` counts the pairs flagged by a breach of the BRT itself (or a failed lookup), and
    ``flagged_outside_grid_only`` those whose every breach is the outside-grid distance fallback, so
    the two add up to ``flagged``.
    """
    out: dict[str, dict[str, Any]] = {}
    for name in monitors:
        flagged = [r for r in results if r.monitors.get(name) and r.monitors[name].flagged]
        brt = sum(1 for r in flagged if r.first_grid_breach_ms.get(name) is not None)
        out[name] = {
            "pairs": len(results),
            "flagged": len(flagged),
            "mean_rel_distance_m": _num(_mean([r.monitors[name].rel_distance_m for r in flagged])),
            "mean_rel_speed_mps": _num(_mean([r.monitors[name].rel_speed_mps for r in flagged])),
            **ttc_stats([r.truth.min_ttc_s for r in flagged]),
            "flagged_brt": brt,
            "flagged_outside_grid_only": len(flagged) - brt,
        }
    return out


def diagnostics(results: Sequence[PairResult], monitors: Sequence[str] = MONITORS) -> dict[str, Any]:
    """How the verdicts came about: steps, breach and degraded steps, reasons, contacts missed."""
    out: dict[str, Any] = {}
    for name in monitors:
        reasons: Counter[str] = Counter()
        for r in results:
            reasons.update(r.reasons.get(name, {}))
        flagged = [r for r in results if r.monitors.get(name) and r.monitors[name].flagged]
        collided = [r for r in results if r.truth.collided]
        out[name] = {
            "steps": int(sum(r.steps for r in results)),
            "breach_steps": int(sum(r.breach_steps.get(name, 0) for r in results)),
            "degraded_steps": int(sum(r.degraded_steps.get(name, 0) for r in results)),
            "reasons": dict(reasons.most_common()),
            "flagged_inside_grid": sum(1 for r in results if r.first_grid_breach_ms.get(name) is not None),
            "flagged_with_finite_ttc": sum(
                1 for r in flagged if math.isfinite(r.truth.min_ttc_s) and r.truth.min_ttc_s <= TTC_CAP_S
            ),
            "outside_grid_breach_steps": int(
                sum(r.reasons.get(name, {}).get("outside grid", 0) for r in results)
            ),
            "collided_pairs": len(collided),
            "collided_not_flagged": [
                [r.log, r.ego, r.other] for r in collided if not r.monitors[name].flagged
            ],
            "flagged_after_contact": [
                [r.log, r.ego, r.other]
                for r in flagged
                if r.truth.collided and (lead := r.monitors[name].lead_time_s) is not None and lead <= 0
            ],
        }
    return out


def negotiation_narrowing(runs: Iterable[Any], lattice: Any, families: Any = None) -> dict[str, Any]:
    """How much the negotiation layer narrowed the human's bound beyond the predictor's.

    Over every pair-step of ``runs`` (``runner.LogRun``) where both monitors had a valid lookup, the
    negotiation-aware *union* (the entries of the step's recorded ``NegotiationResult``: every kept
    controller's entry; a verdict's ``entries`` holds only the minimising one; with entry masses,
    ``negotiation.union = "value"``, the verdict's entries: the credible union the arbiter formed) against the
    prediction's entry: equal, narrower (its acceleration hull), or not; how often the union's upper
    end (what decides whether the human can reach the ego) lies below the prediction's; and how many
    controllers Algorithm 1 kept. A step whose negotiation result was not recorded, or whose entries
    neither the ``lattice`` (the cache's ``brt_cache.lattice.Lattice``) nor ``families`` (its
    ``BRTSet.families``: profile-band entries, read by their acceleration hull) can read, is not
    compared.
    """

    def bound(e: str) -> tuple[float, float]:
        try:
            lo, hi = lattice.bounds(e)[0]
            return float(lo), float(hi)
        except ValueError:
            if families is None:
                raise
            lo, hi = families.hull(e)
            return float(lo), float(hi)

    def hull(entries: Iterable[str]) -> tuple[float, float]:
        bounds = [bound(e) for e in entries]
        return min(b[0] for b in bounds), max(b[1] for b in bounds)

    counts: Counter = Counter()
    below, kept, tops = 0, [], []
    for r in runs:
        for key, verdicts in r.verdicts.items():
            pair = tuple(key)[-2:]
            for v in verdicts:
                m = {x.monitor: x for x in v.monitors}
                p, n = m.get("prediction"), m.get("negotiation")
                out = r.negotiations.get(v.timestamp_ms, {}).get(pair)
                union = tuple(out.entries) if out is not None and not out.degraded else ()
                if union and getattr(out, "entry_mass", ()):
                    union = tuple(n.entries) if n is not None else ()  # the arbiter's credible union
                if p is None or n is None or p.reason or n.reason or not (p.entries and union):
                    counts["not_compared"] += 1
                    continue
                try:
                    (lp, hp), (ln, hn) = hull(p.entries), hull(union)
                except ValueError:
                    counts["not_compared_unknown_entry"] += 1
                    continue
                if set(p.entries) == set(union):
                    counts["same"] += 1
                elif hn - ln < hp - lp - 1e-9:
                    counts["narrower"] += 1
                else:
                    counts["not_narrower"] += 1
                below += hn < hp - 1e-9
                tops.append(hn)
                if len(out.kept):
                    kept.append(len(out.kept))
    compared = counts["same"] + counts["narrower"] + counts["not_narrower"]
    return {
        "steps_compared": compared,
        "steps_not_compared": counts["not_compared"] + counts["not_compared_unknown_entry"],
        "steps_unknown_entry": counts["not_compared_unknown_entry"],
        "same": counts["same"],
        "narrower": counts["narrower"],
        "not_narrower": counts["not_narrower"],
        "upper_end_below_prediction": below,
        "upper_end_below_prediction_share": _num(below / compared) if compared else None,
        "union_upper_end_mps2": _quantiles(tops),
        "kept_controllers": _quantiles(kept),
    }


def _quantiles(xs: Sequence[float]) -> dict[str, float] | None:
    """Median, 10th and 90th percentile, or None for no data."""
    if not len(xs):
        return None
    return {
        "median": float(np.median(xs)),
        "p10": float(np.percentile(xs, 10)),
        "p90": float(np.percentile(xs, 90)),
    }
