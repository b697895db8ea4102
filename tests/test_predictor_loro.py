"""Leave-recordings-out evaluation: the folds, the held-out table, the calibration set, short histories."""

from __future__ import annotations

import numpy as np
import pytest

from nabrt.common.config import load_config
from nabrt.services.predictor.calibration import CalibrationSet, collect_calibration
from nabrt.services.predictor.dataset import concat_windows, loro_folds
from nabrt.services.predictor.evaluate import encode_windows, window_groups
from nabrt.services.predictor.train import TrainSettings, crossval, loro_summary

from predictor_helpers import synthetic_windows

RECS = (
    [f"k729_2022-03-16/vehicle_tracks_{i:03d}" for i in range(25)]
    + ["k733_2018-05-02/vehicle_tracks_000"]
    + [f"sumo_roundabout/vehicle_tracks_{i:03d}" for i in range(3)]
    + [f"sumo_merge/vehicle_tracks_{i:03d}" for i in range(2)]
)


def test_folds_hold_every_recording_out_exactly_once_and_never_on_both_sides():
    folds = loro_folds(RECS)
    held = [r for _, rs in folds for r in rs]
    assert sorted(held) == sorted(RECS) and len(held) == len(set(held))
    for name, rs in folds:
        train = set(RECS) - set(rs)
        assert not train & set(rs), name
    by_name = dict(folds)
    # a whole location unseen: k733 and each simulated scenario are one fold each
    assert by_name["k733_2018-05-02"] == ("k733_2018-05-02/vehicle_tracks_000",)
    assert len(by_name["sumo_roundabout"]) == 3
    k729 = [f for f in by_name if f.startswith("k729")]
    assert len(k729) == 4 and sum(len(by_name[f]) for f in k729) == 25
    with pytest.raises(ValueError):
        loro_folds(RECS, files_per_fold=0)


def test_crossval_model_beats_cv_on_held_out_synthetic_recordings():
    cfg = load_config()
    w = concat_windows(
        [
            synthetic_windows(300, "simA/vehicle_tracks_000", 1),
            synthetic_windows(300, "simB/vehicle_tracks_000", 2),
        ]
    )
    inputs = encode_windows(w, None)
    s = TrainSettings(epochs=25, hidden=64, lane_hidden=16, batch=32, lr=3e-3, hist_noise_m=0.0)
    res = crossval(cfg, w, inputs, s, with_map=False)
    assert [f["held_out"] for f in res["folds"]] == [["simA/vehicle_tracks_000"], ["simB/vehicle_tracks_000"]]
    for rec, rows in res["per_recording"].items():
        r = rows["moving"]
        assert r["n"] > 250
        # accelerating / braking / turning cars: constant velocity is clearly wrong, the model is not
        assert r["fde_2s"]["model"] < 0.8 * r["fde_2s"]["cv"], (rec, r["fde_2s"])
    summ = loro_summary(res["per_recording"])
    assert summ["recordings_worse_than_cv"] == [] and summ["worst_ratio_fde_2s"] < 0.8
    cal = res["calibration"]
    assert len(cal) == 600 and set(cal.recordings) == {"simA/vehicle_tracks_000", "simB/vehicle_tracks_000"}
    # the same fold twice is refused (one recording on both sides of some fold)
    with pytest.raises(ValueError, match="twice"):
        crossval(
            cfg, w, inputs, s, folds=[("a", ["simA/vehicle_tracks_000"]), ("b", ["simA/vehicle_tracks_000"])]
        )


def _calib(n: int = 40, seed: int = 0) -> CalibrationSet:
    from nabrt.common.config import load_config
    from nabrt.services.predictor.model import ModelSpec, TrajectoryNet
    from nabrt.services.predictor.train import zero_predictor

    w = synthetic_windows(n, "simC/vehicle_tracks_001", seed)
    net = TrajectoryNet(ModelSpec(hidden=16, lane_hidden=8)).eval()
    return collect_calibration(zero_predictor(net, load_config(), "test"), w, None)


def test_calibration_set_round_trips_through_safetensors(tmp_path):
    from safetensors import safe_open
    from safetensors.numpy import load_file, save_file

    cal = _calib()
    assert cal.e_a.shape == (40, 30) and cal.horizon_steps == 30 and len(cal) == 40
    np.testing.assert_allclose(cal.e_a, cal.a_true - cal.a_pred)
    assert np.all(np.isfinite(cal.e_omega) == (np.isfinite(cal.e_omega)))
    path = tmp_path / "c.safetensors"
    save_file(cal.to_tensors(), str(path), metadata=cal.meta())
    with safe_open(str(path), framework="np") as fh:
        meta = fh.metadata()
    back = CalibrationSet.from_tensors(load_file(str(path)), meta)
    assert back is not None and back.recordings == cal.recordings and back.dt_s == cal.dt_s
    for k in ("speed0_mps", "history_s", "mode_spread_m"):
        np.testing.assert_allclose(getattr(back, k), getattr(cal, k), rtol=1e-6, atol=1e-5, equal_nan=True)
    for k in ("e_a", "e_omega", "a_pred", "a_true"):  # float16 on disk
        np.testing.assert_allclose(getattr(back, k), getattr(cal, k), rtol=2e-3, atol=2e-3, equal_nan=True)
    np.testing.assert_array_equal(back.used_map, cal.used_map)
    np.testing.assert_array_equal(back.recording, cal.recording)
    assert CalibrationSet.from_tensors({}, {}) is None
    # concat merges recordings by name and remaps the indices
    other = _calib(10, 3)
    other = CalibrationSet(**{**other.__dict__, "recordings": ("simD/x",)})
    both = CalibrationSet.concat([cal, other])
    assert both.recordings == ("simC/vehicle_tracks_001", "simD/x") and len(both) == 50
    assert (both.recording[40:] == 1).all() and (both.recording[:40] == 0).all()
    with pytest.raises(ValueError):
        CalibrationSet(**{**cal.__dict__, "speed0_mps": cal.speed0_mps[:3]})


def test_short_history_gets_a_real_prediction():
    """A track seen for 0.3 s: the history grid is NaN before its first sample; the model still gives a
    forward path at about its speed (the bound is the margins' decision, not this test's)."""
    from nabrt.services.predictor.features import history_from_states
    from nabrt.services.predictor.logic import Predictor

    pred = Predictor.load(None, load_config())
    t = np.array([700.0, 800.0, 900.0, 1000.0])
    x = 8.0 * (t - 1000.0) / 1000.0
    h = history_from_states(
        t, x, np.zeros(4), np.zeros(4), np.full(4, 8.0), t_now_ms=1000, history_s=1.0, dt_s=0.1
    )
    assert h.n_valid == 4
    inp = encode_windows(synthetic_windows(1, "r/x"), None)  # a full one alongside, batch of two
    out = pred.predict([h, synthetic_windows(1, "r/x").histories[0]])
    o = out[0]
    assert np.isfinite(o.path_xy).all()
    assert 12.0 < o.path_xy[20, 0] < 20.0 and abs(o.path_xy[20, 1]) < 2.0  # 2 s at ~8 m/s
    groups = window_groups(inp)
    assert groups["moving"].all()


def test_calibration_covers_stopped_new_and_off_map_cars_but_not_reversing():
    from nabrt.common.logs import load_log
    from nabrt.common.maps import load_map_for_log
    from nabrt.services.predictor.dataset import windows_from_log
    from nabrt.services.predictor.model import ModelSpec, TrajectoryNet

    from predictor_helpers import K733

    p = load_config().predictor
    lg = load_log(K733)
    w = windows_from_log(lg, p.history_s, p.horizon_s, p.dt_s, stride=5, min_history_s=0.2)
    maps = {lg.name: load_map_for_log(K733)}
    inputs = encode_windows(w, maps)
    from nabrt.services.predictor.train import zero_predictor

    net = TrajectoryNet(ModelSpec(hidden=16, lane_hidden=8)).eval()
    cal = collect_calibration(zero_predictor(net, load_config(), "test"), w, maps, inputs=inputs)
    assert (cal.speed0_mps < 0.5).sum() > 20  # stopped cars: start-up is calibrated
    assert ((cal.history_s < 1.0) & (cal.history_s >= 0.2 - 1e-9)).sum() > 20  # new tracks
    assert cal.used_map.any() and (~cal.used_map).any()  # on and off the map
    assert set(np.round(cal.history_s, 1)) <= {round(0.1 * k, 1) for k in range(2, 11)}
    excluded = sum(any(x in r for x in ("reversing", "implausible")) for r in inputs.reasons)
    assert len(cal) == len(w) - excluded
    # heading-rate errors only where the true speed is at least 1 m/s
    slow = (
        w.true_speed[
            [
                i
                for i, r in enumerate(inputs.reasons)
                if not any(x in r for x in ("reversing", "implausible"))
            ],
            1:,
        ]
        < 1.0
    )
    assert np.isnan(cal.e_omega[slow]).all() and np.isfinite(cal.e_omega[~slow]).all()
