"""`nabrt eval` end to end on synthetic pairs with known answers: real pipeline, real small BRT cache.

One module-scoped run (cache build + one evaluation with figures and the closed loop) feeds every
test, to stay inside the evaluation's test-time budget.
"""

from __future__ import annotations

import csv
import json

import numpy as np
import pytest

from eval_helpers import TEST_CACHE_OVERRIDES, eval_config, write_scenarios

pytestmark = [pytest.mark.slow, pytest.mark.timeout(3600)]  # a hang guard for a loaded machine

YIELD_MARGIN_M = 0.1  # the negotiation-aware value's least margin on the yielding scene (V is in metres)


@pytest.fixture(scope="module")
def evaluated(tmp_path_factory, eval_brt_dir):
    from nabrt.brt_cache.cache import ensure_cache
    from nabrt.brt_cache.lookup import BRTSet
    from nabrt.services.evaluation.evaluate import run_evaluation

    root = tmp_path_factory.mktemp("eval")
    cfg = eval_config(eval_brt_dir, **TEST_CACHE_OVERRIDES)
    brt = BRTSet.open(ensure_cache(cfg, progress=False))
    log, pairs = write_scenarios(root)
    out = root / "out"
    runs: list = []
    summary = run_evaluation(
        [log], cfg, out, pairs=str(pairs), closed_loop=True, progress=False, brt=brt, keep_runs=runs
    )
    by = {(p["ego"], p["other"]): p for p in summary["pairs"]}
    negotiations = runs[0].negotiations
    return {
        "summary": summary,
        "negotiations": negotiations,
        "verdicts": runs[0].verdicts,
        "by": by,
        "out": out,
        "cfg": cfg,
        "brt": brt,
        "log": log,
        "pairs": pairs,
        "root": root,
    }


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
    assert not p["collided"] and p["min_distance_m"] > 1.0
    assert p["monitors"]["full"]["flagged"]
    assert p["monitors"]["full"]["first_breach_ms"] >= 800  # inside the grid, after the braking began
    beliefs = [n[(5, 6)].belief_leader for t, n in sorted(evaluated["negotiations"].items()) if (5, 6) in n]
    assert len(beliefs) > 10
    assert beliefs[0] >= 0.3 and min(beliefs) < 0.1, beliefs


# Issue 19: with the IRL card fitted on TAF-BW + SUMO (501b7fc; held-out log-likelihood -4.38 per demo
# against -5.83 for the previous card and -5.30 uniform) the follower's policy is flatter (beta 10.4
# against 61.4): Algorithm 1 keeps 53-74 controllers at 1.0-1.9 s, among them an accelerating family,
# and the scene is breached at 1.3 s (value -0.13; the full BRT -0.22). With the previous card these
# pass (all four, measured). Narrowing here needs a policy the held-out data supports, not an
# assertion loosened: strict, so the day they pass it shows.
_YIELD_NOT_NARROWED = pytest.mark.xfail(
    strict=True,
    reason="issue 19: the data-fitted policy keeps accelerating controllers at the yield (breach at 1.3 s)",
)


@_YIELD_NOT_NARROWED
def test_negotiation_narrows_where_only_hard_braking_avoids_the_ego(evaluated):
    """Where the full BRT is breached by the yielding human, the negotiation-aware BRT clears it by a
    margin, and the entry that decides its value (the union's minimiser) is a profile band that
    brakes over its first piece: the worst case it guards is the follower's braking."""
    fam = evaluated["brt"].families
    assert fam is not None, "the evaluation cache has no profile-band families"
    key = next(k for k in evaluated["verdicts"] if tuple(k)[-2:] == (5, 6))
    narrowed = []
    for v in evaluated["verdicts"][key]:
        m = {x.monitor: x for x in v.monitors}
        neg, full = m["negotiation"], m["full"]
        if full.breach:
            assert not neg.breach and neg.value > full.value + YIELD_MARGIN_M, (v.timestamp_ms, neg, full)
            for e in neg.entries:
                k = fam.parse(e)
                assert fam.hi[k][0] <= 0.0, (v.timestamp_ms, e, fam.hi[k])  # brakes over its first piece
            narrowed.append(v.timestamp_ms)
    assert narrowed, "the full BRT never flagged the yielding human"


@_YIELD_NOT_NARROWED
def test_yielding_human_worst_case_is_its_braking_not_its_maximum_held(evaluated):
    """Issue 19: an interval BRT lets the human hold the kept controllers' largest acceleration for
    the whole horizon (their acting ranges' upper end); the profile bands follow the kept profiles in
    time. On steps after the braking began, every kept family brakes over the first piece while the
    interval union's upper end is a hard acceleration: the bands hold the braking, not the maximum."""
    fam = evaluated["brt"].families
    rows = []
    for t, outs in sorted(evaluated["negotiations"].items()):
        out = outs.get((5, 6))
        if out is None or out.degraded or not out.kept or t < 800:
            continue
        if not all(e.startswith("pb") for e in out.entries):
            continue
        held = float(np.max(np.asarray(out.a_intervals).reshape(-1, 2)[:, 1]))
        early = max(float(fam.hi[fam.parse(e)][0]) for e in out.entries)
        rows.append((t, held, early))
    braking = [r for r in rows if r[2] <= 0.0 and r[1] >= 1.5]
    assert len(braking) >= 2, rows


@_YIELD_NOT_NARROWED
def test_yielding_human_full_but_not_negotiation(evaluated):
    """The paper's claim on the tests' yield (issue 19): the full BRT flags the braking human, the
    negotiation-aware one does not, with a margin on every step after the first second."""
    p = evaluated["by"][(5, 6)]
    assert p["monitors"]["full"]["flagged"]
    assert not p["monitors"]["negotiation"]["flagged"], p["monitors"]["negotiation"]
    key = next(k for k in evaluated["verdicts"] if tuple(k)[-2:] == (5, 6))
    values = [
        x.value
        for v in evaluated["verdicts"][key]
        if v.timestamp_ms >= 1000
        for x in v.monitors
        if x.monitor == "negotiation"
    ]
    assert values and min(values) >= YIELD_MARGIN_M, min(values)


def test_yield_scan_bookkeeping_agrees_with_the_evaluation(evaluated):
    """benchmarks/yield_scan.py reads a scene's verdict stream as the evaluation does (same first
    breaches), and counts the step at which the negotiation layer narrowed."""
    import importlib.util
    from pathlib import Path

    from nabrt.services.evaluation.synthetic import YieldScene

    path = Path(__file__).resolve().parents[1] / "benchmarks" / "yield_scan.py"
    spec = importlib.util.spec_from_file_location("yield_scan", path)
    scan = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(scan)
    key = next(k for k in evaluated["verdicts"] if tuple(k)[-2:] == (5, 6))
    row = scan.scene_row(YieldScene(), evaluated["verdicts"][key], margin=0.25)
    pair = evaluated["by"][(5, 6)]
    for m in scan.MONITORS:
        assert row[m]["flagged"] == pair["monitors"][m]["flagged"]
        assert row[m]["first_breach_ms"] == pair["monitors"][m]["first_breach_ms"]
    # the narrowed-step count as the scan defines it, recounted from the stream (whether the yield is
    # narrowed at all is the expected failures' claim above, not this bookkeeping's)
    verdicts = evaluated["verdicts"][key]
    by_monitor = [{x.monitor: x for x in v.monitors} for v in verdicts]
    recount = sum(
        not mv["negotiation"].reason
        and not mv["prediction"].reason
        and mv["negotiation"].value > mv["prediction"].value + 0.25
        for mv in by_monitor
    )
    assert row["steps"] == len(verdicts) and row["steps_narrowed"] == recount
    assert row["full"]["min_value"] < 0
    summary = scan.summarize([row], margin=0.25)
    assert summary["scenes"] == 1 and summary["flagged"]["full"] == 1
    assert summary["full_flagged_negotiation_not"] == int(not row["negotiation"]["flagged"])


def test_summary_files_and_ordering(evaluated):
    out = evaluated["out"]
    s = json.loads((out / "summary.json").read_text())
    assert s["monitors"]["full"]["pairs"] == 3
    assert s["monitors"]["full"]["flagged"] >= s["monitors"]["prediction"]["flagged"]
    rows = list(csv.DictReader((out / "pairs.csv").open()))
    assert {(int(r["ego"]), int(r["other"])) for r in rows} == {(1, 2), (3, 4), (5, 6)}
    md = (out / "report.md").read_text()
    assert "## Monitors" in md and "## Closed-loop counterfactual" in md
    nn = s["negotiation_narrowing"]  # read from the recorded unions (tests/test_eval_narrowing.py)
    assert nn["steps_compared"] == nn["same"] + nn["narrower"] + nn["not_narrower"] > 0
    assert 0 <= nn["upper_end_below_prediction"] <= nn["steps_compared"]
    assert nn["kept_controllers"]["median"] >= 1 and nn["union_upper_end_mps2"]["median"] <= 3.0
    assert "## Negotiation layer against the predictor" in md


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

    from nabrt.services.evaluation import plots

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
    from nabrt.services.cli import main

    assert main(["eval", "--tracks", str(tmp_path / "missing.csv"), "--out", str(tmp_path / "o")]) == 2
    assert "no such file" in capsys.readouterr().err


def test_cli_eval_bad_pairs_fail_before_any_cache_build(tmp_path, capsys):
    from nabrt.services.cli import main

    log = tmp_path / "l" / "vehicle_tracks_000.csv"
    from eval_helpers import scenario_tracks, write_interaction_csv

    write_interaction_csv(log, scenario_tracks()["far"])
    bad = tmp_path / "pairs.txt"
    bad.write_text("3,99\n")
    argv = [
        "eval",
        "--tracks",
        str(log),
        "--out",
        str(tmp_path / "o"),
        "--cfg",
        f"cache.dir={tmp_path / 'nocache'}",
    ]
    assert main(argv + ["--pairs", str(bad)]) == 2
    assert "names a track the log does not have" in capsys.readouterr().err
    assert main(argv + ["--pairs", "bogus"]) == 2
    assert "neither auto, interacting nor a file" in capsys.readouterr().err
    assert not (tmp_path / "nocache").exists()
