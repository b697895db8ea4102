"""bench_fleet.py's per-hop breakdown (part c) from recorded arrival times, without a stack."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import pytest

from nabrt.common import keys
from nabrt.common import messages as m

from messages_helpers import examples

BENCH = Path(__file__).resolve().parents[1] / "benchmarks" / "bench_fleet.py"


@pytest.fixture(scope="module")
def bench():
    spec = importlib.util.spec_from_file_location("bench_fleet", BENCH)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _recorder(bench, vb: m.VerdictBatch, arrivals: dict[str, float | None], frame_ts_ms: int):
    """A HopRecorder holding one frame and its shard's batches, arriving at ``arrivals`` (s)."""
    rec = bench.HopRecorder.__new__(bench.HopRecorder)  # no session: breakdown() reads the lists only
    rec.run = vb.run
    frame = m.Frame(run=vb.run, log=vb.log, seq=vb.seq, timestamp_ms=frame_ts_ms, agents=())
    rec.frames = [(arrivals["frame"], keys.frames(vb.run, vb.log), frame.to_wire())]
    rec.batches = {k: [] for k in bench.HopRecorder.KINDS}
    for kind in ("plan", "pred", "nego"):
        if arrivals.get(kind) is not None:
            rec.batches[kind].append(
                (arrivals[kind], keys.batch(kind, vb.run, vb.shard, vb.log, vb.seq), None)
            )
    rec.batches["verdict"].append(
        (arrivals["verdict"], keys.batch("verdict", vb.run, vb.shard, vb.log, vb.seq), vb.to_wire())
    )
    return rec


def test_hops_in_order(bench):
    vb = examples()["VerdictBatch"]
    t = 100.0
    rec = _recorder(
        bench,
        vb,
        {"plan": t, "frame": t + 0.001, "pred": t + 0.011, "nego": t + 0.031, "verdict": t + 0.051},
        vb.timestamp_ms,
    )
    out = rec.breakdown()
    obs = out["observer_ms"]
    n = len(vb.verdicts)
    assert out["verdicts"] == n
    assert obs["publish_to_frame"]["p50"] == pytest.approx(1.0, abs=0.01)
    assert obs["to_prediction"]["p50"] == pytest.approx(11.0, abs=0.01)
    assert obs["prediction_to_negotiation"]["p50"] == pytest.approx(20.0, abs=0.01)
    assert obs["negotiation_to_verdict"]["p50"] == pytest.approx(20.0, abs=0.01)
    assert obs["frame_to_verdict"]["p50"] == pytest.approx(51.0, abs=0.01)
    assert obs["schedule_lag"]["p50"] == pytest.approx(0.0, abs=0.01)  # the only frame is the anchor
    assert out["decided_without"] == dict.fromkeys(out["decided_without"], 0)
    want = dict(vb.verdicts[0].latency_ms)
    assert {k: d["p50"] for k, d in out["arbiter_ms"].items()} == pytest.approx(want)


def test_a_verdict_before_its_negotiation_batch_is_counted_not_timed(bench):
    vb = examples()["VerdictBatch"]
    t = 50.0
    rec = _recorder(
        bench, vb, {"frame": t, "pred": t + 0.010, "nego": t + 1.5, "verdict": t + 1.0}, vb.timestamp_ms
    )
    out = rec.breakdown()
    assert out["decided_without"]["negotiation_after_verdict"] == len(vb.verdicts)
    assert out["decided_without"]["prediction_after_verdict"] == 0
    assert out["observer_ms"]["prediction_to_negotiation"] == {"n": 0}
    assert out["observer_ms"]["negotiation_to_verdict"] == {"n": 0}
    assert out["observer_ms"]["frame_to_verdict"]["p50"] == pytest.approx(1000.0, abs=0.01)
    rec = _recorder(bench, vb, {"frame": t, "verdict": t + 1.0}, vb.timestamp_ms)
    out = rec.breakdown()
    assert out["decided_without"]["no_prediction_batch"] == len(vb.verdicts)
    assert out["decided_without"]["no_negotiation_batch"] == len(vb.verdicts)
