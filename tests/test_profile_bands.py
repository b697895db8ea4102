"""Profile-band families (issue 19): coverage of the fixed controller set, ids, and their cache entries."""

from __future__ import annotations

import numpy as np
import pytest

from nabrt.brt_cache.lattice import FULL
from nabrt.brt_cache.profile_bands import (
    build_families,
    families_from_config,
    fixed_coefficients,
    group_profiles,
)
from nabrt.common.config import load_config

from brt_helpers import tiny_config

LIMITS = (-5.0, 3.0)


def _families(k=8, m=1.5, pieces=10, n=200):
    coef = fixed_coefficients(n, 2.0, 0, LIMITS)
    return coef, build_families(coef, 2.0, k, pieces, m, LIMITS, 0.5)


@pytest.mark.parametrize("k,m", [(1, 0.0), (4, 0.5), (8, 1.5), (32, 0.5), (200, 0.0)])
def test_every_controller_lies_inside_its_family_band_with_its_margin(k, m):
    coef, fam = _families(k, m)
    t = np.linspace(0.0, 2.0, 2001)
    a = coef[:, :1] + coef[:, 1:2] * t + coef[:, 2:3] * t * t
    piece = np.minimum(np.searchsorted(np.asarray(fam.edges_s), t, side="right") - 1, len(fam.edges_s) - 2)
    lo = fam.lo[fam.family_of][:, piece]
    hi = fam.hi[fam.family_of][:, piece]
    assert np.all(lo <= np.clip(a - m, *LIMITS) + 1e-9)
    assert np.all(hi >= np.clip(a + m, *LIMITS) - 1e-9)
    assert np.all(fam.lo >= LIMITS[0]) and np.all(fam.hi <= LIMITS[1])
    assert fam.n_families == min(k, 200)


def test_more_families_give_narrower_bands():
    widths = [(lambda f: (f.hi - f.lo).mean())(_families(k, 0.5)[1]) for k in (1, 4, 16, 64)]
    assert all(b < a for a, b in zip(widths, widths[1:])), widths
    coef, one_each = _families(200, 0.0)
    # one controller per family and no margin: the band is the profile's own exact range per piece
    from nabrt.brt_cache.profile_bands import quadratic_range_on

    e = one_each.edges_s
    for k in range(len(e) - 1):
        lo, hi = quadratic_range_on(coef, np.full(200, e[k]), np.full(200, e[k + 1]))
        assert np.allclose(one_each.lo[one_each.family_of, k], lo)
        assert np.allclose(one_each.hi[one_each.family_of, k], hi)


def test_grouping_is_deterministic_and_ordered_by_mean_acceleration():
    coef = fixed_coefficients(200, 2.0, 0, LIMITS)
    a = group_profiles(coef, 2.0, 8, 10)
    assert np.array_equal(a, group_profiles(coef, 2.0, 8, 10))
    t = np.linspace(0, 2, 41)
    prof = coef[:, :1] + coef[:, 1:2] * t + coef[:, 2:3] * t * t
    means = [prof[a == j].mean() for j in range(8)]
    assert means == sorted(means)


def test_ids_carry_the_family_sets_digest_and_are_validated():
    _, fam = _families(8, 1.5)
    _, other = _families(8, 0.5)
    assert fam.digest != other.digest
    ids = fam.entries()
    assert len(set(ids)) == 8 and all(e.startswith("pb") for e in ids)
    assert [fam.parse(e) for e in ids] == list(range(8))
    for bad in [
        other.entries()[0],
        "pb8." + fam.digest,
        "pb-1." + fam.digest,
        "pbx." + fam.digest,
        "pb3",
        "a-5.00:+3.00",
        FULL,
        "",
    ]:
        with pytest.raises(ValueError):
            fam.parse(bad)
    again = type(fam).from_params(fam.to_params())
    assert again.digest == fam.digest and again.entries() == ids
    tampered = fam.to_params()
    tampered["hi_mps2"][0][0] -= 1.0
    with pytest.raises(ValueError, match="digest"):
        type(fam).from_params(tampered)


def test_entries_for_maps_controllers_outward_and_fails_safe():
    _, fam = _families(8, 1.5)
    kept = np.array([5, 0, 17, 5])
    ids = fam.entries_for(kept, 0.3)
    expect = []
    for k in kept:
        e = fam.entry_id(int(fam.family_of[k]))
        if e not in expect:
            expect.append(e)
    assert ids == tuple(expect)
    assert fam.entries_for(kept, 0.51) == (FULL,)  # omega above the families' level
    assert fam.entries_for(np.array([200]), 0.3) == (FULL,)  # not a controller of Pi
    assert fam.entries_for(np.array([], dtype=int), 0.3) == (FULL,)
    assert fam.entries_for(kept, float("nan")) == (FULL,)


def test_config_switches_families_off_and_on_horizon_mismatch():
    assert families_from_config(load_config(env={}, overrides={"cache.profile_families": 0})) is None
    cfg = load_config(env={}, overrides={"negotiation.horizon_s": 3.0})
    assert families_from_config(cfg) is None  # a 3 s controller band cannot be solved over a 2 s BRT
    f = families_from_config(load_config(env={}))
    assert f is not None and f.horizon_s == 2.0 and f.n_families == 8


def test_cache_holds_the_families_and_a_band_is_never_less_safe_than_full(tmp_path):
    from nabrt.brt_cache.cache import build_cache, read_manifest
    from nabrt.brt_cache.lookup import BRTSet

    cfg = tiny_config(tmp_path, **{"cache.profile_families": 3, "cache.profile_pieces": 4})
    d = build_cache(cfg, progress=False)
    m = read_manifest(d)
    fam = families_from_config(cfg)
    assert m["params"]["profile_bands"]["digest"] == fam.digest
    brt = BRTSet.open(cfg)
    assert brt.families is not None and brt.families.digest == fam.digest
    assert set(fam.entries()) <= set(brt.entries)
    full = np.asarray(brt.values(FULL), dtype=np.float32)
    for e in fam.entries():
        rec = m["entries"][e]
        assert rec["profile_band"] == fam.parse(e)
        v = np.asarray(brt.values(e), dtype=np.float32)
        d_ = v - full
        # first order, shared dissipation: nested in the interior, no sign flip anywhere (float16 store)
        assert d_[1:-1, 1:-1, :, 1:-1, 1:-1].min() >= -2e-2
        assert not np.any((v < 0) & (full >= 0))
    # the families change the cache id; without them the id is the one it was
    off = tiny_config(tmp_path, **{"cache.profile_families": 0})
    from nabrt.brt_cache.cache import cache_params

    assert "profile_bands" not in cache_params(off)


# ------------------------------------------------------------------------------------------------
# the negotiation layer on the fixed set: filter, Algorithm 1 on the filtered set, families as entries


def test_negotiation_filters_the_fixed_set_and_returns_the_kept_controllers_families():
    from nabrt.services.negotiation.logic import HumanInput, NegotiationModel
    from nabrt.services.negotiation.rewards import RewardWeights

    from negotiation_helpers import Merge

    cfg = load_config(env={})
    model = NegotiationModel(cfg, weights=RewardWeights.defaults(1.0))
    fam = model.families
    assert fam is not None
    m = cfg.cache.profile_margin_mps2
    scen = Merge(dx_m=3.0)
    a = model.human_set((-3.2, 1.7))
    b = model.human_set((-1.0, 0.5))
    assert np.array_equal(a.coeffs_mps2, b.coeffs_mps2)  # one fixed Pi, not reshaped per step
    assert a.bound_mps2 == tuple(cfg.limits.a_h_mps2) and a.filter_bound_mps2 == (-3.2, 1.7)
    out = model.step(model.new_pair(), 1000, scen.human(0.0, 10.0, bound=(-3.2, 1.7)), scen.plan(0.0))
    assert out.degraded == "" and out.kept and out.kept_mass >= model.delta - 1e-9
    assert all(e.startswith("pb") for e in out.entries) and len(set(out.entries)) == len(out.entries)
    assert np.all(out.a_intervals[:, 0] >= -3.2 - m - 1e-9) and np.all(
        out.a_intervals[:, 1] <= 1.7 + m + 1e-9
    )
    # Algorithm 1 took the most probable of the allowed controllers
    p = 0.5 * out.game.p_leader + 0.5 * out.game.p_follower
    iv = out.game.controllers.acting_intervals(10.0)
    allowed = (iv[:, 0] >= -3.2 - m - 1e-9) & (iv[:, 1] <= 1.7 + m + 1e-9)
    rest = np.setdiff1d(np.nonzero(allowed)[0], out.kept)
    if rest.size:
        assert p[list(out.kept)].min() >= p[rest].max()
    # the entries (negotiation.union = "value"): every family of an allowed controller, with its
    # share of the allowed mass; Algorithm 1's kept families are among them
    kept_families = {fam.entry_id(int(fam.family_of[k])) for k in out.kept}
    allowed_families = sorted({int(f) for f in fam.family_of[allowed]})
    assert out.entries == tuple(fam.entry_id(f) for f in allowed_families) and kept_families <= set(
        out.entries
    )
    share = [p[allowed & (fam.family_of == f)].sum() / p[allowed].sum() for f in allowed_families]
    np.testing.assert_allclose(out.entry_mass, share, rtol=1e-9)
    # omega above the families' level, or nothing of Pi inside the bound: the full BRT
    wide = HumanInput(**{**scen.human(0.0, 10.0).__dict__, "omega_bound_radps": (-1.0, 1.0)})
    assert model.step(model.new_pair(), 1000, wide, scen.plan(0.0)).entries == (FULL,)
    tight = NegotiationModel(
        load_config(env={}, overrides={"cache.profile_margin_mps2": 0.0}), weights=RewardWeights.defaults(1.0)
    )
    out3 = tight.step(tight.new_pair(), 1000, scen.human(0.0, 10.0, bound=(2.95, 2.96)), scen.plan(0.0))
    assert out3.entries == ("full",) and out3.kept == ()


def test_a_stopped_human_with_a_start_up_bound_is_negotiated_not_sent_to_full():
    """The paper's Fig. 2 moment: a car waiting at rest with the predictor's start-up bound (here
    [-0.5, 2.0]: it may stay or move off) gets family entries, and the kept families' bands hold
    every kept controller's profile over the times it moves the car."""
    from nabrt.services.negotiation.logic import NegotiationModel
    from nabrt.services.negotiation.rewards import RewardWeights

    from negotiation_helpers import Merge

    cfg = load_config(env={})
    model = NegotiationModel(cfg, weights=RewardWeights.defaults(1.0))
    fam = model.families
    scen = Merge(dx_m=3.0)
    human = scen.human(0.0, 0.0, bound=(-0.5, 2.0))
    out = model.step(model.new_pair(), 1000, human, scen.plan(0.0))
    assert out.degraded == "" and out.kept
    assert out.entries and all(e.startswith("pb") for e in out.entries), out.entries
    m = cfg.cache.profile_margin_mps2
    assert np.all(out.a_intervals[:, 1] <= 2.0 + m + 1e-9)
    for k in out.kept:
        band = fam.band(int(fam.family_of[k]))
        assert fam.entry_id(int(fam.family_of[k])) in out.entries
        t = np.linspace(0.0, 2.0, 201)
        c = out.game.controllers.coeffs_mps2[k]
        a = c[0] + c[1] * t + c[2] * t * t
        for tt, aa in zip(t, a):
            lo, hi = band.hull_over(tt, tt)
            assert lo - 1e-9 <= aa <= hi + 1e-9
