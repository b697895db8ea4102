"""The data set's done measures (services/evaluation/dataset.py) on hand-made runs with known answers."""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import pytest

from nabrt.services.evaluation.dataset import done_measures, select_pairs
from nabrt.services.evaluation.metrics import MonitorOutcome, PairResult, PairTruth

M = ("full", "prediction", "negotiation")


@dataclass
class MV:
    monitor: str
    breach: bool
    reason: str = ""


@dataclass
class V:
    timestamp_ms: int
    monitors: tuple


@dataclass
class Tr:
    t_start_ms: int
    t_ms: tuple = ()
    v: tuple = ()


@dataclass
class Lg:
    tracks: dict


@dataclass
class Run:
    name: str
    log: Lg
    results: list
    verdicts: dict
    negotiations: dict = field(default_factory=dict)


def _truth(collided: bool, contact_ms: int | None = None) -> PairTruth:
    return PairTruth(0.0 if collided else math.inf, None, 0.0, 5000, collided, contact_ms, 50)


def _pair(ego, other, collided, breaches, grid=True, contact_ms=None):
    """A result whose monitors first breach at breaches[m] (ms or None); grid: inside the grid."""
    mons = {m: MonitorOutcome(breaches[m] is not None, breaches[m]) for m in M}
    fg = {m: (breaches[m] if grid else None) for m in M}
    reasons = {m: ({} if grid or breaches[m] is None else {"outside grid": 1}) for m in M}
    r = PairResult(
        "L", ego, other, _truth(collided, contact_ms), mons, first_grid_breach_ms=fg, reasons=reasons
    )
    vs = [
        V(t, tuple(MV(m, breaches[m] is not None and t >= breaches[m]) for m in M))
        for t in range(0, 5000, 500)
    ]
    return r, vs


def test_done_measures_count_what_the_issue_asks():
    # (1, 2): no contact, full flags at 0.5 s only (the short-history second) -> not after the lead-in
    a, va = _pair(1, 2, False, {"full": 500, "prediction": None, "negotiation": None})
    va = [V(v.timestamp_ms, tuple(MV(m, m == "full" and v.timestamp_ms == 500) for m in M)) for v in va]
    # (3, 4): no contact, all flag at 2 s; the negotiation flag is the outside-grid fallback's
    b, vb = _pair(3, 4, False, {"full": 2000, "prediction": 2000, "negotiation": 2000})
    b.first_grid_breach_ms["negotiation"] = None
    b.reasons["negotiation"] = {"outside grid": 3}
    # (5, 6): contact at 3 s; negotiation flags only at contact
    c, vc = _pair(5, 6, True, {"full": 1000, "prediction": 2500, "negotiation": 3000}, contact_ms=3000)
    run = Run(
        "L",
        Lg({k: Tr(0) for k in range(1, 9)}),
        [a, b, c],
        {(1, 2): va, (3, 4): vb, (5, 6): vc},
    )
    # (7, 8) touched but was never verified (dropped by the pair filter)
    # and a log with a touching pair where nothing was selected at all
    out = done_measures([run], {"L": {(5, 6): 3000, (7, 8): 4000}, "K": {(1, 9): 100}}, None, lead_in_s=1.5)
    nc = out["non_colliding"]
    assert nc["pairs"] == 2
    assert [nc[m]["flagged"] for m in M] == [2, 1, 1]
    assert [nc[m]["flagged_after_lead_in"] for m in M] == [1, 1, 1]
    assert [nc[m]["flagged_brt"] for m in M] == [2, 1, 0]
    assert nc["negotiation"]["share_of_full"] == 0.5 and nc["target_met"] is True
    co = out["colliding"]
    assert co["pairs"] == 3 and co["verified"] == 1 and co["not_verified"] == [["K", 1, 9], ["L", 7, 8]]
    assert [co[m]["flagged_before_contact"] for m in M] == [1, 1, 0]
    assert co["negotiation"]["missed_or_late"] == [["L", 5, 6]]
    assert co["negotiation"]["missed_or_late_with_history"] == [["L", 5, 6]]
    assert co["contact_at_first_step"] == 0
    assert co["all_verified_and_flagged_before_contact"] is False
    assert co["all_with_history_flagged_before_contact"] is False
    # boxes already touching at the pair's first verified step: counted apart, nothing could flag earlier
    run.verdicts[(5, 6)] = [v for v in vc if v.timestamp_ms >= 3000]
    out = done_measures([run], {"L": {(5, 6): 3000}}, None, lead_in_s=1.5)
    co = out["colliding"]
    assert co["contact_at_first_step"] == 1 and co["negotiation"]["missed_or_late_with_history"] == []
    assert co["all_with_history_flagged_before_contact"] is True
    og = out["outside_grid"]["negotiation"]
    assert (
        og["flagged_pairs"] == 2
        and og["flagged_outside_grid_only"] == 1
        and og["outside_grid_breach_steps"] == 3
    )
    assert "yields" not in out and "roles" not in out


def test_yields_and_roles_from_a_truth():
    truth = {
        "conflicts": [
            {"tracks": [1, 2], "first": 1, "second": 2, "pass_ms": [3000, 4500], "resolution": "yield"}
        ],
        "yields": [{"track": 2, "for": 1, "conflict": 0, "start_ms": 1000, "end_ms": 4000}],
    }
    a, va = _pair(1, 2, False, {"full": 500, "prediction": 500, "negotiation": None})
    va[5] = V(2500, tuple(MV(m, m == "full") for m in M))  # full flags again after the braking start

    @dataclass
    class N:
        belief_leader: float
        degraded: str = ""

    nego = {t: {(1, 2): N(0.2)} for t in range(1000, 3001, 500)}
    run = Run("L", Lg({1: Tr(0), 2: Tr(0)}), [a], {(1, 2): va}, nego)
    out = done_measures([run], {"L": {}}, {"L": truth})
    y = out["yields"]
    assert y["pairs"] == 1
    assert [y[m]["flagged"] for m in M] == [1, 1, 0]
    assert [y[m]["flagged_from_yield_start"] for m in M] == [1, 1, 0]
    fol = out["roles"]["follower"]
    assert fol["cases"] == 1 and fol["scored"] == 1 and fol["correct_at_pass"] == 1
    assert fol["correct_before_stop"] == 1 and out["roles"]["follower_target_met"] is True


def test_sampling_keeps_the_must_pairs_and_is_stable():
    from pathlib import Path

    from nabrt.common.config import load_config
    from nabrt.common.logs import load_log

    data = Path(__file__).resolve().parents[1] / "data/sumo-scenarios/recorded_trackfiles"
    path = data / "sumo_merge/vehicle_tracks_000.csv"
    log = load_log(path)
    cfg = load_config(env={})
    every = select_pairs(log, cfg, "interacting")
    keep = {every[0], every[-1]}
    some = select_pairs(log, cfg, "interacting", sample=2, keep=keep)
    assert keep <= set(some) and len(some) == 4 and set(some) <= set(every)
    assert some == select_pairs(log, cfg, "interacting", sample=2, keep=keep)
    with pytest.raises(ValueError):
        select_pairs(log, cfg, "interacting", sample=-1)


def test_eval_cli_takes_tracks_or_data(tmp_path, capsys):
    from pathlib import Path

    from nabrt.services.cli import build_parser

    for argv in (["eval"], ["eval", "--tracks", "a.csv", "--data", str(tmp_path)]):
        args = build_parser().parse_args(argv)
        assert args.func(args) == 2
        assert "either --tracks" in capsys.readouterr().err
    args = build_parser().parse_args(["eval", "--tracks", "a.csv"])
    assert args.func(args) == 2 and "--out DIR is required" in capsys.readouterr().err
    args = build_parser().parse_args(["eval", "--data", str(tmp_path), "--closed-loop"])
    assert args.func(args) == 2 and "--data takes" in capsys.readouterr().err
    args = build_parser().parse_args(["eval", "--data", str(tmp_path)])
    assert args.func(args) == 2 and "no recorded_trackfiles" in capsys.readouterr().err
    data = Path(__file__).resolve().parents[1] / "data/sumo-scenarios"
    args = build_parser().parse_args(["eval", "--data", str(data), "--only", "no-such-log"])
    assert args.func(args) == 2 and "matches no log" in capsys.readouterr().err
