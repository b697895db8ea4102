"""`nabrt eval` end to end on synthetic pairs with known answers: real pipeline, real small BRT cache.

One module-scoped run (cache build + one evaluation with figures and the closed loop) feeds every
test, to stay inside the evaluation's test-time budget.
"""

from __future__ import annotations

import csv
import json
import logging

import pytest

from eval_helpers import eval_config, write_scenarios

pytestmark = pytest.mark.slow

OMEGA = 0.45  # covers the predictor's heading-rate bound (0.407 rad/s)


def _negotiations_of(cfg, brt, log, pairs):
    """The recorded negotiation results of the yielding pair (a second, in-process run of that pair)."""
    from common.logs import load_log
    from services.evaluation.runner import evaluate_log_inprocess
    from services.pipeline import default_stages

    pred, nego = default_stages(cfg)
    run = evaluate_log_inprocess(load_log(log), [(5, 6)], cfg, brt=brt, predictor=pred, negotiator=nego)
    return run.negotiations


@pytest.fixture(scope="module")
def evaluated(tmp_path_factory):
    from brt_cache.cache import ensure_cache
    from brt_cache.lookup import BRTSet
    from services.evaluation.evaluate import run_evaluation

    root = tmp_path_factory.mktemp("eval")
    cfg = eval_config(root / "brt", **{"cache.omega_margin_radps": OMEGA, "cache.a_lattice_step_mps2": 4.0})
    brt = BRTSet.open(ensure_cache(cfg, progress=False))
    log, pairs = write_scenarios(root)
    out = root / "out"
    summary = run_evaluation([log], cfg, out, pairs=str(pairs), closed_loop=True, progress=False, brt=brt)
    by = {(p["ego"], p["other"]): p for p in summary["pairs"]}
    negotiations = _negotiations_of(cfg, brt, log, pairs)
    return {"summary": summary, "negotiations": negotiations, "by": by, "out": out, "cfg": cfg, "brt": brt, "log": log, "pairs": pairs,
            "root": root}


def test_colliding_pair_flagged_by_all_before_contact(evaluated):
    p = evaluated["by"][(1, 2)]
    assert p["collided"] and p["min_ttc_s"] == 0.0
    for name, m in p["monitors"].items():
        assert m["flagged"], name
        assert m["lead_time_s"] > 0, (name, m)  # the first breach comes before the first contact


def test_far_pair_flagged_by_none(evaluated):
    p = evaluated["by"][(3, 4)]
    assert not p["collided"] and p["min_ttc_s"] is None
    for name, m in p["monitors"].items():
        assert not m["flagged"], (name, m)


def test_yielding_human_is_inferred_a_follower(evaluated):
    """The negotiation layer sees the braking human as the follower (belief in 'leader' falls)."""
    assert evaluated["summary"]["meta"]["negotiation"] == "running"
    p = evaluated["by"][(5, 6)]
    assert not p["collided"] and p["min_distance_m"] > 4.0
    assert p["monitors"]["full"]["flagged"]
    beliefs = [n[(5, 6)].belief_leader for t, n in sorted(evaluated["negotiations"].items()) if (5, 6) in n]
    assert len(beliefs) > 10
    assert beliefs[0] >= 0.3 and min(beliefs) < 0.1, beliefs


@pytest.mark.xfail(strict=True, reason="measured: on the small test cache every breach of this scene comes from "
                   "the outside-grid fail-safe (identical for all monitors); the in-grid full BRT stays positive "
                   "(V >= 1.8 even 0.02 m from contact in a tuning run), so the paper's full-but-not-negotiation "
                   "case cannot show. strict: this test fails loudly once the BRT has the resolution to show it.")
def test_yielding_human_full_but_not_negotiation(evaluated):
    p = evaluated["by"][(5, 6)]
    assert p["monitors"]["full"]["flagged"]
    assert not p["monitors"]["negotiation"]["flagged"], p["monitors"]["negotiation"]


def test_summary_files_and_ordering(evaluated):
    out = evaluated["out"]
    s = json.loads((out / "summary.json").read_text())
    assert s["monitors"]["full"]["pairs"] == 3
    assert s["monitors"]["full"]["flagged"] >= s["monitors"]["prediction"]["flagged"]
    rows = list(csv.DictReader((out / "pairs.csv").open()))
    assert {(int(r["ego"]), int(r["other"])) for r in rows} == {(1, 2), (3, 4), (5, 6)}
    md = (out / "report.md").read_text()
    assert "## Monitors" in md and "## Closed-loop counterfactual" in md


def test_figures_exist_with_axes(evaluated):
    import matplotlib.image as mpimg

    out = evaluated["out"]
    figs = evaluated["summary"]["figures"]
    names = {f.split("/")[-1].split(".")[0].split("_")[0] for f in figs}
    assert {"breach", "controllers", "scene"} <= names, figs
    for f in figs:
        path = out / f
        assert path.stat().st_size > 5000, f
        img = mpimg.imread(path)
        assert img.shape[0] > 200 and img.std() > 0.01  # not blank


def test_figure_axes_labels(evaluated):
    """Draw the figures again into memory-free files and check the axes they carry."""
    import matplotlib

    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt

    from services.evaluation import plots

    out = evaluated["root"] / "figs"
    captured = {}
    real_close = plt.close

    def keep(fig=None):
        if fig is not None and hasattr(fig, "axes"):
            captured[len(captured)] = [(a.get_xlabel(), a.get_ylabel()) for a in fig.axes]
        return real_close(fig)

    plt.close = keep
    try:
        plots.plot_breach_scatter(evaluated["summary"], out / "a.png")
        plots.plot_controllers(evaluated["cfg"], out / "b.png")
    finally:
        plt.close = real_close
    assert captured[0][0] == ("relative distance at first breach (m)", "relative speed at first breach (m/s)")
    assert captured[1][0] == ("tau (s)", "acceleration (m/s^2)")


def test_closed_loop_section(evaluated):
    cl = evaluated["summary"]["closed_loop"]
    full = cl["monitors"]["full"]
    assert full["overridden"] >= 2  # the colliding and the yielding pair
    assert full["log_contacts"] == 1
    pair = next(p for p in cl["pairs"] if (p["ego"], p["other"]) == (1, 2))
    m = pair["monitors"]["full"]
    assert m["overridden"] and m["takeover_ms"] is not None
    assert m["hardest_braking_mps2"] is not None and m["hardest_braking_mps2"] >= 0
    # the safety controller of a flagged pair acts: the ego does not follow its log exactly
    assert m["progress_lost_m"] is not None and abs(m["progress_lost_m"]) > 0.1


def test_cli_eval_bad_input(tmp_path, capsys):
    from services.cli import main

    assert main(["eval", "--tracks", str(tmp_path / "missing.csv"), "--out", str(tmp_path / "o")]) == 2
    assert "no such file" in capsys.readouterr().err


@pytest.mark.integration
def test_services_and_inprocess_give_the_same_summary(evaluated, tmp_path):
    """A shipped real log (TAF-BW k729, 5.7 s, 6 pairs) through the real stack and in process."""
    from pathlib import Path

    from services.evaluation.evaluate import run_evaluation

    log = Path(__file__).resolve().parents[1] / "data/taf-bw/recorded_trackfiles/k729_2022-03-16/vehicle_tracks_019.csv"
    out = {}
    for mode in ("inprocess", "services"):
        out[mode] = run_evaluation([log], evaluated["cfg"], tmp_path / mode, pairs="auto", mode=mode,
                                   progress=False, figures=False, brt=evaluated["brt"])
    a, b = out["inprocess"], out["services"]
    assert a["monitors"]["full"]["pairs"] == 6
    assert a["monitors"] == b["monitors"]
    assert a["pairs"] == b["pairs"]
    assert a["diagnostics"] == b["diagnostics"]
