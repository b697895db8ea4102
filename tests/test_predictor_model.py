"""The trajectory model: shapes, determinism, the shipped weights, a training smoke run."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from nabrt.common.config import load_config
from nabrt.services.predictor.features import HIST_FEATURES, LANE_POINTS, N_LANES, encode_histories
from nabrt.services.predictor.logic import DEFAULT_WEIGHTS, Predictor, WeightsError
from nabrt.services.predictor.model import ModelSpec, TrajectoryNet

from predictor_helpers import K729_003, straight_history


def _batch(n: int, spec: ModelSpec):
    g = torch.Generator().manual_seed(1)
    hist = torch.randn(n, spec.history_steps, HIST_FEATURES, generator=g)
    lanes = torch.randn(n, N_LANES, LANE_POINTS, 2, generator=g)
    valid = (torch.rand(n, N_LANES, generator=g) > 0.5).float()
    flag = (valid.sum(1) > 0).float()
    return hist, lanes, valid, flag


def test_shapes_and_modes():
    spec = ModelSpec(n_modes=4)
    net = TrajectoryNet(spec).eval()
    modes, logits = net(*_batch(7, spec))
    assert modes.shape == (7, 4, spec.horizon_steps, 2)
    assert logits.shape == (7, 4)


def test_same_seed_same_net_and_outputs():
    spec = ModelSpec()
    torch.manual_seed(3)
    a = TrajectoryNet(spec).eval()
    torch.manual_seed(3)
    b = TrajectoryNet(spec).eval()
    x = _batch(5, spec)
    with torch.no_grad():
        np.testing.assert_array_equal(a(*x)[0].numpy(), b(*x)[0].numpy())
        # batching does not change a row's result (rows are independent)
        np.testing.assert_allclose(a(*x)[0][2:3].numpy(), a(*(t[2:3] for t in x))[0].numpy(), atol=1e-5)


def test_map_features_change_the_output():
    spec = ModelSpec()
    torch.manual_seed(0)
    net = TrajectoryNet(spec).eval()
    hist, lanes, valid, flag = _batch(3, spec)
    with torch.no_grad():
        with_map = net(hist, lanes, torch.ones_like(valid), torch.ones_like(flag))[0]
        without = net(hist, torch.zeros_like(lanes), torch.zeros_like(valid), torch.zeros_like(flag))[0]
    assert not torch.allclose(with_map, without)


def test_shipped_weights_load_with_card_and_margins():
    cfg = load_config()
    pred = Predictor.load(None, cfg)
    card = json.loads(DEFAULT_WEIGHTS.with_suffix(".json").read_text())
    assert pred.model_version == card["model_version"]
    assert card["split"]["unit"] == "recording"
    assert set(card["metrics"]["train"]) >= {
        "model",
        "constant_velocity",
        "constant_turn_rate",
        "bound_coverage",
    }
    # the held-out (leave-recordings-out) table, one row per recording, k733 and the simulated set included
    table = card["loro"]["per_recording"]
    assert "k733_2018-05-02/vehicle_tracks_000" in table
    assert any(r.startswith("sumo_") for r in table)
    assert card["calibration"]["cross_fitted"] is True
    assert pred.calibration is not None and len(pred.calibration) == card["calibration"]["windows"]
    m = pred.margins
    assert m.percentile == cfg.predictor.margin_percentile
    assert m.a_lo_margin_mps2 > 0 and m.a_hi_margin_mps2 > 0 and m.omega_margin_radps > 0
    # a straight, steady car: path ahead along its heading, a bound from the model (not degraded)
    out = pred.predict([straight_history(v_mps=8.0)])[0]
    assert out.degraded == ""
    assert out.path_xy.shape == (pred.horizon_steps + 1, 2)
    assert out.path_xy[-1, 0] > 15.0 and abs(out.path_xy[-1, 1]) < 3.0
    lo, hi = out.a_bound_mps2
    assert cfg.limits.a_h_mps2[0] <= lo < hi <= cfg.limits.a_h_mps2[1]
    assert (lo, hi) != tuple(cfg.limits.a_h_mps2)


def test_weights_mismatch_is_a_clear_error(tmp_path):
    cfg = load_config(overrides={"predictor.horizon_s": 2.0})
    with pytest.raises(WeightsError, match="horizon"):
        Predictor.load(None, cfg)
    bad = tmp_path / "bad.safetensors"
    bad.write_bytes(b"not a safetensors file")
    with pytest.raises(WeightsError):
        Predictor.load(bad, load_config())
    with pytest.raises(WeightsError, match="not found"):
        Predictor.load(tmp_path / "missing.safetensors", load_config())


def test_training_smoke_is_reproducible(tmp_path):
    from nabrt.services.predictor.train import TrainSettings, train

    cfg = load_config()
    s = TrainSettings(epochs=2, batch=64, hidden=32, lane_hidden=16, threads=1, max_windows=300)
    logs = [K729_003]
    kw = {"settings": s, "progress": False, "use_map": False, "loro": False}
    c1 = train(cfg, logs=logs, out=tmp_path / "a.safetensors", **kw)
    c2 = train(cfg, logs=logs, out=tmp_path / "b.safetensors", **kw)
    assert c1["model_version"] == c2["model_version"]
    assert c1["loss_per_epoch"] == c2["loss_per_epoch"]
    assert c1["data"]["windows"]["train"] > 0 and "in-sample" in c1["margins_from"]
    pred = Predictor.load(tmp_path / "a.safetensors", cfg)
    assert pred.model_version == c1["model_version"]
    assert pred.calibration is not None and len(pred.calibration) > 0
    with pytest.raises(ValueError, match="at least two recordings"):
        train(cfg, logs=logs, out=tmp_path / "c.safetensors", settings=s, progress=False, use_map=False)
    assert json.loads((tmp_path / "a.json").read_text())["margins"] == c1["margins"]
    assert len(pred.predict([straight_history()])) == 1


def test_encode_shapes():
    inp = encode_histories([straight_history(), straight_history(v_mps=3.0)])
    assert inp.hist.shape == (2, 11, HIST_FEATURES)
    assert inp.lanes.shape == (2, N_LANES, LANE_POINTS, 2)
    # agent frame: the current position is the origin, the past lies behind (negative x)
    np.testing.assert_allclose(inp.hist[:, -1, :2], 0.0, atol=1e-6)
    assert np.all(inp.hist[:, 0, 0] < 0)


def test_zero_output_is_constant_velocity_and_paths_are_drivable():
    """The kinematic output: no profile means constant velocity along the current heading; any profile
    integrates to a path whose speed never goes negative (no backwards steps)."""
    spec = ModelSpec(hidden=16, lane_hidden=8)
    net = TrajectoryNet(spec).eval()
    with torch.no_grad():
        net.profile_head.weight.zero_()
        net.profile_head.bias.zero_()
    inp = encode_histories([straight_history(v_mps=7.0), straight_history(v_mps=2.0)])
    with torch.no_grad():
        modes, _ = net(*(torch.from_numpy(a) for a in (inp.hist, inp.lanes, inp.lane_valid, inp.map_flag)))
    t = np.arange(1, spec.horizon_steps + 1) * spec.dt_s
    np.testing.assert_allclose(
        modes[0, :, :, 0].numpy(), np.broadcast_to(7.0 * t, (spec.n_modes, t.size)), atol=1e-3
    )
    np.testing.assert_allclose(modes[..., 1].numpy(), 0.0, atol=1e-6)
    n = 6
    with torch.no_grad():
        accel = torch.full((n, 2, spec.horizon_steps), -6.0)  # harder braking than the speed allows
        omega = torch.full((n, 2, spec.horizon_steps), 0.4)
        xy = net.integrate(torch.linspace(0.0, 10.0, n), accel, omega)
    step = torch.linalg.norm(torch.diff(xy, dim=2), dim=-1)
    assert torch.isfinite(xy).all() and (step >= 0).all()
    assert float(xy[0].abs().max()) == 0.0  # a stopped car that brakes stays put


def test_batched_lane_candidates_equal_one_agent_at_a_time():
    from nabrt.common.logs import load_log
    from nabrt.services.predictor.lanes import candidate_lanes, candidate_lanes_batch

    from predictor_helpers import k729_map

    lane_map = k729_map()
    lg = load_log(K729_003)
    xs, ys, ps = [], [], []
    for tr in lg.vehicles():
        xs += list(tr.x[::15])
        ys += list(tr.y[::15])
        ps += list(tr.psi[::15])
    x, y, p = np.array(xs), np.array(ys), np.array(ps)
    x[0] = np.nan  # a non-finite agent has no lanes, like one at a time
    pts, ok = candidate_lanes_batch(lane_map, x, y, p)
    assert ok.sum() > 0.5 * len(x)
    for i in range(len(x)):
        a, b = candidate_lanes(lane_map, x[i], y[i], p[i])
        np.testing.assert_array_equal(pts[i], a)
        np.testing.assert_array_equal(ok[i], b)


def _same_out(a, b) -> None:
    """Two PredictionOuts bit for bit (arrays) and field for field."""
    for f in ("times_s", "path_xy", "speed_mps", "mode_probs", "modes_xy"):
        np.testing.assert_array_equal(getattr(a, f), getattr(b, f), err_msg=f)
    for f in ("track_id", "t_now_ms", "a_bound_mps2", "omega_bound_radps", "margin_version", "used_map"):
        assert getattr(a, f) == getattr(b, f), f
    assert a.degraded == b.degraded and a.heading_rad == b.heading_rad


def test_a_rows_prediction_does_not_depend_on_its_batch():
    """Bit-identical whatever else is in the batch (alone, with 3 others, with 80): the fleet
    pipeline and the services batch agents differently, and must predict them identically."""
    pred = Predictor.load()
    g = np.random.default_rng(5)
    hs = [
        straight_history(float(g.uniform(0, 14)), float(g.uniform(-np.pi, np.pi)), x0=float(i), y0=-float(i))
        for i in range(80)
    ]
    big = pred.predict(hs)
    for i in (0, 7, 41, 79):
        _same_out(pred.predict([hs[i]])[0], big[i])
        _same_out(pred.predict(hs[max(0, i - 3) : i + 1])[-1], big[i])


def test_step_many_equals_step_in_order_on_real_frames():
    """``PredictionStage.step_many`` over frames of two logs (one with its lane map, the same track
    ids in both) and consecutive frames of one log returns what ``step`` returns frame by frame."""
    from nabrt.common.logs import load_log
    from nabrt.common.maps import load_map_for_log
    from nabrt.services.predictor.logic import PredictionStage
    from nabrt.services.replay.logic import frames_of

    from services_helpers import LOG_001, LOG_007

    logs = [load_log(LOG_007), load_log(LOG_001)]
    frames = [frames_of(lg, "r", t_range_ms=(0, 8000)) for lg in logs]
    maps = {frames[0][0].log: load_map_for_log(LOG_007)}
    pred = Predictor.load()
    one, many = PredictionStage(pred, maps, run="r"), PredictionStage(pred, maps, run="r")
    items = []
    for i in range(min(len(f) for f in frames)):
        for fr in frames:
            items.append((fr[i], [a.track_id for a in fr[i].agents][::2]))
    want = [one.step(f, t) for f, t in items]
    got = []
    for lo in range(0, len(items), 6):  # 3 consecutive frames of each log per call
        got.extend(many.step_many(items[lo : lo + 6]))
    assert sum(len(w) for w in want) > 100 and any(p.used_map for w in want for p in w.values())
    assert [sorted(w) for w in want] == [sorted(g) for g in got]
    for w, g in zip(want, got):
        for t in w:
            a, b = w[t], g[t]
            for f in ("path_xy", "speed_mps", "times_s"):
                np.testing.assert_array_equal(getattr(a, f), getattr(b, f))
            for f in ("a_bound_mps2", "omega_bound_radps", "degraded", "margin_version", "seq", "log"):
                assert getattr(a, f) == getattr(b, f)
    assert one.counts == many.counts
    assert many.step_many([]) == []


def test_compiled_monotone_steps_equal_the_numpy_reference():
    """``monotone_paths``' compiled step rule gives the numpy definition's bits on random paths
    (jittery, stationary stretches, turning back, any heading)."""
    from nabrt.services.predictor import logic

    g = np.random.default_rng(0)
    for trial in range(200):
        n = int(g.integers(1, 30))
        p = np.cumsum(g.normal(0, 1, (n, 31, 2)) * g.choice([0.001, 0.01, 0.3, 2.0]), axis=1)
        if trial % 3 == 0:
            p[:, 5:9] = p[:, 5:6]
        psi = g.uniform(-4, 4, n)
        d = np.stack([np.cos(psi), np.sin(psi)], -1)
        np.testing.assert_array_equal(
            logic._monotone_steps(np.ascontiguousarray(p), d, 0.02),
            logic._monotone_steps_reference(p, d, 0.02),
        )
