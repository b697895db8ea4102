"""The same log gives the same verdicts at any number of workers per service (issue 15, items 4-5).

Each predictor and negotiation worker gets only its shards' ``PlanBatch``es (services/replay/history.py),
in bursts whose size depends on the load, and predictions from whichever predictor worker owns the
shard. Two ways that made the verdicts depend on the worker count and the load were found by diffing
the stored verdicts of W = 1, 2, 4 against ``run_fleet_inprocess`` (k729 files 001/004/007/010):

* a burst fed every batch's history window before any frame was observed, so a car that skipped
  frames in one worker's shards brought later samples in first and its earlier frame's own sample
  was refused ("gap inside the history" in the prediction);
* a pair's steps ran out of seq order in the negotiation when its other car's prediction came early
  in another shard's batch ("time went backwards", the belief missed an update).

The unit tests drive the Zenoh-free cores with the replay's own batches; the last one runs the real
processes on loopback at W = 1 and W = 2 and compares every verdict with the in-process pipeline's.
"""

from __future__ import annotations

import json
import subprocess
from pathlib import Path
from typing import Any

import pytest

from services_helpers import LOG_001, REPO, free_endpoint, run_nabrt, write_config

LOG_004 = REPO / "data/taf-bw/recorded_trackfiles/k729_2022-03-16/vehicle_tracks_004.csv"
N_SHARDS = 16


@pytest.fixture(scope="module")
def log004() -> dict[str, Any]:
    """k729 file 004 as the replay publishes it: frames, pairs, plan batches per seq."""
    from nabrt.common.config import load_config
    from nabrt.common.identity import pair_steps_of_frame
    from nabrt.common.logs import load_log
    from nabrt.services.replay.history import TrackWindows, history_ms_for, plan_batches
    from nabrt.services.replay.logic import frames_of, load_pairs, plans_for_frame

    cfg = load_config(None, {"service.n_shards": N_SHARDS}, env={})
    log = load_log(LOG_004)
    pairs = load_pairs(log, "auto", cfg)
    frames = frames_of(log, "r")
    windows = TrackWindows(frames)
    present, plans, batches = {}, {}, {}
    for f in frames:
        pres = pair_steps_of_frame((a.track_id for a in f.agents), pairs)
        present[f.seq] = pres
        plans[f.seq] = plans_for_frame(log, f, pres, cfg)
        batches[f.seq] = plan_batches(f, plans[f.seq], pres, N_SHARDS, windows, history_ms_for(cfg), run="r")
    return {"cfg": cfg, "frames": frames, "present": present, "plans": plans, "batches": batches}


@pytest.fixture(scope="module")
def stage_predictions(log004: dict[str, Any]) -> dict[tuple[int, int], Any]:
    """(seq, track) → the Prediction of the in-process stage fed every frame."""
    from nabrt.services.predictor.logic import PredictionStage, Predictor

    stage = PredictionStage(Predictor.load(None, log004["cfg"]), None, run="")
    out = {}
    for f in log004["frames"]:
        for t, m in stage.step(f, sorted({o for _, o in log004["present"][f.seq]})).items():
            out[(f.seq, t)] = m
    return out


def _pred_fields(m: Any) -> tuple:
    return (m.degraded, m.path_xy.tobytes(), m.speed_mps.tobytes(), m.a_bound_mps2, m.omega_bound_radps)


@pytest.mark.parametrize("burst", [8, 30])
def test_predictor_core_on_half_the_shards_in_bursts_predicts_as_the_stage(
    log004: dict[str, Any], stage_predictions: dict, burst: int
) -> None:
    """Each of two workers' cores (rendezvous over two names), fed its shards' batches and flushed every
    ``burst`` batches, publishes exactly the stage's predictions (at HEAD 1a4fa06 bursts of 8 gave
    "gap inside the history" for car 499 at seqs 56-57, at W = 1 and W = 2 alike)."""
    from nabrt.common import keys
    from nabrt.services.predictor.logic import Predictor
    from nabrt.services.predictor.service import PredictorCore

    cfg = log004["cfg"]
    pred = Predictor.load(None, cfg)
    workers = ["pa", "pb"]
    seen = 0
    for w in workers:
        owned = keys.owned_shards(w, workers, N_SHARDS)
        got: dict[tuple[int, int], Any] = {}

        def publish(_key: str, b: Any, got: dict = got) -> None:
            for p in b.predictions:
                got[(b.seq, p.track_id)] = p

        core = PredictorCore(cfg, pred, owned.__contains__, publish, None, None, defer=True)
        n = 0
        for f in log004["frames"]:
            for b in log004["batches"][f.seq]:
                if b.shard in owned:
                    core.on_plan_batch(b)
                    n += 1
                    if n % burst == 0:
                        core.flush()
        core.flush()
        differ = [k for k, m in got.items() if _pred_fields(m) != _pred_fields(stage_predictions[k])]
        assert not differ, [(k, got[k].degraded, stage_predictions[k].degraded) for k in differ[:3]]
        seen += len(got)
    assert seen >= len(stage_predictions)  # every prediction was published by some worker


def test_negotiation_core_runs_a_pair_in_order_when_another_shard_brings_its_prediction_early(
    log004: dict[str, Any], stage_predictions: dict
) -> None:
    """One core owning every shard; the prediction batches of one shard come ``lag`` frames late (its
    predictor worker is slower), the others at once. A car that is the other of pairs in the late shard
    and in another one then has its prediction early: the late shard's steps must still run in seq
    order and give the stage's results (at HEAD 1a4fa06: "time went backwards" and beliefs off)."""
    from nabrt.common.messages import PredictionBatch
    from nabrt.services.negotiation.logic import NegotiationModel, NegotiationStage
    from nabrt.services.negotiation.service import NegotiationCore

    cfg = log004["cfg"]
    model = NegotiationModel(cfg)
    ref_stage = NegotiationStage(model)
    ref = {}
    for f in log004["frames"]:
        pres = log004["present"][f.seq]
        preds = {t: m for (s, t), m in stage_predictions.items() if s == f.seq}
        plans = {p.track_id: p for p in log004["plans"][f.seq]} if pres else {}
        for k, m in ref_stage.step(f, pres, preds if pres else {}, plans).items():
            ref[(f.seq, *k)] = m
    # the late shard: the one whose pairs' others are most often also in another shard's batch
    shared: dict[int, int] = {}
    for bs in log004["batches"].values():
        others = [{o for _, o in b.pairs} for b in bs]
        for i, b in enumerate(bs):
            rest = set().union(*(o for j, o in enumerate(others) if j != i))
            shared[b.shard] = shared.get(b.shard, 0) + len(others[i] & rest)
    late = max(shared, key=lambda s: shared[s])
    assert shared[late] > 0

    got: dict[tuple[int, int, int], Any] = {}

    def publish(_key: str, b: Any) -> None:
        for r in b.results:
            got[(b.seq, r.ego, r.other)] = r

    core = NegotiationCore(cfg, model, lambda s: True, publish, None, defer=True)

    def pred_batch(b: Any) -> PredictionBatch:
        others = sorted({o for _, o in b.pairs})
        return PredictionBatch(
            run=b.run, log=b.log, seq=b.seq, timestamp_ms=b.timestamp_ms, shard=b.shard, n_shards=N_SHARDS,
            predictions=tuple(stage_predictions[(b.seq, t)] for t in others if (b.seq, t) in stage_predictions),
        )  # fmt: skip

    lag = 3
    held: list[Any] = []
    for f in log004["frames"]:
        for b in log004["batches"][f.seq]:
            core.on_plan_batch(b)
            if b.shard == late:
                held.append(b)
            else:
                core.on_prediction_batch(pred_batch(b))
        while held and held[0].seq <= f.seq - lag:
            core.on_prediction_batch(pred_batch(held.pop(0)))
        core.flush()
    for b in held:
        core.on_prediction_batch(pred_batch(b))
    core.flush()

    def fields(m: Any) -> tuple:
        return (m.degraded, m.entries, m.kept, m.belief_leader, m.kept_mass)

    assert got.keys() == ref.keys()
    differ = [k for k in ref if fields(got[k]) != fields(ref[k])]
    assert not differ, [(k, got[k].degraded, ref[k].degraded) for k in differ[:3]]


# -- real processes ------------------------------------------------------------------------------
def nabrt(*args: str, timeout: float = 600) -> subprocess.CompletedProcess[str]:
    return run_nabrt(*args, timeout=timeout)


def stored(cfg: Any, run: str) -> dict[tuple[str, int, int, int], tuple]:
    """Every stored verdict of ``run``: (log, ego, other, seq) → each monitor's fields (no latencies)."""
    from nabrt.services.verdicts.client import VerdictClient

    out = {}
    with VerdictClient(cfg) as c:
        for p in c.pairs(run):
            for v in c.history(run, p):
                out[(v.log, v.ego, v.other, v.seq)] = tuple(
                    (m.monitor, m.value, m.breach, m.degraded, m.reason, tuple(m.entries)) for m in v.monitors
                )
    return out


@pytest.mark.integration
@pytest.mark.slow
def test_workers_1_and_2_give_the_in_process_verdicts(tmp_path: Path, services_brt: Path) -> None:
    """``nabrt up --workers W`` for W = 1 and 2, two k729 logs replayed at once at ``--speed max``:
    every verdict (decision, value and degraded reasons of every monitor) equal at both W and equal to
    ``run_fleet_inprocess`` on the same logs."""
    from nabrt.brt_cache.cache import ensure_cache
    from nabrt.brt_cache.lookup import BRTSet
    from nabrt.common.config import load_config
    from nabrt.common.logs import load_log
    from nabrt.services.pipeline import default_stages, run_fleet_inprocess

    ep = free_endpoint()
    cfg_path = write_config(tmp_path / "c.toml", services_brt, [ep], [ep])
    cfg = load_config(cfg_path, env={})
    logs = [LOG_001, LOG_004]
    got = {}
    for w in (1, 2):
        state = tmp_path / f"state{w}"
        up = nabrt("up", "--workers", str(w), "--state-dir", str(state), "--config", str(cfg_path))
        assert up.returncode == 0, up.stderr[-3000:]
        try:
            out = nabrt(
                "replay", *map(str, logs), "--run", f"w{w}", "--speed", "max", "--wait",
                "--state-dir", str(state), "--config", str(cfg_path),
            )  # fmt: skip
            assert out.returncode == 0, out.stderr[-3000:]
            summary = json.loads(out.stdout[out.stdout.index("{") :])
            assert summary["missing"] == 0, summary
            got[w] = stored(cfg, f"w{w}")
        finally:
            nabrt("down", "--state-dir", str(state))
    pred, nego = default_stages(cfg)
    res = run_fleet_inprocess(
        [load_log(p) for p in logs],
        "auto",
        cfg,
        predictor=pred,
        negotiator=nego,
        brt=BRTSet.open(ensure_cache(cfg, progress=False)),
    )
    ref = {
        (v.log, v.ego, v.other, v.seq): tuple(
            (m.monitor, m.value, m.breach, m.degraded, m.reason, tuple(m.entries)) for m in v.monitors
        )
        for r in res
        for v in r.verdicts
    }
    assert len(ref) > 500
    for w in (1, 2):
        assert got[w].keys() == ref.keys(), w
        differ = [k for k in ref if got[w][k] != ref[k]]
        assert not differ, (w, len(differ), [(k, ref[k], got[w][k]) for k in differ[:2]])
