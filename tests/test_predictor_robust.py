"""Bad or unusual histories: always a prediction, the full bound and a reason — never a crash."""

from __future__ import annotations

import math

import numpy as np
import pytest

from nabrt.common.config import load_config
from nabrt.services.predictor.features import history_from_states
from nabrt.services.predictor.logic import Predictor, monotone_path, reference_path

from predictor_helpers import K729_003, k729_map, straight_history

CFG = load_config()
FULL_A = tuple(CFG.limits.a_h_mps2)
FULL_OM = (-CFG.limits.omega_h_max_radps, CFG.limits.omega_h_max_radps)


@pytest.fixture(scope="module")
def pred():
    return Predictor.load(None, CFG)


def _t(n=11):
    return 1000.0 - 100.0 * np.arange(n - 1, -1, -1)


def _assert_full(out, word):
    assert word in out.degraded, out.degraded
    assert out.a_bound_mps2 == FULL_A
    assert out.omega_bound_radps == pytest.approx(FULL_OM)
    assert np.isfinite(out.path_xy).all() and np.isfinite(out.speed_mps).all()
    assert np.all(out.speed_mps >= 0)


def _cases():
    t = _t()
    x = np.arange(11) * 0.8
    y = np.zeros(11)
    psi = np.zeros(11)
    v = np.full(11, 8.0)
    nan_x = x.copy()
    nan_x[4] = np.nan
    return {
        # 0.1 s: too short for any calibrated new-track bound (0.2 s and more get one, not the full)
        "short": (history_from_states(t[-2:], x[-2:], y[-2:], psi[-2:], v[-2:]), "short history"),
        "nan": (history_from_states(t, nan_x, y, psi, v), "non-finite"),
        "nan_current": (history_from_states(t, x, y, psi, np.r_[v[:-1], np.inf]), "current state"),
        "stationary": (
            history_from_states(t, np.zeros(11) + 0.01 * np.sin(np.arange(11)), y, psi, np.full(11, 0.05)),
            "stationary",
        ),
        "reversing": (history_from_states(t, -np.arange(11) * 0.3, y, psi, np.full(11, 3.0)), "reversing"),
        "empty": (history_from_states([], [], [], [], []), "no"),
        "mismatched": (history_from_states(t, x[:5], y, psi, v), "different lengths"),
        "garbage": (history_from_states(t, ["a"] * 11, y, psi, v), "not numbers"),
        "backwards": (history_from_states(t[::-1], x[::-1], y, psi, v), "not increasing"),
        "pedestrian": (straight_history(v_mps=1.5, agent_type="pedestrian"), "not a car"),
        "huge_position": (history_from_states(t, x * 1e300, y, psi, v), "implausible position"),
        "huge_speed": (history_from_states(t, x, y, psi, np.full(11, 1e30)), "implausible speed"),
        "teleport": (history_from_states(t, np.r_[x[:5], 500.0 + x[5:]], y, psi, v), "implausible jump"),
    }


@pytest.mark.parametrize("name", sorted(_cases()))
def test_bad_history_gives_full_bound_and_reason(pred, name):
    import warnings

    h, word = _cases()[name]
    with warnings.catch_warnings():
        warnings.simplefilter("error", RuntimeWarning)  # no overflow or invalid-value on the way either
        out = pred.predict([h])[0]
    _assert_full(out, word)


def test_bad_rows_do_not_poison_good_ones(pred):
    good = straight_history(v_mps=8.0)
    bad = [c[0] for c in _cases().values()]
    alone = pred.predict([good])[0]
    mixed = pred.predict(bad + [good] + bad)
    assert len(mixed) == 2 * len(bad) + 1
    m = mixed[len(bad)]
    assert m.degraded == ""
    assert m.a_bound_mps2 == pytest.approx(alone.a_bound_mps2, abs=1e-5)
    np.testing.assert_allclose(m.path_xy, alone.path_xy, atol=1e-4)


def test_off_map_agent_is_degraded_on_map_is_not(pred):
    from nabrt.common.logs import load_log

    lane_map = k729_map()
    lg = load_log(K729_003)
    tr = max(lg.vehicles(), key=len)
    moving = np.nonzero(tr.v > 5.0)[0]
    i = int(moving[len(moving) // 2])
    on = pred.history(tr, int(tr.t_ms[i]))
    assert lane_map.lanes_near(float(tr.x[i]), float(tr.y[i]), float(tr.psi[i]), 6.0)
    off = straight_history(v_mps=8.0, x0=float(tr.x[i]) + 500.0, y0=float(tr.y[i]) + 500.0, track_id=2)
    outs = pred.predict([on, off], lane_map)
    assert outs[0].used_map and outs[0].degraded == ""
    assert not outs[1].used_map
    _assert_full(outs[1], "off map")
    # without a map the same agents are predicted without map features and nothing is off map
    plain = pred.predict([on, off])
    assert not plain[0].used_map and not plain[1].used_map
    assert plain[1].degraded == ""


def test_paths_are_valid_frenet_references(pred):
    from nabrt.common.frenet import FrenetPath

    for h, _ in _cases().values():
        out = pred.predict([h])[0]
        FrenetPath(out.path_xy)  # raises on a degenerate path
    p = monotone_path(np.zeros((31, 2)), math.pi / 2)
    assert p[-1, 1] > 0.5 and abs(p[-1, 0]) < 1e-9
    ref = reference_path(np.zeros((31, 2)), np.zeros(31), 3.0, 3.0)
    assert np.hypot(*(ref[-1] - ref[0])) >= 5.0


def test_history_resampling_on_the_grid():
    t = np.array([0, 100, 200, 300, 500, 600, 700, 800, 900, 1000], float)  # 400 ms missing
    h = history_from_states(t, t / 100, t * 0, t * 0, t * 0 + 1)
    assert h.n_valid == 10 and math.isnan(h.x[4])
    # a sample within dt/4 of the grid time counts, one further away does not
    h2 = history_from_states(t + 20, t / 100, t * 0, t * 0, t * 0 + 1, t_now_ms=1000)
    assert h2.n_valid == 10
    h3 = history_from_states(t + 40, t / 100, t * 0, t * 0, t * 0 + 1, t_now_ms=1000)
    assert h3.n_valid == 0


def test_prediction_uses_positions_not_the_logs_smoothed_state(pred):
    """The log's v and psi may be smoothed with later samples (a centred window): a moving car's
    prediction must depend only on its past positions, not on them."""
    h = straight_history(v_mps=8.0, psi=0.3)
    other = history_from_states(np.arange(11) * 100.0, h.x, h.y, h.psi + 0.2, h.v * 0.7)
    a, b = pred.predict([h])[0], pred.predict([other])[0]
    np.testing.assert_allclose(a.path_xy, b.path_xy, atol=1e-6)
    assert a.a_bound_mps2 == pytest.approx(b.a_bound_mps2)
    # and the heading it infers is the direction of motion
    assert a.heading_rad == pytest.approx(0.3, abs=1e-6)


def test_buffer_histories_of_many_tracks_equal_one_at_a_time():
    """``TrackBuffer.histories`` (one compiled resampling pass) gives, field for field and bit for
    bit, the ``history`` of each track: jittered sample times, gaps, NaN values, rejected
    backwards samples, a track with one sample, an unknown track, grid times before and after."""
    from nabrt.services.predictor.logic import TrackBuffer

    g = np.random.default_rng(3)
    buf = TrackBuffer(keep_s=2.0)
    for k in range(40):
        t_ms = 1000 + 100 * k + int(g.integers(-30, 31))
        for tr in range(12):
            if g.random() < 0.15:  # a gap
                continue
            x = float(g.normal(0, 50)) if g.random() > 0.05 else float("nan")
            buf.add(
                "L", tr, t_ms, x, float(g.normal(0, 50)), float(g.uniform(-7, 7)), float(g.uniform(0, 15))
            )
        buf.add("L", 99, 1000 + 100 * k - 500, 1.0, 2.0, 0.1, 3.0)  # a track half a second behind
        if k % 7 == 3:
            buf.add("L", 5, t_ms - 150, 1.0, 2.0, 0.1, 3.0)  # backwards in time: rejected
    buf.add("L", 50, 4800, 1.0, 2.0, 0.3, 4.0)  # one sample
    assert buf.rejected > 0
    tracks = [*range(12), 50, 77, 99]
    for t_now in (4000, 4800, 4815, 4990, 5200, 1000):
        many = buf.histories("L", tracks, t_now, 1.0, 0.1)
        for tr, h in zip(tracks, many):
            one = buf.history("L", tr, t_now, 1.0, 0.1)
            for f in ("x", "y", "psi", "v"):
                np.testing.assert_array_equal(getattr(h, f), getattr(one, f), err_msg=f"{tr} {f}")
            assert (h.t_now_ms, h.dt_s, h.track_id, h.agent_type, h.note) == (
                one.t_now_ms,
                one.dt_s,
                one.track_id,
                one.agent_type,
                one.note,
            )
