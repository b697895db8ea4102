"""`nabrt predictor eval` and the streaming stage: exact report keys, stage = direct prediction."""

from __future__ import annotations

import json

import numpy as np
import pytest

from common.config import load_config
from common.logs import load_log
from services.cli import main
from services.predictor.logic import Predictor, PredictionStage
from predictor_helpers import K729_001, K729_003

KEYS = {"ade_1s", "fde_1s", "ade_2s", "fde_2s", "ade_3s", "fde_3s"}


def test_eval_cli_writes_exact_keys(tmp_path, capsys):
    out = tmp_path / "ev.json"
    rc = main(["predictor", "eval", "--tracks", str(K729_001), "--json", str(out)])
    assert rc == 0
    rep = json.loads(out.read_text())
    assert set(rep) == {"model", "constant_velocity", "constant_turn_rate", "bound_coverage", "agents"}
    for k in ("model", "constant_velocity", "constant_turn_rate"):
        assert set(rep[k]) == KEYS
        assert all(np.isfinite(v) and v >= 0 for v in rep[k].values())
        assert rep[k]["fde_3s"] >= rep[k]["fde_1s"]
    assert 0.0 <= rep["bound_coverage"] <= 1.0
    assert rep["agents"] > 0
    assert json.loads(capsys.readouterr().out) == rep


def test_eval_cli_bad_input(tmp_path):
    assert main(["predictor", "eval", "--tracks", str(tmp_path / "none.csv"), "--json", str(tmp_path / "o")]) == 2
    bad = tmp_path / "bad.csv"
    bad.write_text("track_id,timestamp_ms\n1,x\n")
    assert main(["predictor", "eval", "--tracks", str(bad), "--json", str(tmp_path / "o")]) == 2


def test_stage_from_frames_equals_prediction_from_the_log():
    """The service/pipeline path (frames buffered one by one) predicts exactly what the log's
    arrays give through history_from_track."""
    cfg = load_config()
    pred = Predictor.load(None, cfg)
    lg = load_log(K729_003)
    stage = PredictionStage(pred)
    from services.replay.logic import frames_of

    t0 = int(lg.timestamps_ms[0])
    frames = frames_of(lg, "t", t_range_ms=(t0, t0 + 6000))
    checked = 0
    for frame in frames:
        ids = [a.track_id for a in frame.agents if a.agent_type == "car"]
        msgs = stage.step(frame, ids)
        if frame.seq % 10 or not ids:
            continue
        direct = pred.predict([pred.history(lg.tracks[i], frame.timestamp_ms) for i in ids])
        for o in direct:
            m = msgs[o.track_id]
            assert m.degraded == o.degraded
            assert m.a_bound_mps2 == pytest.approx(o.a_bound_mps2, abs=1e-9)
            np.testing.assert_allclose(m.path_xy, o.path_xy, atol=1e-9)
            checked += 1
    assert checked > 5
    assert stage.counts["predicted"] > checked


def test_stage_with_lane_maps_says_it_used_the_map():
    from services.predictor.logic import lane_maps_for_logs
    from services.replay.logic import frames_of

    cfg = load_config()
    pred = Predictor.load(None, cfg)
    lg = load_log(K729_003)
    maps = lane_maps_for_logs([K729_003])
    with_map, without = PredictionStage(pred, maps), PredictionStage(pred)
    t0 = int(lg.timestamps_ms[0])
    used = []
    for frame in frames_of(lg, "t", t_range_ms=(t0, t0 + 3000)):
        ids = [a.track_id for a in frame.agents if a.agent_type == "car"]
        a, b = with_map.step(frame, ids), without.step(frame, ids)
        used += [m.used_map for m in a.values()]
        assert not any(m.used_map for m in b.values())
    assert any(used)
