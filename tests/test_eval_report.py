"""Metrics and the report format against synthetic tracks and verdict lists (no pipeline)."""

import csv
import json
import math

import numpy as np
import pytest

from nabrt.services.evaluation.metrics import evaluate_pair, pair_ground_truth
from nabrt.services.evaluation.report import build_summary, load_summary, write_all

from eval_helpers import straight_track, verdicts_breaching

N = 60  # 6 s at 10 Hz


def head_on_pair():
    ego = straight_track(1, 0.0, 0.0, 0.0, np.full(N, 8.0))
    oth = straight_track(2, 60.0, 0.0, math.pi, np.full(N, 8.0))
    return ego, oth


def test_ground_truth_head_on():
    ego, oth = head_on_pair()
    gt = pair_ground_truth(ego, oth)
    # contact when the centre gap is 4.6 m: (60 - 4.6) / 16 = 3.4625 s -> first logged step 3.5 s
    assert gt.collided and gt.first_contact_ms == 3500
    np.testing.assert_allclose(gt.min_ttc_s, 0.0)
    assert gt.min_distance_m == 0.0


def test_ground_truth_parallel():
    ego = straight_track(1, 0.0, 0.0, 0.0, np.full(N, 8.0))
    oth = straight_track(2, -10.0, 9.0, 0.0, np.full(N, 10.0))
    gt = pair_ground_truth(ego, oth)
    assert gt.min_distance_ms == 2700  # boxes alongside from (10 - 4.6) / 2 s on
    assert not gt.collided and math.isinf(gt.min_ttc_s)
    np.testing.assert_allclose(gt.min_distance_m, 9.0 - 2.1, atol=1e-9)
    # window restricts the steps
    assert pair_ground_truth(ego, oth, 1000, 2000).n_steps == 11


def _results():
    ego, oth = head_on_pair()
    v1 = verdicts_breaching(ego.t_ms, {"full": 500, "prediction": 1500, "negotiation": 2000})
    r1 = evaluate_pair("synth", 1, 2, ego, oth, v1)
    e2 = straight_track(3, 0.0, 0.0, 0.0, np.full(N, 8.0))
    o2 = straight_track(4, -10.0, 9.0, 0.0, np.full(N, 10.0))
    v2 = verdicts_breaching(e2.t_ms, {"full": 1000, "prediction": None, "negotiation": None})
    r2 = evaluate_pair("synth", 3, 4, e2, o2, v2)
    return [r1, r2]


def test_monitor_outcomes_and_lead_time():
    r1, r2 = _results()
    m = r1.monitors["full"]
    assert m.flagged and m.first_breach_ms == 500
    np.testing.assert_allclose(m.lead_time_s, 3.0)  # contact at 3.5 s
    np.testing.assert_allclose(m.rel_distance_m, 60.0 - 16 * 0.5)
    np.testing.assert_allclose(m.rel_speed_mps, 16.0)
    assert r1.monitors["negotiation"].lead_time_s == pytest.approx(1.5)
    assert not r2.monitors["prediction"].flagged and r2.monitors["prediction"].lead_time_s is None
    # no contact: lead time runs to the time of minimal distance (first reached at 2.7 s)
    assert r2.monitors["full"].lead_time_s == pytest.approx(1.7)


def test_summary_schema_and_files(tmp_path):
    results = _results()
    summary = build_summary(results, meta={"logs": ["synth"], "mode": "inprocess"})
    assert set(summary["monitors"]) == {"full", "prediction", "negotiation"}
    for s in summary["monitors"].values():
        assert set(s) == {
            "pairs",
            "flagged",
            "mean_rel_distance_m",
            "mean_rel_speed_mps",
            "mean_min_ttc_s",
            "median_min_ttc_s",
            "n_pairs_inf_ttc",
            "flagged_brt",
            "flagged_outside_grid_only",
        }
        assert s["flagged_brt"] + s["flagged_outside_grid_only"] == s["flagged"]
    assert summary["monitors"]["full"]["flagged"] == 2
    assert summary["monitors"]["prediction"]["flagged"] == 1
    # mean of finite min TTCs of flagged pairs: only the head-on pair's 0.0
    assert summary["monitors"]["full"]["mean_min_ttc_s"] == 0.0
    assert summary["monitors"]["full"]["mean_rel_distance_m"] == pytest.approx(
        (52.0 + math.hypot(8, 9)) / 2, abs=1e-3
    )
    p = summary["pairs"][1]
    assert set(p) == {"log", "ego", "other", "min_ttc_s", "min_distance_m", "collided", "monitors"}
    assert p["min_ttc_s"] is None  # infinite TTC is null in JSON
    assert set(p["monitors"]["full"]) == {
        "flagged",
        "first_breach_ms",
        "rel_distance_m",
        "rel_speed_mps",
        "lead_time_s",
    }
    assert summary["ordering"]["holds"] is True
    paths = write_all(tmp_path, summary)
    back = load_summary(paths["summary"])
    assert back["monitors"] == summary["monitors"]
    json.loads(paths["summary"].read_text())  # strict JSON
    rows = list(csv.DictReader(paths["pairs"].open()))
    assert len(rows) == 2 and rows[0]["full_flagged"] == "1" and rows[1]["prediction_flagged"] == "0"
    md = paths["report"].read_text()
    assert "| full | 2 | 2 |" in md and "ordered as in the paper" in md


def test_ordering_violation_is_reported():
    ego, oth = head_on_pair()
    v = verdicts_breaching(ego.t_ms, {"full": None, "prediction": None, "negotiation": 1000})
    summary = build_summary([evaluate_pair("synth", 1, 2, ego, oth, v)])
    assert summary["ordering"]["holds"] is False
    assert summary["ordering"]["exceptions"]["negotiation_not_prediction"] == [["synth", 1, 2]]
    assert any("NOT ordered" in n for n in summary["notes"])


def test_load_summary_rejects_other_json(tmp_path):
    p = tmp_path / "x.json"
    p.write_text(json.dumps({"monitors": {}}))
    with pytest.raises(ValueError):
        load_summary(p)


def test_ttc_stats_leave_out_never_and_count_it():
    from nabrt.services.evaluation.metrics import TTC_CAP_S, ttc_stats

    # a near-parallel pair's constant-velocity TTC of 1e10 s is "never", like inf: not averaged in
    s = ttc_stats([0.5, 1.5, 2.5, math.inf, 1e10, TTC_CAP_S + 1.0])
    assert s == {"mean_min_ttc_s": 1.5, "median_min_ttc_s": 1.5, "n_pairs_inf_ttc": 3}
    assert ttc_stats([math.inf]) == {"mean_min_ttc_s": None, "median_min_ttc_s": None, "n_pairs_inf_ttc": 1}
    assert ttc_stats([]) == {"mean_min_ttc_s": None, "median_min_ttc_s": None, "n_pairs_inf_ttc": 0}
