"""The role-ground-truth metric (services/evaluation/roles.py) on a hand-made truth and belief series."""

from __future__ import annotations

from dataclasses import dataclass

import pytest

from nabrt.services.evaluation.roles import RoleCase, belief_series, role_cases, role_metric, score_case

TRUTH = {
    "conflicts": [
        {"tracks": [1, 2], "first": 1, "second": 2, "pass_ms": [6000, 9400], "resolution": "yield"},
        {"tracks": [3, 4], "first": 4, "second": 3, "pass_ms": [5000, 3000], "resolution": "none"},
    ],
    "yields": [{"track": 2, "for": 1, "conflict": 0, "start_ms": 2000, "end_ms": 9000}],
}


@dataclass
class Nego:
    belief_leader: float
    degraded: str = ""


def test_cases_from_the_truth():
    assert role_cases(TRUTH) == [
        RoleCase(1, 2, "follower", 2000, 6000, None, 9000),
        RoleCase(2, 1, "leader", 2000, 6000, None, 9000),
    ]
    with pytest.raises(ValueError, match="second car"):
        role_cases({"conflicts": TRUTH["conflicts"], "yields": [{**TRUTH["yields"][0], "track": 1}]})
    with pytest.raises(ValueError, match="lists"):
        role_cases({"conflicts": []})


def test_score_lead_and_delay():
    case = RoleCase(1, 2, "follower", 2000, 6000)
    series = [(1000, 0.5), (2000, 0.6), (3000, 0.4), (4000, 0.6), (5000, 0.3), (6000, 0.2), (7000, 0.9)]
    s = score_case(case, series)
    assert s.n_steps == 5 and s.correct_at_pass and s.share_correct == pytest.approx(3 / 5)
    assert s.settled_ms == 5000 and s.lead_s == pytest.approx(1.0) and s.delay_s == pytest.approx(3.0)
    wrong = score_case(RoleCase(2, 1, "leader", 2000, 6000), series)
    assert wrong.correct_at_pass is False and wrong.settled_ms is None and wrong.lead_s is None
    assert score_case(case, [(9000, 0.1)]).n_steps == 0
    with pytest.raises(ValueError):
        score_case(case, series, threshold=1.0)


def test_metric_over_recorded_negotiations():
    # the follower case's pair (1, 2) falls to 0.1 from 3 s; the leader case's pair (2, 1) stays at 0.5
    nego = {t: {(1, 2): Nego(0.6 if t < 3000 else 0.1), (2, 1): Nego(0.5)} for t in range(0, 8000, 500)}
    nego[4500][(1, 2)] = Nego(0.9, degraded="no prediction")  # degraded steps are left out
    assert (4500, 0.9) not in belief_series(nego, 1, 2)
    out = role_metric(TRUTH, nego)
    f, lead = out["summary"]["follower"], out["summary"]["leader"]
    assert f["cases"] == f["scored"] == f["correct_at_pass"] == 1 and f["median_lead_s"] == pytest.approx(3.0)
    assert f["median_delay_s"] == pytest.approx(1.0)
    assert lead["scored"] == 1 and lead["correct_at_pass"] == 0 and lead["median_lead_s"] is None
    assert out["summary"]["all"]["correct_share"] == pytest.approx(0.5)


@dataclass
class _Track:
    t_ms: list
    v: list


@dataclass
class _Log:
    tracks: dict


def test_before_stop_scores_the_belief_when_the_yielding_car_stands():
    # track 2 stands from 4 s: its role must be known by then, not only when car 1 passes (6 s)
    log = _Log({2: _Track([1000, 2000, 3000, 4000, 5000, 6000], [8.0, 6.0, 2.0, 0.2, 0.0, 0.0])})
    cases = role_cases(TRUTH, log=log)
    assert cases[0].stop_ms == 4000 and cases[0].deadline_ms == 4000
    follower = cases[0]
    late = [(2000, 0.6), (3000, 0.6), (4000, 0.6), (5000, 0.2), (6000, 0.2)]  # right only after the stop
    s = score_case(follower, late)
    assert s.correct_at_pass and s.correct_before_stop is False
    early = [(2000, 0.6), (3000, 0.3), (4000, 0.3), (5000, 0.3), (6000, 0.3)]
    assert score_case(follower, early).correct_before_stop is True
    # no stop: the deadline is the pass
    assert role_cases(TRUTH)[0].deadline_ms == 6000
    nego = {t: {(1, 2): Nego(b)} for t, b in late}
    out = role_metric(TRUTH, nego, log=log)
    assert out["summary"]["follower"]["correct_at_pass"] == 1
    assert out["summary"]["follower"]["correct_before_stop"] == 0
