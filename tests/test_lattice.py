"""The lattice's two axes (acceleration interval, omega level): ids, bounds and outward rounding."""

from __future__ import annotations

import numpy as np
import pytest

from nabrt.brt_cache.lattice import FULL, Lattice, entry_id, parse_entry, parse_entry_id
from nabrt.common.config import load_config


def _lat(levels: tuple[float, ...] = (0.1, 0.25, 0.5)) -> Lattice:
    return Lattice((-5.0, -3.0, -1.0, 1.0, 3.0), 0.5, (-5.0, 3.0), np.pi / 6, levels)


def test_ids_backward_compatible_and_parseable() -> None:
    lat = _lat()
    assert lat.bounds("a-1.00:+3.00") == ((-1.0, 3.0), 0.5)  # the old form: the default level
    assert lat.bounds("a-1.00:+3.00w0.25") == ((-1.0, 3.0), 0.25)
    assert lat.bounds(FULL) == ((-5.0, 3.0), np.pi / 6)
    assert parse_entry_id("a-1.00:+3.00w0.10") == (-1.0, 3.0)
    assert parse_entry("a-1.00:+3.00") == (-1.0, 3.0, None)
    assert entry_id(-1.0, 3.0) == "a-1.00:+3.00" and entry_id(-1.0, 3.0, 0.1) == "a-1.00:+3.00w0.10"
    for bad in ("a+3.00:-1.00", "a-1.00:+3.00wx", "a-1.00:+3.00w-0.1", "b1:2", "a1"):
        with pytest.raises(ValueError):
            parse_entry(bad)
    ids = lat.entries()
    assert ids[-1] == FULL and len(ids) == len(set(ids)) == 10 * 3 + 1
    assert all(lat.bounds(e)[1] in (0.1, 0.25, 0.5) for e in ids[:-1])
    assert "a-5.00:-3.00" in ids and "a-5.00:-3.00w0.10" in ids


def test_params_round_trip_and_single_level_keeps_its_id() -> None:
    lat = _lat()
    assert Lattice.from_params(lat.to_params()) == lat
    single = _lat(())
    assert "omega_levels_radps" not in single.to_params()  # the cache id of older caches is unchanged
    assert single.entries() == [e for e in lat.entries() if "w" not in e]
    old = {
        "a_points_mps2": [-5.0, 3.0],
        "omega_margin_radps": 0.5,
        "full_a_mps2": [-5, 3],
        "full_omega_radps": 0.52,
    }
    assert Lattice.from_params(old).entries() == ["a-5.00:+3.00", FULL]


def test_config_levels_above_the_full_bound_are_dropped() -> None:
    cfg = load_config(overrides={"cache.omega_levels_radps": [0.1, 0.3, 0.6]})
    lat = Lattice.from_config(cfg)
    assert lat.omega_levels_radps == (0.1, 0.3, 0.5)  # 0.6 > pi/6; the default level 0.5 always kept


def test_round_outward_never_less_conservative_on_either_axis() -> None:
    lat = _lat()
    rng = np.random.default_rng(7)
    n_full = 0
    for _ in range(3000):
        lo, hi = np.sort(rng.uniform(-5.5, 3.5, 2))
        if rng.random() < 0.1:
            hi = lo  # degenerate intervals too
        w = float(rng.choice([rng.uniform(0, 0.6), 0.1, 0.25, 0.5, 0.1 + 1e-12]))
        e = lat.round_outward(float(lo), float(hi), w)
        (elo, ehi), ew = lat.bounds(e)
        if e == FULL:  # only what the lattice cannot hold (the full bound is all there is)
            n_full += 1
            assert lo < -5 or hi > 3 or w > 0.5 + 1e-9
        else:
            assert elo <= lo + 1e-9 and ehi >= hi - 1e-9 and ew >= w - 1e-9, (lo, hi, w, e)
            # the smallest level at or above w, and the smallest cell: no level below also covers w
            below = [x for x in lat.omega_levels_radps if x < ew]
            assert not below or below[-1] < w - 1e-9
            assert e in lat.entries()
    assert 0 < n_full < 3000
    assert lat.round_outward(-1.0, 1.0, float("nan")) == FULL
    assert lat.round_outward(-1.0, 1.0, -0.2) == "a-1.00:+1.00w0.25"  # |omega| is what counts
