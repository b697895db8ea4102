"""Properties of the level-set solver on small grids (each solve takes well under a second)."""

from __future__ import annotations

import numpy as np
import pytest

from nabrt.brt_cache.cache import build_cache, cache_dir, read_manifest
from nabrt.brt_cache.grid import Grid, relative_grid
from nabrt.brt_cache.solver import ACCURACY, Air3D, RelativeSystem, Scheme, solve_brt, target_values
from nabrt.common.config import load_config
from nabrt.common.dynamics import HumanBounds, RobotLimits, robot_limits_from_config

from brt_helpers import tiny_config

CFG = load_config(env={})
ROBOT = robot_limits_from_config(CFG)
GRID = relative_grid((11, 9, 8, 5, 5), 15.0, 10.0, 18.0)
L_BOX = target_values(GRID, "box")


def _solve(humans, horizon=1.0, scheme="low", grid=GRID, target=None, robot=ROBOT, widest=None, **kw):
    system = RelativeSystem(grid, CFG.car, robot, humans, 18.0, dissipation_bounds=widest)
    V, stats = solve_brt(
        system,
        L_BOX if target is None else target,
        horizon,
        ACCURACY[scheme] if isinstance(scheme, str) else scheme,
        threads=1,
        compile="off",
        **kw,
    )
    return V, stats


@pytest.mark.parametrize("scheme", ["low", "medium", "high"])
def test_value_never_exceeds_target_and_stays_finite(scheme):
    V, stats = _solve([HumanBounds.symmetric(-5, 3, 0.5)], scheme=scheme)
    assert np.all(np.isfinite(V))
    assert np.all(V <= L_BOX[None] + 1e-5)
    assert (V < 0).sum() > (L_BOX < 0).sum()  # the tube grew beyond the target
    assert V.min() >= L_BOX.min() - (1e-4 if scheme == "low" else 0.5)  # speed saturation: no runaway
    assert stats.steps > 10


def test_narrower_human_bound_gives_a_nested_tube():
    wide = HumanBounds.symmetric(-5, 3, 0.5)
    narrow = [HumanBounds.symmetric(-1, 1, 0.15), HumanBounds.symmetric(-5, -1, 0.15)]
    V, _ = _solve([wide] + narrow, horizon=1.5)
    for k in (1, 2):
        d = V[k] - V[0]
        # The LF scheme is monotone in the interior, so nesting is exact there; the extrapolating
        # boundary (not monotone) leaves tiny violations on the outermost nodes only, never a sign flip.
        assert d[1:-1, 1:-1, :, 1:-1, 1:-1].min() >= -1e-5
        assert d.min() >= -5e-3
        assert not np.any((V[k] < 0) & (V[0] >= 0))
    assert (V[1] < 0).sum() < (V[0] < 0).sum()


def test_tube_grows_with_horizon():
    h = [HumanBounds.symmetric(-5, 3, 0.5)]
    V1, _ = _solve(h, horizon=0.5)
    V2, _ = _solve(h, horizon=1.0)
    assert np.all(V2 <= V1 + 1e-5)
    assert (V2 < 0).sum() > (V1 < 0).sum()


def test_mirror_symmetry_for_symmetric_bounds():
    V, _ = _solve([HumanBounds.symmetric(-5, 3, 0.5)], horizon=1.0)
    V = V[0]
    # y -> -y is index reversal (symmetric nodes); psi -> -psi maps index i to (-i) mod n on [-pi, pi).
    n = GRID.shape[2]
    mirrored = V[:, ::-1][:, :, (-np.arange(n)) % n]
    assert np.max(np.abs(mirrored - V)) < 2e-4


def test_batch_equals_one_at_a_time_with_shared_dissipation():
    hs = [HumanBounds.symmetric(-5, 3, 0.5), HumanBounds.symmetric(-1, 3, 0.15)]
    Vb, _ = _solve(hs, horizon=0.6)
    widest = HumanBounds.symmetric(-5, 3, 0.5)
    Vb_chunks, stats = _solve(hs, horizon=0.6, batch_size=1)
    assert stats.batch_chunks == 2
    V1, _ = _solve([hs[1]], horizon=0.6, widest=widest)
    assert np.max(np.abs(Vb[1] - V1[0])) < 1e-5
    assert np.max(np.abs(Vb - Vb_chunks)) < 1e-5


def test_on_chunk_streams_every_member():
    hs = [
        HumanBounds.symmetric(-5, 3, 0.5),
        HumanBounds.symmetric(-1, 3, 0.15),
        HumanBounds.symmetric(-5, 0, 0.1),
    ]
    got = {}
    out, _ = _solve(hs, horizon=0.3, batch_size=2, on_chunk=lambda idx, arr: got.update(zip(idx, arr)))
    assert out is None and sorted(got) == [0, 1, 2]
    ref, _ = _solve(hs, horizon=0.3)
    assert all(np.allclose(got[i], ref[i], atol=1e-6) for i in range(3))


def test_bad_inputs_are_refused():
    with pytest.raises(ValueError):
        Scheme("weno9", 3)
    with pytest.raises(ValueError):
        _solve([HumanBounds.symmetric(-5, 3, 0.5)], horizon=-1.0)
    with pytest.raises(ValueError):
        _solve([HumanBounds.symmetric(-5, 3, 0.5)], target=np.zeros((3, 3, 3, 3, 3)))
    with pytest.raises(ValueError):
        target_values(GRID, "triangle")
    with pytest.raises(ValueError):
        RelativeSystem(GRID, CFG.car, ROBOT, [], 18.0)


def test_air3d_tube_contains_target_and_is_symmetric():
    g = Grid((-6.0, -10.0, 0.0), (20.0, 10.0, 2 * np.pi), (25, 25, 16), (False, False, True))
    l_target = np.sqrt(g.states()[..., 0] ** 2 + g.states()[..., 1] ** 2) - 5.0
    V, _ = solve_brt(Air3D(g), l_target, 1.0, ACCURACY["high"], threads=1, compile="off")
    V = V[0]
    assert np.all(V <= l_target + 1e-5)
    assert (V < 0).sum() > (l_target < 0).sum()
    n = g.shape[2]
    mirrored = V[:, ::-1][:, :, (-np.arange(n)) % n]
    assert np.max(np.abs(mirrored - V)) < 1e-3


def test_zero_steering_robot_cannot_turn():
    """With delta_max = 0 the robot's steering term vanishes: H is then the human's and a_r's only."""
    rob = RobotLimits(-5.0, 3.0, 0.0)
    V, _ = _solve([HumanBounds.symmetric(0, 0, 0.0)], horizon=0.5, robot=rob)
    assert np.all(np.isfinite(V)) and np.all(V <= L_BOX + 1e-5)


# --- the fused CPU kernel (the default backend on the CPU) against the torch path ------------------


@pytest.mark.parametrize("scheme", ["low", "medium", "high"])
def test_fused_kernel_equals_torch_path(scheme):
    """Same scheme, same batch (with the lateral-acceleration limit and periodic psi): the fused
    kernel and the torch path agree to float32 rounding over a whole solve."""
    robot = RobotLimits(ROBOT.a_lo_mps2, ROBOT.a_hi_mps2, ROBOT.delta_max_rad, 4.0)
    hs = [HumanBounds.symmetric(-5, 3, 0.5), HumanBounds(-1.0, 2.0, -0.1, 0.3)]
    Vf, sf = _solve(hs, horizon=0.5, scheme=scheme, robot=robot, backend="fused")
    Vt, st = _solve(hs, horizon=0.5, scheme=scheme, robot=robot, backend="torch")
    assert (sf.backend, st.backend) == ("fused", "torch") and sf.steps == st.steps
    assert np.max(np.abs(Vf - Vt)) < 2e-5 * max(1.0, float(np.max(np.abs(Vt))))
    assert np.mean((Vf < 0) != (Vt < 0)) == 0.0


def test_fused_is_the_default_on_the_cpu_and_torch_elsewhere():
    _, stats = _solve([HumanBounds.symmetric(-5, 3, 0.5)], horizon=0.2)
    assert stats.backend == "fused" and stats.threads == 1
    g = Grid(lo=(-5.0, -5.0, -np.pi), hi=(5.0, 5.0, np.pi), shape=(9, 9, 8), periodic=(False, False, True))
    _, s3 = solve_brt(Air3D(g), target_values(g, "disc", radius_m=1.0), 0.2, ACCURACY["low"], threads=1)
    assert s3.backend == "torch"
    with pytest.raises(RuntimeError, match="fused"):
        solve_brt(Air3D(g), target_values(g, "disc", radius_m=1.0), 0.2, ACCURACY["low"], backend="fused")
    with pytest.raises(ValueError, match="backend"):
        _solve([HumanBounds.symmetric(-5, 3, 0.5)], backend="numpy")


def test_fused_stage_refuses_bad_arrays():
    from nabrt.brt_cache.fused_kernel import fused_stage

    system = RelativeSystem(GRID, CFG.car, ROBOT, [HumanBounds.symmetric(-5, 3, 0.5)], 18.0)
    tables = system.fused_tables(system.dissipation())
    V = np.ascontiguousarray(L_BOX[None], dtype=np.float32)
    with pytest.raises(ValueError, match="source"):
        fused_stage(V, V, V, 0.0, 1.0, 0.01, 0, GRID.spacings, GRID.periodic, tables)
    with pytest.raises(TypeError):
        fused_stage(
            V.astype(np.float64), V, np.empty_like(V), 0.0, 1.0, 0.01, 0, GRID.spacings, GRID.periodic, tables
        )
    with pytest.raises(ValueError, match="members"):
        two = np.ascontiguousarray(np.repeat(V, 2, axis=0))
        fused_stage(two, two, np.empty_like(two), 0.0, 1.0, 0.01, 0, GRID.spacings, GRID.periodic, tables)


def test_thread_choice_times_both_counts_and_keeps_the_faster():
    from nabrt.brt_cache import solver

    def feed(c, timings):
        seen = []
        for _ in range(4):
            seen.append(c.next_threads())
            c.record(timings[seen[-1]].pop(0))
        return seen

    c = solver.ThreadChoice(2)
    # the probe: 2, 1, 2, 1; each count's faster step counts (the first 2-thread step loads the kernel)
    assert feed(c, {2: [9.0, 1.0], 1: [0.5, 0.8]}) == [2, 1, 2, 1] and c.current == 1
    for _ in range(solver._PROBE_EVERY - 4):
        assert c.next_threads() == 1
        c.record(0.5)
    # re-probe: one thread only marginally faster (within the margin) -> all threads
    assert feed(c, {2: [0.52, 0.5], 1: [0.47, 0.48]}) == [1, 2, 1, 2] and c.current == 2
    assert c.next_threads() == 2
    assert solver.ThreadChoice(1).next_threads() == 1


def test_cache_built_by_either_backend_holds_the_same_values(tmp_path):
    """The build's backend is not a cache parameter: both give the same id and the same tubes."""
    a = tiny_config(tmp_path / "fused", **{"cache.store_dtype": "float32"})
    b = tiny_config(tmp_path / "torch", **{"cache.store_dtype": "float32"})
    assert cache_dir(a).name == cache_dir(b).name
    da, db = build_cache(a, progress=False), build_cache(b, progress=False, backend="torch")
    ma, mb = read_manifest(da), read_manifest(db)
    assert (ma["solve"]["backend"], mb["solve"]["backend"]) == ("fused", "torch")
    assert ma["accuracy_check"]["this_grid"]["backend"] == "fused"
    for e, rec in ma["entries"].items():
        va, vb = np.load(da / rec["file"]), np.load(db / mb["entries"][e]["file"])
        assert np.max(np.abs(va - vb)) < 1e-4 and np.array_equal(va < 0, vb < 0)


# --------------------------------------------------------------------------------------------
# time-varying human acceleration bands (issue 19: BRTs that follow a controller's profile)

from nabrt.brt_cache.systems import AccelBand  # noqa: E402


def _solve_bands(humans, bands, horizon=1.0, scheme="low", backend="auto", widest=None):
    system = RelativeSystem(GRID, CFG.car, ROBOT, humans, 18.0, dissipation_bounds=widest, bands=bands)
    V, _ = solve_brt(system, L_BOX, horizon, ACCURACY[scheme], threads=1, compile="off", backend=backend)
    return V


@pytest.mark.parametrize("backend", ["fused", "torch"])
def test_constant_band_reproduces_the_interval_brt_exactly(backend):
    h = HumanBounds.symmetric(-3, 1, 0.3)
    band = AccelBand((0.0, 0.4, 1.0), (-3.0, -3.0), (1.0, 1.0))  # two pieces, both the interval
    V = _solve_bands([h, h], [None, band], backend=backend)
    assert np.array_equal(V[0], V[1])


@pytest.mark.parametrize("backend", ["fused", "torch"])
def test_narrower_band_gives_a_value_at_least_the_wider_ones(backend):
    wide = HumanBounds.symmetric(-5, 3, 0.3)
    # braking first, then anything: inside [-5, 3] at every time
    band = AccelBand((0.0, 0.3, 0.6, 1.0), (-5.0, -4.0, -5.0), (-2.0, 0.0, 3.0))
    narrow = HumanBounds.symmetric(-5, 3, 0.3)  # its hull is the wide bound: same dissipation
    for scheme in ("low", "high"):
        V = _solve_bands([wide, narrow], [None, band], scheme=scheme, backend=backend, horizon=1.0)
        d = V[1] - V[0]
        # first order is monotone in the interior (exact nesting); WENO3 is not, within a small error
        assert d[1:-1, 1:-1, :, 1:-1, 1:-1].min() >= (-1e-5 if scheme == "low" else -2e-2)
        assert not np.any((V[1] < 0) & (V[0] >= 0))  # never unsafe where the wider one is safe
        assert (V[1] < 0).sum() < (V[0] < 0).sum()  # and strictly narrower somewhere


def test_band_follows_time_to_go_not_solver_time():
    """The band's early pieces (time from now) act at the end of the backward solve: a band that
    brakes hard only at first must differ from the same band reversed in time."""
    h = HumanBounds.symmetric(-5, 3, 0.3)
    early = AccelBand((0.0, 0.5, 1.0), (-5.0, 2.0), (-4.0, 3.0))
    late = AccelBand((0.0, 0.5, 1.0), (2.0, -5.0), (3.0, -4.0))
    V = _solve_bands([h, h, HumanBounds.symmetric(-5, -4, 0.3)], [early, late, None])
    assert not np.array_equal(V[0], V[1])
    assert np.all(np.isfinite(V))
    Vt = _solve_bands([h, h, HumanBounds.symmetric(-5, -4, 0.3)], [early, late, None], backend="torch")
    assert np.abs(V - Vt).max() < 1e-4  # both backends integrate the same time-varying Hamiltonian


def test_band_hull_must_lie_inside_its_bound_and_match_the_horizon():
    h = HumanBounds.symmetric(-1, 1, 0.3)
    with pytest.raises(ValueError, match="not inside"):
        RelativeSystem(GRID, CFG.car, ROBOT, [h], 18.0, bands=[AccelBand.constant(-2, 1, 1.0)])
    system = RelativeSystem(GRID, CFG.car, ROBOT, [h], 18.0, bands=[AccelBand.constant(-1, 1, 2.0)])
    with pytest.raises(ValueError, match="horizon"):
        solve_brt(system, L_BOX, 1.0, ACCURACY["low"], threads=1)
    with pytest.raises(ValueError):
        AccelBand((0.0, 1.0), (1.0,), (0.0,))  # lo > hi


def test_band_hull_over_takes_every_touched_piece():
    b = AccelBand((0.0, 0.5, 1.0, 2.0), (-5.0, -1.0, 0.0), (-4.0, 1.0, 2.0))
    assert b.hull_over(0.0, 0.5) == (-5.0, -4.0)
    assert b.hull_over(0.4, 0.6) == (-5.0, 1.0)
    assert b.hull_over(1.0, 1.0) == (-1.0, 2.0)  # a point on an edge: both pieces
    assert b.hull_over(1.5, 2.0) == (0.0, 2.0)
    assert b.hull() == (-5.0, 2.0)
