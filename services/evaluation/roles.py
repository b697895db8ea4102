"""Role ground truth as a metric: does the negotiation belief put the yielding car on "follower" and
the car that passed first on "leader", and how soon?

The truth is a log's entry of a scenarios ``truth.json`` (``services/scenarios/SCENARIOS.md``): each
conflict resolved by a yield names the car that passed first (X) and the yielding car (Y, with the
yield's start). A negotiation pair (ego, other) carries ``belief_leader``, the belief that the human
``other`` leads. So each such conflict gives two cases:

- (ego = X, other = Y): the human Y should be a *follower* (belief_leader < ``threshold``);
- (ego = Y, other = X): the human X should be a *leader* (belief_leader > ``threshold``).

A case is scored on the pair's beliefs from the yield's start to the moment X passes the conflict
point (``decide_ms``): ``correct_at_pass`` (the last belief at or before ``decide_ms`` is on the
right side), ``share_correct`` (of the steps in the window), and ``settled_ms``, the first time from
which the belief stays on the right side up to ``decide_ms``; ``lead_s`` = (decide_ms - settled_ms)
/ 1000 is how long before X passed the role was known, ``delay_s`` = (settled_ms - yield start) /
1000 how long after Y began to yield. A case without beliefs in the window (the pair was not
negotiated then) is counted as unscored.

Before it stops: given the log, a follower case also carries ``stop_ms``, the first time from the
yield's start to its end at which the yielding car's speed is below ``stop_mps`` (None when it
never stops), and ``correct_before_stop`` says whether the last belief at or before
min(decide_ms, stop_ms) (from the yield's start) is on the right side: the role must be known while
the negotiation can still matter, before a car that waits is judged as stationary.

For a policy fitted elsewhere (no pipeline run), :func:`role_cases` gives the cases with their
times and :func:`score_case` scores any ``(timestamp_ms, belief_leader)`` series.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

__all__ = ["RoleCase", "RoleScore", "role_cases", "belief_series", "score_case", "role_metric"]


@dataclass(frozen=True)
class RoleCase:
    ego: int
    other: int
    role: str  # the human's ("other"'s) true role: "leader" or "follower"
    start_ms: int  # the yield's start
    decide_ms: int  # when the first car passed the conflict point
    stop_ms: int | None = None  # when the yielding car first stood (below stop_mps) in the yield
    end_ms: int | None = None  # the yield's end

    @property
    def deadline_ms(self) -> int:
        """By when the role must be known: the pass, or the yielding car's stop if earlier."""
        return self.decide_ms if self.stop_ms is None else min(self.decide_ms, self.stop_ms)


@dataclass(frozen=True)
class RoleScore:
    case: RoleCase
    n_steps: int
    correct_at_pass: bool | None
    share_correct: float | None
    settled_ms: int | None
    lead_s: float | None
    delay_s: float | None
    correct_before_stop: bool | None = None


def role_cases(truth_log: Mapping[str, Any], log: Any = None, stop_mps: float = 0.5) -> list[RoleCase]:
    """Both cases of every yield-resolved conflict of one log's truth (see the module docstring);
    with ``log`` (a ``common.logs.Log``) each case also carries the yielding car's ``stop_ms``."""
    conflicts = truth_log.get("conflicts")
    yields = truth_log.get("yields")
    if not isinstance(conflicts, list) or not isinstance(yields, list):
        raise ValueError("a log's truth needs 'conflicts' and 'yields' lists")
    out = []
    for y in yields:
        try:
            c = conflicts[int(y["conflict"])]
            if c["resolution"] != "yield":
                continue
            first, second = int(c["first"]), int(c["second"])
            decide = int(c["pass_ms"][c["tracks"].index(first)])
            start = int(y["start_ms"])
            end = int(y["end_ms"]) if y.get("end_ms") is not None else None
        except (KeyError, IndexError, TypeError, ValueError) as e:
            raise ValueError(f"malformed yield or conflict in the truth: {e!r}") from None
        if int(y["track"]) != second:
            raise ValueError(f"yield of track {y['track']} but conflict's second car is {second}")
        stop = None if log is None else _stop_ms(log, second, start, end, stop_mps)
        out.append(RoleCase(first, second, "follower", start, decide, stop, end))
        out.append(RoleCase(second, first, "leader", start, decide, stop, end))
    return out


def _stop_ms(log: Any, track_id: int, start_ms: int, end_ms: int | None, stop_mps: float) -> int | None:
    """First timestamp in [start_ms, end_ms] at which the track's speed is below stop_mps."""
    tr = log.tracks.get(track_id)
    if tr is None:
        return None
    t = np.asarray(tr.t_ms, dtype=np.int64)
    v = np.asarray(tr.v, dtype=np.float64)
    sel = (t >= start_ms) & (v < stop_mps)
    if end_ms is not None:
        sel &= t <= end_ms
    idx = np.flatnonzero(sel)
    return int(t[idx[0]]) if idx.size else None


def belief_series(
    negotiations: Mapping[int, Mapping[tuple[int, int], Any]], ego: int, other: int
) -> list[tuple[int, float]]:
    """(timestamp_ms, belief_leader) of one pair, in time order, from an evaluation's recorded
    negotiation outputs (``LogRun.negotiations``: timestamp -> {(ego, other): result}); degraded
    results are left out."""
    out = []
    for t in sorted(negotiations):
        res = negotiations[t].get((ego, other))
        if res is None or getattr(res, "degraded", False):
            continue
        b = float(res.belief_leader)
        if math.isfinite(b):
            out.append((int(t), b))
    return out


def score_case(case: RoleCase, series: Sequence[tuple[int, float]], threshold: float = 0.5) -> RoleScore:
    """One case against its pair's beliefs (rules in the module docstring)."""
    if not 0.0 < threshold < 1.0:
        raise ValueError("threshold must be in (0, 1)")
    pts = [(t, b) for t, b in series if case.start_ms <= t <= case.decide_ms]
    if not pts:
        return RoleScore(case, 0, None, None, None, None, None)
    ok = np.array([(b > threshold) if case.role == "leader" else (b < threshold) for _, b in pts])
    settled = None
    if ok[-1]:
        k = len(ok) - 1
        while k > 0 and ok[k - 1]:
            k -= 1
        settled = pts[k][0]
    early = [(t, b) for t, b in pts if t <= case.deadline_ms]
    before_stop = None
    if early:
        b_last = early[-1][1]
        before_stop = bool(b_last > threshold) if case.role == "leader" else bool(b_last < threshold)
    return RoleScore(
        case,
        len(pts),
        bool(ok[-1]),
        float(ok.mean()),
        settled,
        None if settled is None else (case.decide_ms - settled) / 1000.0,
        None if settled is None else (settled - case.start_ms) / 1000.0,
        before_stop,
    )


def role_metric(
    truth_log: Mapping[str, Any],
    negotiations: Mapping[int, Mapping[tuple[int, int], Any]],
    threshold: float = 0.5,
    log: Any = None,
) -> dict[str, Any]:
    """Scores of every case of one log and their summary per role: cases, scored, correct at the pass
    (count and share of the scored), correct before the yielding car stops (needs ``log``), mean
    share of correct steps, median lead and delay (s) of the settled cases."""
    scores = [
        score_case(c, belief_series(negotiations, c.ego, c.other), threshold)
        for c in role_cases(truth_log, log=log)
    ]
    summary: dict[str, Any] = {}
    for role in ("leader", "follower", "all"):
        sel = [s for s in scores if role == "all" or s.case.role == role]
        scored = [s for s in sel if s.n_steps]
        settled = [s for s in scored if s.settled_ms is not None]
        summary[role] = {
            "cases": len(sel),
            "scored": len(scored),
            "correct_at_pass": sum(bool(s.correct_at_pass) for s in scored),
            "correct_share": (sum(bool(s.correct_at_pass) for s in scored) / len(scored)) if scored else None,
            "correct_before_stop": sum(bool(s.correct_before_stop) for s in scored),
            "mean_share_correct": float(np.mean([s.share_correct for s in scored])) if scored else None,
            "median_lead_s": float(np.median([s.lead_s for s in settled])) if settled else None,
            "median_delay_s": float(np.median([s.delay_s for s in settled])) if settled else None,
        }
    return {
        "threshold": threshold,
        "summary": summary,
        "cases": [{**asdict(s.case), **{k: v for k, v in asdict(s).items() if k != "case"}} for s in scores],
    }
