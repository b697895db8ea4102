"""`nabrt predictor eval` and the streaming stage: exact report keys, stage = direct prediction."""

from __future__ import annotations

import json

import numpy as np
import pytest

from nabrt.common.config import load_config
from nabrt.common.logs import load_log
from nabrt.services.cli import main
from nabrt.services.predictor.logic import PredictionStage, Predictor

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
    assert (
        main(["predictor", "eval", "--tracks", str(tmp_path / "none.csv"), "--json", str(tmp_path / "o")])
        == 2
    )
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
    from nabrt.services.replay.logic import frames_of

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
    from nabrt.services.predictor.logic import lane_maps_for_logs
    from nabrt.services.replay.logic import frames_of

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


def test_maps_from_config_loads_every_log_map_or_refuses_a_bad_root(tmp_path):
    from nabrt.services.predictor.logic import lane_maps_for_logs, lane_maps_from_config

    assert lane_maps_from_config(load_config()) is None  # unset: no map features
    root = K729_003.parents[2]
    maps = lane_maps_from_config(load_config(None, {"predictor.maps_from": str(root)}))
    assert maps is not None and "k729_2022-03-16_vehicle_tracks_003" in maps
    assert "k733_2018-05-02_vehicle_tracks_000" in maps
    # the same map and origin as loading it for the one log
    one = lane_maps_for_logs([K729_003])["k729_2022-03-16_vehicle_tracks_003"]
    got = maps["k729_2022-03-16_vehicle_tracks_003"]
    assert type(got) is type(one) and len(got.lanes) == len(one.lanes)
    for bad in (tmp_path / "missing", tmp_path):
        with pytest.raises(ValueError, match="predictor.maps_from: no track files"):
            lane_maps_from_config(load_config(None, {"predictor.maps_from": str(bad)}))


def test_services_mode_map_note_and_config():
    from nabrt.common.logs import find_map
    from nabrt.services.evaluation.evaluate import _services_map

    cfg = load_config()
    lg = load_log(K729_003)
    osm = find_map(K729_003)
    got, note = _services_map(cfg, str(osm), [lg])
    assert (
        got.predictor.maps_from == str(K729_003.resolve().parents[2])
        and "used by the predictor service" in note
    )
    k733 = find_map(K729_003.parents[1] / "k733_2018-05-02" / "vehicle_tracks_000.csv")
    got, note = _services_map(cfg, str(k733), [lg])  # another recording's map: not what the service would use
    assert got is cfg and "NOT used" in note
    assert _services_map(cfg, None, [lg])[0] is cfg
