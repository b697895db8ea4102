"""`nabrt demo` end to end: the shipped k729 log through the embedded router and the real services.

The demo builds its cache on first use; here it is pointed at the evaluation tests' shared small
cache (same parameters via --cfg), so the test measures the demo, not the solver.
"""

from __future__ import annotations

import json

import pytest

from eval_helpers import TEST_CACHE_OVERRIDES

# The limit is a hang guard for a loaded machine (at load 11-13 this test once passed 600 s): the
# demo's own waits are progress-based (a service whose workers exit fails the start at once, the replay
# resends on a stall and gives up after a few), so only a true hang runs into it.
pytestmark = [pytest.mark.slow, pytest.mark.integration, pytest.mark.timeout(3600)]


def _cfg_flags(cache_dir):
    flags = ["--cfg", f"cache.dir={cache_dir}"]
    for k, v in TEST_CACHE_OVERRIDES.items():
        flags += ["--cfg", f"{k}={v}"]
    return flags


def test_demo_services_end_to_end(eval_brt_dir, tmp_path, capsys):
    from nabrt.services.cli import main

    out = tmp_path / "demo"
    rc = main(["demo", "--out", str(out), "--no-closed-loop", *_cfg_flags(eval_brt_dir)])
    captured = capsys.readouterr()
    assert rc == 0, captured.err[-3000:]
    # the per-monitor verdict table and the phase timings are printed
    for name in ("full", "prediction", "negotiation"):
        assert f"\n{name}" in captured.out
    assert "total_s" in captured.out
    assert "embedded router listening" in captured.err and "arbiter up" in captured.err
    s = json.loads((out / "summary.json").read_text())
    assert s["meta"]["mode"] == "services"
    assert s["meta"]["logs"] == ["k729_2022-03-16_vehicle_tracks_011"]
    assert s["monitors"]["full"]["pairs"] == 6
    assert s["meta"]["predictor"] == "running"
    assert (out / "report.md").stat().st_size > 1000
    assert (out / "figures" / "breach_scatter.png").stat().st_size > 5000

    # --mode services (the demo) and --mode inprocess give the same summary on this shipped log
    from nabrt.common.config import load_config
    from nabrt.services.evaluation.demo import demo_log_path, demo_map_path, demo_overrides
    from nabrt.services.evaluation.evaluate import run_evaluation

    # both with the recording's map: the predictor service loads it through predictor.maps_from
    assert s["meta"]["map_note"].startswith(f"map {demo_map_path()} used by the predictor service"), s["meta"]
    ov = demo_overrides()
    ov.update({"cache.dir": str(eval_brt_dir), **TEST_CACHE_OVERRIDES})
    ip = run_evaluation(
        [demo_log_path()],
        load_config(None, ov),
        tmp_path / "ip",
        pairs="auto",
        mode="inprocess",
        map_path=str(demo_map_path()),
        progress=False,
        figures=False,
    )
    assert ip["meta"]["map_note"] == f"map {demo_map_path()} used by the predictor"
    assert ip["monitors"] == s["monitors"]
    assert ip["pairs"] == s["pairs"]
    assert ip["diagnostics"] == s["diagnostics"]
