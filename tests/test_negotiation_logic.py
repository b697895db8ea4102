"""Policies, role inference, Algorithm 1 and the pair-step API (services/negotiation/logic.py)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from nabrt.brt_cache.lattice import FULL, Lattice, parse_entry_id
from nabrt.common.config import load_config
from nabrt.services.negotiation.belief import algorithm1, credible_union, update_belief
from nabrt.services.negotiation.logic import HumanInput, NegotiationModel, Observation, RobotPlan
from nabrt.services.negotiation.rewards import RewardWeights

from negotiation_helpers import Merge, simulate_role


@pytest.fixture(scope="module")
def model() -> NegotiationModel:
    return NegotiationModel(load_config(), weights=RewardWeights.defaults(1.0))


@pytest.fixture(scope="module")
def interval_model() -> NegotiationModel:
    """The paper's interval form (no profile bands): the set mapped onto the bound, lattice entries."""
    cfg = load_config(overrides={"cache.profile_families": 0})
    return NegotiationModel(cfg, weights=RewardWeights.defaults(1.0))


def _mean_accel(p: np.ndarray, profiles: np.ndarray) -> float:
    return float(p @ profiles.mean(axis=1))


def _brake_mass(p: np.ndarray, profiles: np.ndarray) -> float:
    return float(p[profiles.mean(axis=1) < -0.5].sum())


@pytest.mark.parametrize("dx_m", [3.0, 4.0, 5.0])
def test_merge_ahead_follower_brakes_leader_does_not(model: NegotiationModel, dx_m: float) -> None:
    """The robot merges 3-5 m in front of the human (both at 10 m/s, lane change over 1.5 s)."""
    scen, far = Merge(dx_m=dx_m), Merge(dx_m=dx_m, far=True)
    base = model.game(far.human(0.0, 10.0), far.plan(0.0))
    g = model.game(scen.human(0.0, 10.0), scen.plan(0.0))
    prof = g.controllers.profiles()
    # alone on the road both roles are the same policy, and it hardly brakes
    np.testing.assert_allclose(base.p_follower, base.p_leader, atol=1e-12)
    assert _brake_mass(base.p_follower, prof) < 0.05
    drop_f = _mean_accel(base.p_follower, prof) - _mean_accel(g.p_follower, prof)
    drop_l = _mean_accel(base.p_leader, prof) - _mean_accel(g.p_leader, prof)
    brake_f, brake_l = _brake_mass(g.p_follower, prof), _brake_mass(g.p_leader, prof)
    print(
        f"dx {dx_m}: E[a] drop follower {drop_f:.2f} leader {drop_l:.2f}; "
        f"P(brake) follower {brake_f:.2f} leader {brake_l:.2f}"
    )
    assert drop_f > 0.75 and brake_f > 0.4  # the follower shifts to braking ...
    assert drop_l < 0.6 * drop_f and brake_l < 0.5 * brake_f  # ... the leader does not, or far less
    assert _mean_accel(g.p_leader, prof) > _mean_accel(g.p_follower, prof) + 0.5


def test_belief_reaches_true_role_within_2s(model: NegotiationModel) -> None:
    """Synthetic merges where the two roles' policies are distinguishable (overlap <= 0.2):
    the human draws its controller from the true role's policy and drives it."""
    rng = np.random.default_rng(7)
    hits = {"leader": [], "follower": []}
    tried = 0
    while len(hits["leader"]) < 20:
        tried += 1
        scen = Merge(
            dx_m=rng.uniform(1.0, 5.0), v_h_mps=rng.uniform(8.0, 13.0), v_r_mps=rng.uniform(8.0, 13.0)
        )
        g = model.game(scen.human(0.0, scen.v_h_mps), scen.plan(0.0))
        if np.minimum(g.p_leader, g.p_follower).sum() > 0.2:
            continue
        for role in hits:
            beliefs, _ = simulate_role(model, scen, role, rng)
            b = np.asarray(beliefs)
            true_b = b if role == "leader" else 1.0 - b
            hits[role].append(bool(true_b.max() >= 0.9))
    rate = {r: float(np.mean(v)) for r, v in hits.items()}
    print(f"role inference: {rate} over {len(hits['leader'])} distinguishable of {tried} merges")
    assert rate["leader"] >= 0.9 and rate["follower"] >= 0.9, rate


def test_belief_update_and_floor() -> None:
    assert update_belief(0.5, 0.2, 0.1, 0.0) == pytest.approx(2 / 3)
    b = 0.5
    for _ in range(100):
        b = update_belief(b, 1e-3, 0.5, 0.02)
    assert b == pytest.approx(0.02)  # floored, so it can recover:
    for _ in range(10):
        b = update_belief(b, 0.5, 1e-3, 0.02)
    assert b > 0.9
    assert update_belief(0.3, 0.0, 0.0, 0.02) == 0.3


@given(p=st.lists(st.floats(0.0, 1.0), min_size=1, max_size=60), delta=st.floats(1e-6, 1.0))
@settings(max_examples=200, deadline=None)
def test_algorithm1_mass_and_minimality(p: list[float], delta: float) -> None:
    arr = np.asarray(p)
    if arr.sum() <= 0:
        arr = np.ones_like(arr)
    arr = arr / arr.sum()
    kept, mass = algorithm1(arr, delta)
    assert len(set(kept.tolist())) == len(kept)
    assert mass == pytest.approx(arr[kept].sum())
    if mass < delta:  # only when round-off leaves the total below delta: then all are kept
        assert len(kept) == len(arr)
        return
    # minimal: dropping any kept controller falls below delta
    for k in kept:
        assert arr[kept].sum() - arr[k] < delta + 1e-12  # (float round-off at delta = 1)
    # and it took the most probable ones
    if len(kept) < len(arr):
        rest = np.setdiff1d(np.arange(len(arr)), kept)
        assert arr[kept].min() >= arr[rest].max()


@given(
    vm=st.lists(st.tuples(st.floats(-5.0, 5.0), st.floats(0.0, 1.0)), min_size=1, max_size=12),
    delta=st.floats(0.0, 1.0),
)
@settings(max_examples=300, deadline=None)
def test_credible_union_is_the_least_conservative_union_of_mass_delta(
    vm: list[tuple[float, float]], delta: float
) -> None:
    """The entry returned decides a union of mass >= delta (the entries at least as safe as it), no
    safer value has such a union, zero-mass entries never decide, and it is never more conservative
    than Algorithm 1's union over the same entries (the most probable first)."""
    v = np.array([x for x, _ in vm])
    m = np.array([y for _, y in vm])
    if m.sum() <= 0:
        m = np.ones_like(m)
    q = m / m.sum()
    union = credible_union(v, m, delta)
    k = int(union[-1])
    assert (m[union] > 0).all() and (np.diff(v[union]) <= 0).all()  # safest first, the decider last
    left_out = np.setdiff1d(np.flatnonzero(m > 0), union)
    assert (v[left_out] <= v[k]).all()  # no safer entry was left out
    tol = 1e-9
    assert q[v >= v[k]].sum() >= min(delta, q.sum()) - tol  # a credible union at v[k]
    safer = np.unique(v[(v > v[k]) & (q > 0)])
    for x in safer:  # and none at any safer value
        assert q[v >= x].sum() < delta + tol
    kept, _ = algorithm1(q, delta)
    kept = kept[q[kept] > 0] if (q[kept] > 0).any() else kept
    assert v[k] >= v[kept].min() - tol


def test_credible_union_input_and_nan() -> None:
    # NaN is the least safe: with 0.2 of the mass on it and delta 0.9 the 0.3 entry decides
    assert credible_union(np.array([1.0, np.nan, 0.3]), np.array([0.5, 0.2, 0.3]), 0.7).tolist() == [0, 2]
    assert credible_union(np.array([1.0, np.nan, 0.3]), np.array([0.5, 0.2, 0.3]), 0.9).tolist() == [0, 2, 1]
    assert credible_union(np.array([1.0, -1.0]), np.array([1.0, 0.0]), 1.0).tolist() == [0]
    with pytest.raises(ValueError, match="one mass per value"):
        credible_union(np.array([1.0, 2.0]), np.array([1.0]), 0.9)
    with pytest.raises(ValueError, match="not all zero"):
        credible_union(np.array([1.0]), np.array([0.0]), 0.9)


def test_step_outputs_and_entries_are_conservative(interval_model: NegotiationModel) -> None:
    model = interval_model
    scen = Merge(dx_m=3.0)
    pair = model.new_pair()
    out = model.step(pair, 1000, scen.human(0.0, 10.0, bound=(-3.2, 1.7)), scen.plan(0.0))
    assert out.degraded == ""
    assert out.kept_mass >= model.delta and len(out.kept) == len(set(out.kept))
    p = 0.5 * out.game.p_leader + 0.5 * out.game.p_follower
    assert p[list(out.kept)].sum() - p[list(out.kept)].min() < model.delta  # minimal
    assert out.a_intervals.shape == (len(out.kept), 2)
    assert np.all(out.a_intervals[:, 0] >= -3.2 - 1e-9) and np.all(out.a_intervals[:, 1] <= 1.7 + 1e-9)
    lat = Lattice.from_config(model.cfg)
    assert len(out.entries) == len(set(out.entries)) and FULL not in out.entries
    for lo, hi in out.a_intervals:  # each kept interval lies inside one of the entries, rounded outward
        ids = {lat.round_outward(lo, hi, 0.1)}
        assert ids <= set(out.entries)
        elo, ehi = parse_entry_id(next(iter(ids)))
        assert elo <= lo + 1e-9 and ehi >= hi - 1e-9
    # omega above the lattice margin: the only safe entry is the full BRT
    out2 = model.step(
        model.new_pair(),
        1000,
        HumanInput(**{**scen.human(0.0, 10.0).__dict__, "omega_bound_radps": (-1.0, 1.0)}),
        scen.plan(0.0),
    )
    assert out2.entries == (FULL,)
    msg = out.to_message("run1", "log1", 3, 4, 7, 1000)
    back = type(msg).from_wire(msg.to_wire())
    assert back.kept == out.kept and back.entries == out.entries and back.belief_leader == 0.5


def test_entries_for_agrees_with_lattice(model: NegotiationModel) -> None:
    rng = np.random.default_rng(0)
    lat = Lattice.from_config(model.cfg)
    lo = rng.uniform(-5.5, 3.0, 500)
    hi = lo + rng.uniform(0.0, 3.0, 500)
    lo[:20] = np.round(lo[:20])  # on lattice points
    hi[:20] = lo[:20]
    iv = np.stack([lo, hi], axis=1)
    for omega in (0.0, 0.1, 0.5):
        got = model.entries_for(iv, omega)
        want = []
        for a, b in iv:
            e = lat.round_outward(float(a), float(b), omega)
            if e not in want:
                want.append(e)
        assert got == tuple(want)


def test_bad_input_degrades_never_raises(model: NegotiationModel) -> None:
    scen = Merge()
    good_h, good_p = scen.human(0.0, 10.0), scen.plan(0.0)
    pair = model.new_pair()
    bads = [
        (HumanInput(np.array([[0.0, 0.0]]), np.ones(1), (-5, 3), (0, 0)), good_p),  # too short
        (HumanInput(np.full((5, 2), np.nan), np.ones(5), (-5, 3), (0, 0)), good_p),  # NaN path
        (HumanInput(good_h.path_xy, good_h.speed_mps, (math.nan, 3), (0, 0)), good_p),  # NaN bound
        (HumanInput(good_h.path_xy, good_h.speed_mps, (4.0, 6.0), (0, 0)), good_p),  # beyond limits
        (HumanInput(good_h.path_xy, good_h.speed_mps, (-5, 3), (0, math.inf)), good_p),
        (HumanInput(good_h.path_xy, np.zeros(0), (-5, 3), (0, 0)), good_p),  # no speed
        (HumanInput(good_h.path_xy, good_h.speed_mps, (-5, 3), (0, 0), v0_mps=-3.0), good_p),
        (good_h, RobotPlan(np.zeros(0), np.zeros((0, 2)), np.zeros(0))),  # empty plan
        (good_h, RobotPlan(np.arange(3.0), np.zeros((2, 2)), np.zeros(3))),  # ragged plan
        (good_h, RobotPlan(np.arange(3.0), np.full((3, 2), np.inf), np.zeros(3))),
        (good_h, None),
    ]
    for i, (h, p) in enumerate(bads):
        out = model.step(pair, 100 * (i + 1), h, p)  # type: ignore[arg-type]
        assert out.degraded, (i, out)
        assert out.kept == () and out.entries == () and out.belief_leader == 0.5
    assert pair.n_degraded == len(bads) and not pair.history
    ok = model.step(pair, 5000, good_h, good_p)
    assert ok.degraded == ""
    back = model.step(pair, 4000, good_h, good_p)  # time going backwards
    assert "backwards" in back.degraded
    nan_obs = Observation(np.array([5000, 5100]), np.array([math.nan, 0.0]))
    out = model.step(pair, 5100, good_h, good_p, nan_obs)
    assert out.degraded == "" and not out.updated and out.belief_leader == 0.5


def test_observation_window_and_batch_equals_step(model: NegotiationModel) -> None:
    scen = Merge(dx_m=2.5)
    pairs_a = [model.new_pair() for _ in range(3)]
    pairs_b = [model.new_pair() for _ in range(3)]
    obs_a = np.full(30, -2.0)
    outs_a, outs_b = [], []
    for j in range(25):
        t_ms = 1000 + 100 * j
        obs = Observation.uniform(obs_a[: min(j + 1, 21)], 0.1, t_ms)
        items = [
            (pairs_b[i], t_ms, scen.human(10.0 * j * 0.1, 10.0), scen.plan(j * 0.1), obs) for i in range(3)
        ]
        outs_b.append(model.step_batch(items))
        outs_a.append([model.step(pairs_a[i], *items[i][1:]) for i in range(3)])
    for ra, rb in zip(outs_a, outs_b):
        for a, b in zip(ra, rb):
            assert a.kept == b.kept and a.entries == b.entries and a.belief_leader == b.belief_leader
    assert not outs_a[0][0].updated and outs_a[1][0].updated  # two observations needed
    # history keeps only steps a window of T can still start at
    hist = [r.timestamp_ms for r in pairs_a[0].history]
    assert hist[0] >= 1000 + 100 * 24 - 2000 and hist[-1] == 1000 + 100 * 24
    # a human braking hard in front of a merging robot is read as a follower
    assert pairs_a[0].belief_leader < 0.1


def test_kept_intervals_are_acting_ranges(interval_model: NegotiationModel) -> None:
    """``select`` with the human's speed gives each kept controller's acting range (never wider);
    on the interval form, where the kept set does not depend on the speed (with profile bands the
    speed's acting ranges decide which controllers are consistent with the bound)."""
    model = interval_model
    cs = model.human_set((-3.7, 1.2))
    p = np.random.default_rng(2).dirichlet(np.ones(cs.n))
    whole = model.select(p, cs, 0.1)
    acting = model.select(p, cs, 0.1, v0_mps=1.0)
    assert whole[0] == acting[0]
    np.testing.assert_allclose(acting[3], cs.acting_intervals(1.0, np.array(acting[0])))
    assert np.all(acting[3][:, 1] <= whole[3][:, 1] + 1e-12)
    assert np.any(acting[3][:, 1] < whole[3][:, 1] - 0.1)  # some stop within T from 1 m/s


def test_same_pair_twice_in_a_batch_is_refused(model: NegotiationModel) -> None:
    scen = Merge()
    pair = model.new_pair()
    h, p = scen.human(0.0, 10.0), scen.plan(0.0)
    a, b = model.step_batch([(pair, 100, h, p, None), (pair, 200, h, p, None)])
    assert a.degraded == "" and "twice" in b.degraded and pair.last_timestamp_ms == 100


def test_profile_bands_send_every_family_with_its_probability(model: NegotiationModel) -> None:
    """``negotiation.union = "value"`` (the default): every family of a controller consistent with the
    predictor's bound goes out, in family order, with its conditioned probability (summing to 1),
    Algorithm 1's families among them; ``"probability"``: Algorithm 1's families and no masses."""
    assert model.families is not None and model.union_by_value
    paper = NegotiationModel(
        load_config(overrides={"negotiation.union": "probability"}), weights=RewardWeights.defaults(1.0)
    )
    scen = Merge(dx_m=3.0)
    h, p = scen.human(0.0, 10.0, bound=(-3.2, 1.7)), scen.plan(0.0)
    out = model.step(model.new_pair(), 1000, h, p)
    ref = paper.step(paper.new_pair(), 1000, h, p)
    fam = model.families
    ks = [fam.parse(e) for e in out.entries]
    assert ks == sorted(ks) and len(out.entry_mass) == len(out.entries)
    assert sum(out.entry_mass) == pytest.approx(1.0) and min(out.entry_mass) > 0
    assert set(ref.entries) <= set(out.entries) and ref.entry_mass == ()
    assert out.kept == ref.kept and out.kept_mass == ref.kept_mass  # Algorithm 1 is still reported
    msg = out.to_message("r", "L", 1, 2, 3, 1000)
    assert msg.entry_mass == pytest.approx(out.entry_mass)
    batch = model.step_batch([(model.new_pair(), 1000, h, p, None)])[0]  # the vectorised selection
    assert batch.entries == out.entries and batch.entry_mass == pytest.approx(out.entry_mass)
