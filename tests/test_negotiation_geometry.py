"""The compiled per-car geometry of the negotiation kernel path (issue 15): positions along a path
and unit headings, bit for bit numpy's (``Polyline.positions_complex``, ``rewards.path_headings``)."""

from __future__ import annotations

import numpy as np
import pytest

from nabrt.services.negotiation import kernel as nego_kernel
from nabrt.services.negotiation import rewards
from nabrt.services.negotiation.game import Polyline

pytestmark = pytest.mark.skipif(not nego_kernel.available(), reason="numba is not importable")


def _bits(a: np.ndarray) -> np.ndarray:
    return np.ascontiguousarray(a).view(np.int64)


def _case(rng: np.random.Generator) -> tuple[Polyline, np.ndarray, float]:
    n_v = int(rng.integers(2, 60))
    xy = np.cumsum(rng.normal(size=(n_v, 2)) * rng.uniform(0.05, 5.0), axis=0)
    if rng.uniform() < 0.3:  # a path with a repeated point and a straight run (zero-length chords)
        xy = np.concatenate([xy[:3], xy[2:3], xy[3:]])
    path = Polyline.from_xy(xy)
    n1, cars, k = int(rng.integers(2, 25)), 3, int(rng.integers(1, 260))
    s = np.cumsum(rng.uniform(0.0, 3.0, size=(n1, cars, k)), axis=0)
    s[:, 1, : k // 4] = path.s[rng.integers(0, len(path.s), size=k // 4)] - 1.5  # vertices (s0 = 1.5)
    s[:, 1, k // 4 : k // 3] = 0.0  # standing still
    s0 = 1.5 if rng.uniform() < 0.5 else float(rng.uniform(-20.0, path.length_m + 20.0))
    return path, s, s0


def test_positions_along_a_path_are_np_interp_bit_for_bit() -> None:
    rng = np.random.default_rng(11)
    for trial in range(60):
        path, s, s0 = _case(rng)
        n1, _, k = s.shape
        if s0 != 1.5:
            s[:, 1] = np.cumsum(rng.uniform(0.0, 3.0, size=(n1, k)), axis=0)
        ox = np.full((2, n1, k + 1), np.nan)
        oy = np.full((2, n1, k + 1), np.nan)
        s_abs = np.empty((n1, k))
        nego_kernel.place(s, 1, s0, path, ox, oy, 1, s_abs)
        want_s = s[:, 1] + s0
        want = path.positions_complex(want_s)
        assert np.array_equal(_bits(s_abs), _bits(want_s)), trial
        assert np.array_equal(_bits(ox[1, :, :k]), _bits(want.real)), trial
        assert np.array_equal(_bits(oy[1, :, :k]), _bits(want.imag)), trial
        assert np.isnan(ox[0]).all() and np.isnan(ox[1, :, k]).all()  # nothing else written


def test_headings_along_a_path_are_path_headings_bit_for_bit() -> None:
    assert nego_kernel.headings_exact()  # numpy's complex absolute and division as probed here
    rng = np.random.default_rng(12)
    for trial in range(60):
        path, s, s0 = _case(rng)
        s_abs = s[:, 1] + s0
        n1, k = s_abs.shape
        rows = rng.uniform(size=n1) < 0.6
        out = np.full((2, n1, k + 2), np.nan + 0j)
        nego_kernel.headings(s_abs, rows, path, out, 1, col0=1)
        want = rewards.path_headings(path, s_abs)
        got = out[1, :, 1 : k + 1]
        assert np.array_equal(_bits(got[rows]), _bits(want[rows])), trial
        assert (got[~rows] == 1.0).all()
        assert np.isnan(out[1, :, 0]).all() and np.isnan(out[1, :, k + 1]).all() and np.isnan(out[0]).all()
        for dt in (np.float64, np.float32):  # the split form the stage uses, cast to its dtype
            ux, uy = np.full((2, n1, k + 1), np.nan, dt), np.full((2, n1, k + 1), np.nan, dt)
            nego_kernel.headings(s_abs, rows, path, (ux, uy), 1, col0=1)
            w = np.where(rows[:, None], want, 1.0 + 0j)
            assert np.array_equal(ux[1, :, 1:], w.real.astype(dt)) and np.array_equal(
                uy[1, :, 1:], w.imag.astype(dt)
            )
            assert np.isnan(ux[1, :, 0]).all() and np.isnan(ux[0]).all()
    # a chord of one point (all of it on a stopped plan's standing path) is +x
    stand = Polyline(np.array([[3.0, 4.0], [3.0 + np.cos(0.3), 4.0 + np.sin(0.3)]]), np.array([0.0, 1.0]))
    s_abs = np.zeros((5, 1))
    out = np.empty((1, 5, 1), np.complex128)
    nego_kernel.headings(s_abs, np.ones(5, bool), stand, out, 0)
    assert np.array_equal(_bits(out[0]), _bits(rewards.path_headings(stand, s_abs)))


def test_conflict_pair_is_the_numpy_conflict_point_and_arrivals() -> None:
    """kernel.conflict_pair against NegotiationModel._conflict_times_of on crossing, touching,
    parallel and distant paths, standing and moving sets: the same flag and times, bit for bit."""
    from nabrt.common.config import load_config
    from nabrt.services.negotiation.game import speed_profiles_tm
    from nabrt.services.negotiation.logic import NegotiationModel

    model = NegotiationModel(load_config(env={}))
    w = model.weights
    rng = np.random.default_rng(13)
    seen = {0: 0, 1: 0, 2: 0}
    for trial in range(300):
        sides = []
        for _car in range(2):
            n_v = int(rng.integers(2, 30))
            ang = rng.uniform(0.0, 2 * np.pi)  # towards the origin, mostly: the paths meet there
            start = -rng.uniform(2.0, 20.0) * np.array([np.cos(ang), np.sin(ang)]) + rng.normal(0.0, 3.0, 2)
            steps = np.stack(
                [
                    np.cos(ang + np.cumsum(rng.normal(0.0, 0.1, n_v))),
                    np.sin(ang + np.cumsum(rng.normal(0.0, 0.1, n_v))),
                ],
                1,
            )
            path = Polyline.from_xy(start + np.cumsum(steps * rng.uniform(0.5, 3.0), axis=0))
            k = int(rng.integers(1, 40))
            v0 = float(rng.choice([0.0, 0.05, rng.uniform(0.0, 12.0)]))
            acc = rng.uniform(-5.0, 3.0, size=(model.n_steps + 1, k))
            v, s, _ = speed_profiles_tm(np.full(k, v0), acc, model.dt_s, model.v_max)
            sides.append(model._conflict_side(path, s + float(rng.uniform(0.0, 5.0)), v))
        want = model._conflict_times_of(sides[0], sides[1])
        t_h, t_r = np.full(sides[0][0].shape[1], -7.0), np.full(sides[1][0].shape[1], -7.0)
        flag = nego_kernel.conflict_pair(sides[0], sides[1], w.conflict_eps_m, model.dt_s, 0.1, 1e3, t_h, t_r)
        seen[flag] += 1
        if want is None:
            assert flag == nego_kernel.NO_CONFLICT and (t_h == -7.0).all() and (t_r == -7.0).all(), trial
            continue
        assert flag == (nego_kernel.HUMAN_FIRST if want[2] else nego_kernel.ROBOT_FIRST), trial
        assert np.array_equal(_bits(t_h), _bits(want[0])) and np.array_equal(_bits(t_r), _bits(want[1])), (
            trial
        )
    assert min(seen.values()) >= 5, seen  # every outcome exercised


def test_rollouts_with_own_features_are_the_numpy_ones() -> None:
    """kernel.speed_profiles_own = kernel.speed_profiles + rewards.own_features_tm, bit for bit,
    from speeds at rest, slow, near and above v_max (clipped), with bounds braking to a stop."""
    from nabrt.services.negotiation.rewards import own_features_tm

    rng = np.random.default_rng(14)
    for n1 in (2, 3, 21):
        unit = rng.uniform(size=(n1, 50))
        for _trial in range(10):
            v0 = rng.choice([0.0, 0.05, 3.0, 17.9, 25.0], 6) * rng.uniform(0.5, 1.0, 6)
            lo, width = rng.uniform(-5.0, 0.0, 6), rng.uniform(0.0, 8.0, 6)
            v, s, a = nego_kernel.speed_profiles(v0, lo, width, unit, 0.1, 18.0)
            want = own_features_tm(v, s, a, 2.0, 0.1)
            v2, s2, got = nego_kernel.speed_profiles_own(v0, lo, width, unit, 0.1, 18.0, 2.0)
            assert np.array_equal(_bits(v2), _bits(v)) and np.array_equal(_bits(s2), _bits(s))
            assert np.array_equal(_bits(got), _bits(want)), n1


def _ref(monkeypatch: pytest.MonkeyPatch, fn, *args, **kw):  # the numpy path of game.py
    from nabrt.services.negotiation import game

    with monkeypatch.context() as m:
        m.setattr(game, "_COMPILED", False)
        return fn(*args, **kw)


def test_compiled_paths_and_plans_are_the_numpy_ones(monkeypatch: pytest.MonkeyPatch) -> None:
    """Polyline.from_xy (repeated points dropped), _extended, project_s and plan_rollout: the
    compiled numbers are game.py's numpy ones bit for bit, on recorded-like and odd inputs."""
    from nabrt.services.negotiation import game

    assert game._COMPILED
    rng = np.random.default_rng(15)
    n_planned = 0
    for trial in range(200):
        n = int(rng.integers(2, 40))
        xy = np.cumsum(rng.normal(size=(n, 2)) * rng.uniform(0.01, 3.0), axis=0) + rng.uniform(-1e3, 1e3, 2)
        if trial % 5 == 0:
            xy[n // 2] = xy[n // 2 - 1]  # a repeated point
        if trial % 7 == 0:
            xy[:] = xy[0]  # no length: the numpy path (and its errors) decide
        heading = float(rng.uniform(-3, 3))
        for kw in ({}, {"heading_rad": heading}):
            try:
                want = _ref(monkeypatch, game.Polyline.from_xy, xy, **kw)
            except game.PathError as exc:
                with pytest.raises(game.PathError, match=str(exc)[:20]):
                    game.Polyline.from_xy(xy, **kw)
                continue
            got = game.Polyline.from_xy(xy, **kw)
            assert np.array_equal(_bits(got.xy), _bits(want.xy)) and np.array_equal(
                _bits(got.s), _bits(want.s)
            )
            e_got, e_want = got._extended(), _ref(monkeypatch, game.Polyline(want.xy, want.s)._extended)
            assert np.array_equal(_bits(e_got[0]), _bits(e_want[0]))
            assert np.array_equal(e_got[1].view(np.int64), e_want[1].view(np.int64))
            for p in [xy[0], xy[-1], xy[n // 2] + rng.normal(size=2) * 2.0, rng.uniform(-1e3, 1e3, 2)]:
                assert got.project_s(p) == _ref(monkeypatch, want.project_s, p)
        # a plan over these points: times with gaps, speeds at rest to above v_max
        t = np.cumsum(rng.uniform(0.02, 0.3, n)) - float(rng.choice([0.0, 0.1, 0.5]))
        sp = rng.uniform(0.0, 20.0, n) * (rng.uniform() < 0.8)
        args = (t, xy, sp, 20, 0.1, 18.0)
        try:
            poly_w, ro_w = _ref(monkeypatch, game.plan_rollout, *args, heading_rad=heading)
        except game.PathError as exc:
            with pytest.raises(game.PathError, match=str(exc)[:20]):
                game.plan_rollout(*args, heading_rad=heading)
            continue
        poly_g, ro_g = game.plan_rollout(*args, heading_rad=heading)
        n_planned += 1
        assert np.array_equal(_bits(poly_g.xy), _bits(poly_w.xy)) and np.array_equal(
            _bits(poly_g.s), _bits(poly_w.s)
        )
        for f in ("v", "a", "s", "xy"):
            assert np.array_equal(_bits(getattr(ro_g, f)), _bits(getattr(ro_w, f))), (trial, f)
    assert n_planned > 100


def test_conflict_samples_are_rewards_conflict_samples() -> None:
    """kernel.conflict_samples = rewards.conflict_samples at rewards.conflict_reach (clipped at 0 and
    120 m) and rewards.samples_box, bit for bit, from standing, slow and fast sets."""
    rng = np.random.default_rng(16)
    for trial in range(300):
        n_v = int(rng.integers(2, 40))
        path = Polyline.from_xy(np.cumsum(rng.normal(size=(n_v, 2)) * rng.uniform(0.1, 3.0), axis=0))
        k = int(rng.integers(1, 50))
        s = np.cumsum(rng.uniform(0.0, rng.choice([0.0, 0.01, 1.0, 10.0]), size=(21, k)), axis=0)
        s += rng.uniform(-5.0, 50.0) - s[0, 0]
        v = rng.uniform(0.0, 20.0, size=(21, k)) * (rng.uniform() < 0.8)
        reach = rewards.conflict_reach(s, v, 2.0)
        ss, zs = rewards.conflict_samples(path, float(s[0, 0]), reach)
        got = nego_kernel.conflict_samples(s, v, path, 2.0, rewards._CONFLICT_STEP_M, rewards._MAX_REACH_M)
        assert np.array_equal(_bits(got[0]), _bits(ss)), trial
        assert np.array_equal(_bits(got[1]), _bits(zs.real)) and np.array_equal(_bits(got[2]), _bits(zs.imag))
        assert tuple(got[3].tolist()) == rewards.samples_box(zs)
