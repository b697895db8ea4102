"""Controller sets, rollouts along paths and the interaction kernel (services/negotiation)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from nabrt.common.config import load_config
from nabrt.services.negotiation.controllers import (
    N_CANONICAL,
    BoundError,
    clip_bound,
    controller_set,
    figure1_data,
    unit_coefficients,
)
from nabrt.services.negotiation.game import (
    PathError,
    Polyline,
    pair_interaction,
    plan_rollout,
    rollout,
    speed_profiles,
)
from nabrt.services.negotiation.rewards import RewardWeights, WeightsError, own_features


def test_unit_set_deterministic_and_in_range() -> None:
    a = unit_coefficients(200, 2.0, 0)
    b = unit_coefficients(200, 2.0, 0)
    c = unit_coefficients(200, 2.0, 1)
    assert a.shape == (200, 3)
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, c)
    cs = controller_set((0.0, 1.0), 200, 2.0, 0.1, 0)
    dense = cs.accel_at(np.linspace(0.0, 2.0, 2001))
    assert dense.min() >= -1e-9 and dense.max() <= 1.0 + 1e-9


@given(lo=st.floats(-6.0, 2.0), width=st.floats(0.0, 6.0))
@settings(max_examples=40, deadline=None)
def test_controllers_stay_in_bound_and_include_extremes(lo: float, width: float) -> None:
    hi = lo + width
    cs = controller_set((lo, hi), 50, 2.0, 0.1, 3)
    dense = cs.accel_at(np.linspace(0.0, 2.0, 401))
    assert dense.min() >= lo - 1e-9 and dense.max() <= hi + 1e-9
    # canonical 0 and 1 are the bound's constant extremes
    np.testing.assert_allclose(cs.profiles()[0], lo, atol=1e-12)
    np.testing.assert_allclose(cs.profiles()[1], hi, atol=1e-12)
    iv = cs.intervals()
    np.testing.assert_allclose(iv[:, 0], dense.min(axis=1), atol=1e-3 * max(width, 1e-3) + 1e-9)
    np.testing.assert_allclose(iv[:, 1], dense.max(axis=1), atol=1e-3 * max(width, 1e-3) + 1e-9)
    assert np.all(iv[:, 0] <= dense.min(axis=1) + 1e-12) and np.all(iv[:, 1] >= dense.max(axis=1) - 1e-12)


@given(lo=st.floats(-5.0, 0.5), width=st.floats(0.0, 6.0), v0=st.floats(0.0, 8.0))
@settings(max_examples=40, deadline=None)
def test_acting_intervals_hold_every_command_that_moves_the_car(lo: float, width: float, v0: float) -> None:
    """A fine simulation of the clipped speed: wherever the command acts (the car moves, or a positive
    command starts it), it lies in the acting interval; where the car stands, lo <= 0 (the BRT's speed
    box then keeps it standing); never wider than the whole range."""
    cs = controller_set((lo, lo + width), 60, 2.0, 0.1, 5)
    act, whole = cs.acting_intervals(v0), cs.intervals()
    dt = 1e-4
    tau = np.arange(0.0, 2.0 + dt / 2, dt)
    a = cs.accel_at(tau)  # (K, G)
    v = np.full(cs.n, v0)
    moved = np.zeros_like(a, dtype=bool)
    for i in range(tau.size):
        moved[:, i] = (v > 0.0) | (a[:, i] > 0.0)
        v = np.maximum(v + a[:, i] * dt, 0.0)
    tol = 1e-6
    for k in range(cs.n):
        ak = a[k, moved[k]]
        if ak.size:
            assert act[k, 0] <= ak.min() + tol and ak.max() <= act[k, 1] + tol, (
                k,
                act[k],
                ak.min(),
                ak.max(),
            )
        if not moved[k].all():
            assert act[k, 0] <= tol
    assert np.all(act[:, 1] <= whole[:, 1] + 1e-12) and np.all(
        act[:, 0] >= np.minimum(whole[:, 0], 0.0) - 1e-12
    )


def test_acting_interval_of_a_stop() -> None:
    """Braking to a stop under a command that eases off: only the braking part counts."""
    from nabrt.services.negotiation.controllers import ControllerSet

    T = 2.0
    # a(tau) = -3 + 1.5 tau (from -3 to 0 over T), from 1.5 m/s: stops at tau ~= 0.59 s, then stands
    cs = ControllerSet(np.array([[-3.0, 1.5, 0.0], [-3.0, 1.5, 0.0], [-3.0, 3.0, 0.0]]), T, 0.1, (-3.0, 3.0))
    act = cs.acting_intervals(1.5)
    t_stop = 2.0 - math.sqrt(4.0 - 2.0)  # 1.5 - 3 t + 0.75 t^2 = 0
    assert act[0, 0] == pytest.approx(-3.0)
    assert -3.0 + 1.5 * t_stop <= act[0, 1] <= -3.0 + 1.5 * (t_stop + 0.01)
    # the third starts again at tau = 1 s (command > 0 after the stop): the rest of the horizon counts
    assert act[2, 1] == pytest.approx(3.0) and act[2, 0] == pytest.approx(-3.0)
    # a car that never stops: the whole range
    np.testing.assert_allclose(cs.acting_intervals(20.0), cs.intervals())
    # a standing car under a braking command: that command, in the BRT's terms "stays standing"
    np.testing.assert_allclose(cs.acting_intervals(0.0)[0], [-3.0, -3.0])


def test_clip_bound_and_errors() -> None:
    assert clip_bound((-8.0, 1.0), (-5.0, 3.0)) == (-5.0, 1.0)
    for bad in [(1.0, 0.0), (math.nan, 1.0), (4.0, 6.0), "x", (1.0,)]:
        with pytest.raises(BoundError):
            clip_bound(bad, (-5.0, 3.0))


def test_figure1_data() -> None:
    cfg = load_config()
    d = figure1_data(cfg)
    a = np.asarray(d["accel_mps2"])
    assert a.shape == (200, 41) and d["bound_mps2"] == [-5.0, 3.0]
    assert a.min() >= -5.0 - 1e-6 and a.max() <= 3.0 + 1e-6
    assert len(set(map(tuple, np.round(a, 3)))) > 190  # distinct profiles
    assert N_CANONICAL < 200


def test_speed_profiles_match_naive_clip() -> None:
    rng = np.random.default_rng(0)
    acc = rng.uniform(-6, 4, size=(300, 21))
    v0 = rng.uniform(0, 18, size=300)
    v, s, a = speed_profiles(v0, acc, 0.1, 18.0)
    ref = np.empty_like(v)
    ref[:, 0] = v0
    for n in range(20):
        ref[:, n + 1] = np.clip(ref[:, n] + acc[:, n] * 0.1, 0.0, 18.0)
    np.testing.assert_allclose(v, ref, atol=1e-12)
    np.testing.assert_allclose(s[:, 1:], np.cumsum(0.5 * (ref[:, 1:] + ref[:, :-1]) * 0.1, axis=1))
    np.testing.assert_allclose(a, np.diff(ref, axis=1) / 0.1)


def test_polyline_arc_length_and_extension() -> None:
    # an L-shaped path: 10 m east then 10 m north, with a repeated vertex
    p = Polyline.from_xy(np.array([[0, 0], [10, 0], [10, 0], [10, 10]], float))
    assert p.length_m == pytest.approx(20.0)
    np.testing.assert_allclose(
        p.positions(np.array([5.0, 15.0, 25.0, -2.0])), [[5, 0], [10, 5], [10, 15], [-2, 0]]
    )
    assert p.project_s(np.array([10.5, 4.0])) == pytest.approx(14.0)
    with pytest.raises(PathError):
        Polyline.from_xy(np.array([[1.0, 1.0], [1.0, 1.0]]))
    q = Polyline.from_xy(np.array([[1.0, 1.0], [1.0, 1.0]]), heading_rad=math.pi / 2)
    np.testing.assert_allclose(q.positions(np.array([2.0])), [[1.0, 3.0]])
    with pytest.raises(PathError):
        Polyline.from_xy(np.array([[0.0, 0.0], [math.nan, 1.0]]))


def test_rollout_moves_along_path() -> None:
    p = Polyline.from_xy(np.array([[0, 0], [100, 0]], float))
    ro = rollout(p, 0.0, 10.0, np.array([[0.0] * 21, [-5.0] * 21]), 0.1, 18.0)
    np.testing.assert_allclose(ro.xy[0, -1], [20.0, 0.0])
    assert ro.v[1, -1] == 0.0 and ro.xy[1, -1, 0] == pytest.approx(10.0, abs=0.05)  # stops after 2 s


def test_plan_rollout_times_and_extension() -> None:
    t = np.linspace(0.0, 1.0, 11)  # a plan shorter than T continues at its end speed
    xy = np.stack([5.0 * t, np.zeros_like(t)], axis=1)
    poly, ro = plan_rollout(t, xy, np.full(11, 5.0), 20, 0.1, 18.0)
    np.testing.assert_allclose(ro.xy[0, :, 0], 5.0 * np.arange(21) * 0.1, atol=1e-9)
    for bad in [
        (t, xy[:5], np.full(11, 5.0)),
        (t[::-1], xy, np.full(11, 5.0)),
        (t, xy, np.full(11, math.nan)),
        (t[:1], xy[:1], np.ones(1)),
    ]:
        with pytest.raises(PathError):
            plan_rollout(*bad, 20, 0.1, 18.0)
    # a standing plan: never moves, its direction comes from the heading
    _, ro2 = plan_rollout(t, np.zeros((11, 2)), np.zeros(11), 20, 0.1, 18.0, heading_rad=1.0)
    np.testing.assert_allclose(ro2.xy[0], 0.0)


def test_pair_interaction_matches_brute_force() -> None:
    rng = np.random.default_rng(3)
    base = np.array([3000.0, -2000.0])  # map-frame offsets: float32 must still be exact enough
    xh = base + np.cumsum(rng.normal(0, 1.0, size=(40, 21, 2)), axis=1)
    xr = base + np.array([7.0, 0.0]) + np.cumsum(rng.normal(0, 1.0, size=(30, 21, 2)), axis=1)
    xh[:, 0] = xh[0, 0]
    xr[:, 0] = xr[0, 0]
    prox, coll = pair_interaction(xh, xr, 6.0, 3.0)
    d2 = ((xh[:, None, :, :] - xr[None, :, :, :]) ** 2).sum(-1)  # (K, M, N+1)
    ref_prox = np.maximum(0.0, 1.0 - d2 / 36.0).mean(-1)
    ref_coll = (d2.min(-1) <= 9.0).astype(float)
    np.testing.assert_allclose(prox, ref_prox, atol=1e-4)
    near = np.abs(np.sqrt(d2.min(-1)) - 3.0) < 1e-3  # float32 may flip exact ties only
    assert np.array_equal(coll[~near], ref_coll[~near])
    assert 0 < ref_coll.mean() < 1


def test_own_features_and_weights_card(tmp_path) -> None:
    p = Polyline.from_xy(np.array([[0, 0], [100, 0]], float))
    ro = rollout(p, 0.0, 10.0, np.array([[1.0] * 21]), 0.1, 18.0)
    f = own_features(ro, 2.0, 0.1)
    assert f[0, 0] == pytest.approx(11.0, abs=1e-9) and f[0, 1] == pytest.approx(1.0)
    assert f[0, 2] == pytest.approx(0.0, abs=1e-12)
    w = RewardWeights.defaults(2.0)
    back = RewardWeights.from_dict(w.to_dict())
    np.testing.assert_array_equal(back.human, w.human)
    assert back.beta == 2.0
    for bad in [
        {},
        {**w.to_dict(), "features": ["x"]},
        {**w.to_dict(), "beta": "nan?"},
        {**w.to_dict(), "human": {}},
        {**w.to_dict(), "beta": -1.0},
    ]:
        with pytest.raises(WeightsError):
            RewardWeights.from_dict(bad)
    (tmp_path / "bad.json").write_text("{not json")
    with pytest.raises(WeightsError):
        RewardWeights.load(tmp_path / "bad.json")


def test_pair_interaction_pruning_is_exact() -> None:
    """Sets that are near each other only at some times and for some controllers (the pruned paths)."""
    rng = np.random.default_rng(5)
    t = np.arange(21) * 0.1
    v = rng.uniform(0.0, 15.0, size=(60, 1))
    xh = np.stack([v * t, np.zeros((60, 21))], axis=-1)  # along +x from 0
    vr = rng.uniform(0.0, 15.0, size=(50, 1))
    xr = np.stack([np.full((50, 21), 12.0), -25.0 + vr * t], axis=-1)  # crossing at x = 12
    prox, coll = pair_interaction(xh, xr, 6.0, 3.0)
    d2 = ((xh[:, None] - xr[None]) ** 2).sum(-1)
    np.testing.assert_allclose(prox, np.maximum(0.0, 1.0 - d2 / 36.0).mean(-1), atol=1e-5)
    ref = d2.min(-1) <= 9.0
    near = np.abs(np.sqrt(d2.min(-1)) - 3.0) < 1e-3
    assert np.array_equal(coll.astype(bool)[~near], ref[~near]) and 0 < ref.mean() < 0.5
    far = pair_interaction(xh, xr + np.array([500.0, 0.0]), 6.0, 3.0)
    assert not far[0].any() and not far[1].any()


def test_polyline_agrees_with_common_frenet() -> None:
    """The game's arc-length interpolation is the project's Frenet frame at d = 0 (one complex
    interp instead of the general s, d mapping, for speed), extensions included."""
    from nabrt.common.frenet import FrenetPath

    rng = np.random.default_rng(4)
    xy = np.cumsum(rng.normal(0.0, 1.0, size=(30, 2)) + [1.5, 0.3], axis=0)
    fp, pl = FrenetPath(xy), Polyline.from_xy(xy)
    s = rng.uniform(-10.0, fp.length + 10.0, size=500)
    x, y = fp.to_cartesian(s, np.zeros_like(s))
    np.testing.assert_allclose(pl.positions(s), np.stack([x, y], axis=1), atol=1e-9)
    assert pl.length_m == pytest.approx(fp.length)


# ------------------------------------------------------------------ the compiled frame kernel
def _frames(cfg, path, spec, t_range_ms, max_frames):
    """(frame, [(ego, other)], [(HumanInput, RobotPlan)]) of the first frames with pairs."""
    from nabrt.common.identity import pair_steps_of_frame
    from nabrt.services.negotiation.logic import inputs_from_messages

    from negotiation_helpers import log_stream

    pairs, stream = log_stream(cfg, path, spec, t_range_ms=t_range_ms)
    out = []
    for frame, preds, plans in stream:
        present = [
            (e, o)
            for e, o in pair_steps_of_frame((a.track_id for a in frame.agents), pairs)
            if o in preds and e in plans
        ]
        if present:
            out.append(
                (frame, present, [inputs_from_messages(frame, e, o, preds[o], plans[e]) for e, o in present])
            )
    out.sort(key=lambda f: -len(f[1]))  # the busiest frames: cars shared by pairs
    return pairs, stream, out[:max_frames]


def _real_sets():
    from negotiation_helpers import K729_004, K733

    cfg = load_config(env={})
    return cfg, [
        _frames(cfg, K729_004, "auto", None, 25),
        _frames(cfg, K733, "interacting", (30000, 34000), 25),
    ]


@pytest.fixture(scope="module")
def real_frames():
    return _real_sets()


def test_kernel_game_equals_reference_on_real_frames(real_frames) -> None:
    """k729 file 004 (auto pairs) and k733: every pair of each frame through the compiled kernel
    (per-car rollouts shared) and through the numpy reference, pair by pair."""
    from nabrt.services.negotiation.logic import NegotiationModel

    cfg, sets = real_frames
    mk, mn = NegotiationModel(cfg, backend="kernel"), NegotiationModel(cfg, backend="numpy")
    n = shared = 0
    for _, _, frames in sets:
        for _, present, items in frames:
            shared += 2 * len(items) - len({o for _, o in present}) - len({e for e, _ in present})
            for a, b in zip(mk.games(items), mn.games(items)):
                assert type(a) is type(b)
                if isinstance(a, Exception):
                    continue
                n += 1
                scale = max(1.0, float(np.abs(b.q_follower).max()))
                np.testing.assert_allclose(a.q_follower, b.q_follower, rtol=0, atol=1e-4 * scale)
                np.testing.assert_allclose(a.q_leader, b.q_leader, rtol=0, atol=1e-4 * scale)
                np.testing.assert_allclose(a.p_follower, b.p_follower, rtol=0, atol=1e-6)
                np.testing.assert_allclose(a.p_leader, b.p_leader, rtol=0, atol=1e-6)
                assert a.controllers.bound_mps2 == b.controllers.bound_mps2
                assert a.human_v0_mps == b.human_v0_mps
    assert n > 150 and shared > 0  # real frames, and some cars in several pairs


def test_kernel_stage_beliefs_and_selections_equal_reference(real_frames) -> None:
    """The whole stage over the k729 stream (beliefs carried across frames): identical kept sets,
    entries and degradations; beliefs equal to round-off (the stored policies are float32)."""
    from nabrt.common.identity import pair_steps_of_frame
    from nabrt.services.negotiation.logic import NegotiationModel, NegotiationStage

    cfg, sets = real_frames
    pairs, stream, _ = sets[0]
    sk = NegotiationStage(NegotiationModel(cfg, backend="kernel"))
    sn = NegotiationStage(NegotiationModel(cfg, backend="numpy"))
    n = updated = 0
    for frame, preds, plans in stream[:120]:
        present = pair_steps_of_frame((a.track_id for a in frame.agents), pairs)
        sk.observe(frame)
        sn.observe(frame)
        ok = sk.negotiate(frame, present, preds, plans)
        on = sn.negotiate(frame, present, preds, plans)
        assert ok.keys() == on.keys()
        for key, (a, _) in ok.items():
            b = on[key][0]
            assert a.kept == b.kept and a.entries == b.entries and a.degraded == b.degraded
            assert a.belief_leader == pytest.approx(b.belief_leader, abs=1e-6)
            assert a.updated == b.updated and a.observed_index == b.observed_index
            n += 1
            updated += a.updated
    assert n > 150 and updated > 50


def test_kernel_game_of_a_pair_does_not_depend_on_the_batch(real_frames) -> None:
    """Offline replay is deterministic whatever the sharding: a pair's game through the compiled
    kernel is bit for bit the same alone, in its frame's batch, and in the batch reversed (the
    float32 coordinates are each car's own, shifted per pair; no origin shared by the batch)."""
    from nabrt.services.negotiation.logic import NegotiationModel

    cfg, sets = real_frames
    mk = NegotiationModel(cfg, backend="kernel")
    n = 0
    for _, _, frames in sets:
        for _, _, items in frames[:6]:
            together = mk.games(items)
            reversed_ = mk.games(items[::-1])[::-1]
            for j, item in enumerate(items):
                alone = mk.games([item])[0]
                for other in (together[j], reversed_[j]):
                    assert type(alone) is type(other)
                    if isinstance(alone, Exception):
                        continue
                    for f in ("q_follower", "q_leader", "p_follower", "p_leader", "best_response"):
                        np.testing.assert_array_equal(getattr(alone, f), getattr(other, f))
                    n += 1
    assert n > 40


def test_kernel_speed_profiles_are_bit_identical() -> None:
    from nabrt.services.negotiation import kernel
    from nabrt.services.negotiation.game import speed_profiles_tm

    rng = np.random.default_rng(11)
    unit = rng.uniform(0.0, 1.0, size=(21, 37))
    lo, width = np.array([-5.0, -1.0, 0.5]), np.array([8.0, 2.5, 0.0])
    v0 = np.array([0.0, 3.0, 17.9])
    v, s, a = kernel.speed_profiles(v0, lo, width, unit, 0.1, 18.0)
    prof = unit[:, None, :] * width[None, :, None] + lo[None, :, None]
    rv, rs, ra = speed_profiles_tm(np.repeat(v0, 37), prof.reshape(21, -1), 0.1, 18.0)
    assert np.array_equal(v, rv) and np.array_equal(s, rs) and np.array_equal(a, ra)


def test_frame_kernel_matches_brute_force() -> None:
    """Random sets near and far (pruned), several pairs sharing cars: q_f, q_l and the best
    response against a direct float64 computation of every feature."""
    from nabrt.services.negotiation import kernel

    rng = np.random.default_rng(12)
    H, E, K, M, n1 = 3, 2, 30, 25, 21
    base = np.array([2500.0, -1300.0])
    hxy = base + np.cumsum(rng.normal(0, 0.8, size=(H, n1, K, 2)), axis=1)
    hxy[:, 0] = hxy[:, 0, :1]
    rxy = base + np.array([6.0, 1.0]) + np.cumsum(rng.normal(0, 0.8, size=(E, n1, M + 1, 2)), axis=1)
    rxy[:, 0] = rxy[:, 0, :1]
    rxy[1] += 400.0  # ego 1 is far from everyone: the whole pair is pruned
    own_h, own_r = rng.normal(size=(H, K)), rng.normal(size=(E, M))
    ph, pe = np.array([0, 1, 2, 0, 2]), np.array([0, 0, 0, 1, 1])
    th_h, th_r = np.array([-40.0, -100.0]), np.array([-30.0, -80.0])
    q_f, q_l, br = kernel.frame_games(
        hxy[..., 0], hxy[..., 1], rxy[..., 0], rxy[..., 1], own_h, own_r, ph, pe, th_h, th_r, 6.0, 3.0
    )
    for p, (h, e) in enumerate(zip(ph, pe)):
        d2 = ((hxy[h][:, :, None] - rxy[e][:, None, :]) ** 2).sum(-1)  # (n1, K, M+1)
        prox = np.maximum(0.0, 1.0 - d2 / 36.0).mean(0)
        coll = (d2.min(0) <= 9.0).astype(float)
        ih = th_h[0] * prox + th_h[1] * coll
        qr = own_r[e][None, :] + th_r[0] * prox[:, :M] + th_r[1] * coll[:, :M]
        np.testing.assert_allclose(q_f[p], own_h[h] + ih[:, M], atol=1e-4)
        ref_br = np.argmax(qr, axis=1)
        top2 = np.sort(qr, axis=1)[:, -2:]
        clear = top2[:, 1] - top2[:, 0] > 1e-3
        assert np.array_equal(br[p][clear], ref_br[clear])
        np.testing.assert_allclose(q_l[p], own_h[h] + ih[np.arange(K), br[p]], atol=1e-4)
    assert np.array_equal(q_f[3:], own_h[[0, 2]]) and np.array_equal(q_l[3:], own_h[[0, 2]])
    assert not np.allclose(q_f[:3], own_h)  # the near pairs do interact


def test_kernel_conflict_terms_equal_reference(real_frames) -> None:
    """With the conflict weights (rewards' conflict, takes_way, gives_way) non-zero, the kernel's
    conflict terms equal the reference's rewards.pair_conflict_features on real frames."""
    from nabrt.services.negotiation import rewards
    from nabrt.services.negotiation.logic import NegotiationModel

    if "conflict" not in rewards.FEATURES:
        pytest.skip("this rewards.py has no conflict features")
    cfg, sets = real_frames
    w0 = RewardWeights.defaults(1.0)
    wh, wr = w0.human.copy(), w0.robot.copy()
    for f, v in (("conflict", -8.0), ("takes_way", -5.0), ("gives_way", 2.0)):
        wh[rewards.FEATURES.index(f)] = v
        wr[rewards.FEATURES.index(f)] = 0.5 * v - 1.0
    w = RewardWeights(wh, wr, 1.0)
    assert w.uses_conflict
    mk, mn = NegotiationModel(cfg, w, backend="kernel"), NegotiationModel(cfg, w, backend="numpy")
    base = NegotiationModel(cfg, w0, backend="kernel")
    n = changed = 0
    for _, _, frames in sets:
        for _, _, items in frames[:15]:
            for a, b, c in zip(mk.games(items), mn.games(items), base.games(items)):
                if isinstance(a, Exception):
                    continue
                n += 1
                np.testing.assert_allclose(a.q_follower, b.q_follower, rtol=0, atol=1e-4)
                np.testing.assert_allclose(a.q_leader, b.q_leader, rtol=0, atol=1e-4)
                np.testing.assert_allclose(a.p_leader, b.p_leader, rtol=0, atol=1e-6)
                changed += not np.allclose(a.q_follower, c.q_follower)
    assert n > 50 and changed > 0  # some pairs have a conflict point, and it counts
