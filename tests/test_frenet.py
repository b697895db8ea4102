"""Frenet frames and relative states: properties (hypothesis) and a few exact cases."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from nabrt.common.frenet import (
    FrenetError,
    FrenetPath,
    relative_state_cartesian,
    relative_state_frenet,
    to_frenet_state,
    wrap_angle,
)

SETTINGS = settings(max_examples=60, deadline=None, derandomize=True)


@st.composite
def smooth_paths(draw):
    """Polylines without loops: 2..25 points, steps 0.5..6 m, turns <= 0.35 rad, total <= 100 deg."""
    n = draw(st.integers(2, 25))
    steps = np.array(draw(st.lists(st.floats(0.5, 6.0), min_size=n - 1, max_size=n - 1)))
    turns = np.array(draw(st.lists(st.floats(-0.35, 0.35), min_size=n - 1, max_size=n - 1)))
    turns[0] = 0.0
    psi = draw(st.floats(-math.pi, math.pi)) + np.cumsum(turns)
    if np.ptp(psi) > math.radians(100):
        psi = psi[0] + (psi - psi[0]) * math.radians(100) / np.ptp(psi)
    origin = np.array(draw(st.tuples(st.floats(-500, 500), st.floats(-500, 500))))
    xy = np.vstack([origin, origin + np.cumsum(np.stack([steps * np.cos(psi), steps * np.sin(psi)], 1), 0)])
    return xy


def safe_offset(xy: np.ndarray) -> float:
    """An offset well inside every segment strip of the path (no strip degenerates)."""
    seg = np.diff(xy, axis=0)
    h = np.hypot(seg[:, 0], seg[:, 1])
    ang = np.arctan2(seg[:, 1], seg[:, 0])
    theta = np.abs(wrap_angle(np.diff(ang)))
    half = np.tan(theta / 2)
    spread = np.concatenate(([0.0], half)) + np.concatenate((half, [0.0]))
    with np.errstate(divide="ignore"):
        lim = np.where(spread > 0, h / spread, np.inf)
    return float(min(5.0, 0.4 * np.min(lim)))


@SETTINGS
@given(smooth_paths(), st.lists(st.tuples(st.floats(-0.2, 1.2), st.floats(-1, 1)), min_size=1, max_size=40))
def test_round_trip_to_cartesian_then_project(xy, samples) -> None:
    path = FrenetPath(xy)
    dmax = safe_offset(xy)
    s = np.array([a for a, _ in samples]) * path.length
    d = np.array([b for _, b in samples]) * dmax
    x, y = path.to_cartesian(s, d)
    s2, d2 = path.project(x, y)
    np.testing.assert_allclose(s2, s, atol=1e-7)
    np.testing.assert_allclose(d2, d, atol=1e-7)


@SETTINGS
@given(smooth_paths(), st.lists(st.tuples(st.floats(0, 1), st.floats(-1, 1)), min_size=1, max_size=40))
def test_round_trip_project_then_to_cartesian(xy, samples) -> None:
    path = FrenetPath(xy)
    dmax = safe_offset(xy)
    # points scattered near the path (perturbed polyline points)
    s0 = np.array([a for a, _ in samples]) * path.length
    x0, y0 = path.to_cartesian(s0, 0.0)
    ang = np.array([b for _, b in samples]) * math.pi
    px, py = x0 + 0.5 * dmax * np.cos(ang), y0 + 0.5 * dmax * np.sin(ang)
    s, d = path.project(px, py)
    x, y = path.to_cartesian(s, d)
    np.testing.assert_allclose(x, px, atol=1e-7)
    np.testing.assert_allclose(y, py, atol=1e-7)
    # the lateral offset is never larger than the distance to the nearest vertex
    dist_v = np.min(np.hypot(px[:, None] - xy[None, :, 0], py[:, None] - xy[None, :, 1]), axis=1)
    assert np.all(np.abs(d) <= dist_v + 1e-9)


@st.composite
def scenes(draw):
    f = st.floats(-40, 40)
    ang = st.floats(-math.pi, math.pi)
    v = st.floats(0, 18)
    ego = (draw(f), draw(f), draw(ang), draw(v))
    other = (draw(f), draw(f), draw(ang), draw(v))
    return np.array(ego), np.array(other)


@SETTINGS
@given(scenes(), st.floats(-math.pi, math.pi), st.floats(-1000, 1000), st.floats(-1000, 1000))
def test_straight_path_equals_cartesian(scene, theta, px, py) -> None:
    ego, other = scene
    direction = np.array([math.cos(theta), math.sin(theta)])
    start = np.array([px, py])
    path = FrenetPath(np.stack([start, start + 150.0 * direction, start + 300.0 * direction]))
    # a straight path is a rigid change of coordinates: the relative state must not change
    got = relative_state_frenet(ego, other, path)
    want = relative_state_cartesian(ego, other)
    np.testing.assert_allclose(got[..., [0, 1, 3, 4]], want[..., [0, 1, 3, 4]], atol=1e-8)
    assert abs(wrap_angle(got[2] - want[2])) < 1e-9
    assert -math.pi <= got[2] < math.pi


def rigid(states: np.ndarray, theta: float, tx: float, ty: float) -> np.ndarray:
    c, s = math.cos(theta), math.sin(theta)
    out = states.copy()
    out[..., 0] = c * states[..., 0] - s * states[..., 1] + tx
    out[..., 1] = s * states[..., 0] + c * states[..., 1] + ty
    out[..., 2] = wrap_angle(states[..., 2] + theta)
    return out


@SETTINGS
@given(scenes(), smooth_paths(), st.floats(-math.pi, math.pi), st.floats(-300, 300), st.floats(-300, 300))
def test_relative_states_invariant_under_rigid_motion(scene, xy, theta, tx, ty) -> None:
    ego, other = scene
    c, s = math.cos(theta), math.sin(theta)
    xy2 = np.stack([c * xy[:, 0] - s * xy[:, 1] + tx, s * xy[:, 0] + c * xy[:, 1] + ty], axis=1)
    a = relative_state_cartesian(ego, other)
    b = relative_state_cartesian(rigid(ego, theta, tx, ty), rigid(other, theta, tx, ty))
    np.testing.assert_allclose(b[[0, 1, 3, 4]], a[[0, 1, 3, 4]], atol=1e-7)
    assert abs(wrap_angle(b[2] - a[2])) < 1e-9
    # put the cars near the path so the Frenet frame is well defined
    p1, p2 = FrenetPath(xy), FrenetPath(xy2)
    e = ego.copy()
    o = other.copy()
    e[0], e[1] = p1.to_cartesian(0.3 * p1.length, 0.1 * ego[1] / 40 * safe_offset(xy))
    o[0], o[1] = p1.to_cartesian(0.7 * p1.length, 0.1 * other[1] / 40 * safe_offset(xy))
    fa = relative_state_frenet(e, o, p1)
    fb = relative_state_frenet(rigid(e, theta, tx, ty), rigid(o, theta, tx, ty), p2)
    np.testing.assert_allclose(fb[[0, 1, 3, 4]], fa[[0, 1, 3, 4]], atol=1e-6)
    assert abs(wrap_angle(fb[2] - fa[2])) < 1e-6


def test_relative_state_exact_and_vectorised() -> None:
    ego = np.array([10.0, 5.0, math.pi / 2, 4.0])
    other = np.array([8.0, 9.0, math.pi, 6.0])
    s = relative_state_cartesian(ego, other)
    # other is 4 m ahead (north) and 2 m to the left (west) of an ego facing north
    np.testing.assert_allclose(s, [4.0, 2.0, math.pi / 2, 4.0, 6.0], atol=1e-12)
    batch = relative_state_cartesian(np.stack([ego] * 3), np.stack([other] * 3))
    assert batch.shape == (3, 5)
    np.testing.assert_allclose(batch, np.stack([s] * 3))
    assert relative_state_cartesian(ego, np.stack([other] * 7)).shape == (7, 5)  # broadcast
    # psi_rel wraps to [-pi, pi)
    w = relative_state_cartesian([0, 0, 3.0, 1], [1, 0, -3.0, 1])[2]
    assert w == pytest.approx(2 * math.pi - 6.0)


def test_frenet_state_on_a_circle() -> None:
    r = 25.0
    th = np.linspace(0, math.pi / 2, 200)
    path = FrenetPath(np.stack([r * np.cos(th), r * np.sin(th)], 1))
    assert path.length == pytest.approx(r * math.pi / 2, rel=1e-4)
    mid = path.length / 2
    assert float(path.curvature(mid)) == pytest.approx(1 / r, rel=1e-3)
    assert float(path.heading(mid)) == pytest.approx(math.pi / 2 + math.pi / 4, abs=1e-3)
    # a car on the circle's inner lane (2 m left) moving tangentially: d = 2, relative heading 0
    ang = math.pi / 4
    car = np.array([(r - 2) * math.cos(ang), (r - 2) * math.sin(ang), ang + math.pi / 2, 7.0])
    f = to_frenet_state(car, path)
    assert f[0] == pytest.approx(r * ang, rel=1e-3)
    assert f[1] == pytest.approx(2.0, abs=1e-3)
    assert f[2] == pytest.approx(0.0, abs=1e-2)
    # two cars one behind the other on the curve look like a straight car-following scene
    a = np.array([r * math.cos(0.3), r * math.sin(0.3), 0.3 + math.pi / 2, 5.0])
    b = np.array([r * math.cos(0.5), r * math.sin(0.5), 0.5 + math.pi / 2, 6.0])
    rel = relative_state_frenet(a, b, path)
    np.testing.assert_allclose(rel, [r * 0.2, 0.0, 0.0, 5.0, 6.0], atol=2e-2)


def test_ends_extend_linearly() -> None:
    path = FrenetPath([[0, 0], [10, 0], [20, 5]])
    s, d = path.project(np.array([-5.0, 30.0]), np.array([1.0, 10.0]))
    assert s[0] == pytest.approx(-5.0) and d[0] == pytest.approx(1.0)
    assert s[1] > path.length
    x, y = path.to_cartesian(s, d)
    np.testing.assert_allclose([x[1], y[1]], [30.0, 10.0], atol=1e-9)
    assert float(path.curvature(-3.0)) == 0.0 and float(path.curvature(path.length + 3)) == 0.0
    assert float(path.heading(-3.0)) == 0.0


def test_continuity_across_a_vertex() -> None:
    # a sharp 60 degree left turn: the frame must not jump when a point moves past the vertex
    path = FrenetPath([[0, 0], [10, 0], [15, 5 * math.sqrt(3)]])
    xs = np.linspace(8, 12, 401)
    s, d = path.project(xs, np.full_like(xs, 1.5))  # inside the bend
    assert np.max(np.abs(np.diff(s))) < 0.05 and np.max(np.abs(np.diff(d))) < 0.05
    s, d = path.project(xs, np.full_like(xs, -1.5))  # outside
    assert np.max(np.abs(np.diff(s))) < 0.05 and np.max(np.abs(np.diff(d))) < 0.05
    h = path.heading(np.linspace(0, path.length, 500))
    assert np.max(np.abs(np.diff(h))) < 0.05


def test_bad_input() -> None:
    with pytest.raises(FrenetError):
        FrenetPath([[0, 0]])
    with pytest.raises(FrenetError):
        FrenetPath([[0, 0], [0, 0], [0, 0]])
    with pytest.raises(FrenetError):
        FrenetPath([[0, 0], [1, float("nan")]])
    with pytest.raises(FrenetError):
        FrenetPath(np.zeros((3, 3)))
    with pytest.raises(FrenetError, match="reverses"):
        FrenetPath([[0, 0], [10, 0], [0, 0.01]])
    p = FrenetPath([[0, 0], [1, 0], [1, 0], [2, 0]])  # repeated points are dropped
    assert p.points.shape == (3, 2)
    with pytest.raises(FrenetError):
        p.project(np.array([np.inf]), np.array([0.0]))
    with pytest.raises(FrenetError):
        relative_state_cartesian([0, 0, 0], [1, 1, 1, 1])
    with pytest.raises(FrenetError):
        relative_state_cartesian([0, 0, 0, float("nan")], [1, 1, 1, 1])


def test_project_many_points_in_blocks() -> None:
    th = np.linspace(0, 1.0, 3000)
    path = FrenetPath(np.stack([100 * np.cos(th), 100 * np.sin(th)], 1))
    s = np.linspace(0, path.length, 2000)
    x, y = path.to_cartesian(s, 1.0)
    s2, d2 = path.project(x, y)
    np.testing.assert_allclose(s2, s, atol=1e-7)
    np.testing.assert_allclose(d2, 1.0, atol=1e-7)


def test_robust_path_for_degenerate_predictions() -> None:
    # a standing car: all points equal -> straight frame along its heading, Frenet = Cartesian
    stand = FrenetPath.robust(np.full((20, 2), [5.0, -3.0]), psi_rad=0.7)
    ego = np.array([0.0, 0.0, 0.2, 4.0])
    other = np.array([5.0, -3.0, 0.7, 0.0])
    np.testing.assert_allclose(
        relative_state_frenet(ego, other, stand), relative_state_cartesian(ego, other), atol=1e-9
    )
    with pytest.raises(FrenetError):
        FrenetPath(np.full((20, 2), [5.0, -3.0]))
    # jitter and a reversal at the end are cleaned up; a good path is kept as it is
    rng = np.random.default_rng(0)
    xs = np.linspace(0, 20, 41)
    noisy = np.stack([xs, 0.01 * rng.standard_normal(41)], 1)
    noisy = np.vstack([noisy, [[19.0, 0.0], [18.0, 0.0]]])
    p = FrenetPath.robust(noisy, psi_rad=0.0)
    assert p.length == pytest.approx(20.0, abs=0.1)
    np.testing.assert_allclose(p.heading(np.linspace(0, 20, 9)), 0.0, atol=0.1)
    good = np.stack([xs, 0.05 * xs**1.5], 1)
    np.testing.assert_allclose(FrenetPath.robust(good, 0.0).points, FrenetPath(good).points)
    with pytest.raises(FrenetError):
        FrenetPath.robust(np.array([[0.0, np.nan]]), 0.0)
    with pytest.raises(FrenetError):
        FrenetPath.robust(np.zeros((3, 3)), 0.0)


def test_compiled_thinning_equals_the_python_loop() -> None:
    """FrenetPath.robust's point thinning (compiled) keeps exactly the points of the plain loop:
    jittery stops, sharp turns (cut there), spacing ties and real predicted-path shapes."""
    from nabrt.common.frenet import _thin, _thin_reference

    rng = np.random.default_rng(21)
    cases = [np.zeros((1, 2)), np.zeros((7, 2)), np.array([[0.0, 0], [1, 0], [2, 0], [2, 1], [1, 1.1]])]
    for _ in range(200):
        n = int(rng.integers(2, 160))
        step = rng.choice([0.01, 0.3, 1.0, 2.5])
        heading = np.cumsum(rng.normal(0.0, rng.choice([0.02, 0.3, 1.5]), size=n))
        xy = np.cumsum(step * np.stack([np.cos(heading), np.sin(heading)], 1), axis=0) + [3000.0, -1200.0]
        cases.append(xy)
    for xy in cases:
        for spacing, turn in ((1.0, 2.0), (0.25, 2.0), (0.5, 0.3)):
            assert np.array_equal(
                _thin(np.ascontiguousarray(xy), spacing, turn), _thin_reference(xy, spacing, turn)
            )
    assert _thin_reference(cases[2], 0.5, 2.0).tolist() == [0, 1, 2, 3, 4]  # right angles: kept
    assert _thin_reference(cases[2], 0.5, 1.5).tolist() == [0, 1, 2]  # a turn sharper: cut there


def _numpy_project(path: FrenetPath, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The numpy definition of ``project`` (``_project_block`` on every query at once)."""
    return path._project_block(np.asarray(x, np.float64).ravel(), np.asarray(y, np.float64).ravel())


@SETTINGS
@given(
    xy=smooth_paths(),
    seed=st.integers(0, 2**31 - 1),
    spread=st.sampled_from([0.5, 5.0, 40.0, 400.0]),
)
def test_compiled_projection_equals_the_numpy_blocks(xy, seed, spread) -> None:
    """``project`` (compiled) gives the numpy blocks' bits for points near, far, beside a bend and
    beyond both ends of random paths (the fallback to the nearest point included)."""
    from nabrt.common import frenet

    if frenet._project_compiled is None:
        pytest.skip("numba missing: project() runs the numpy blocks themselves")
    path = FrenetPath(xy)
    g = np.random.default_rng(seed)
    pts = path.points
    base = pts[g.integers(0, len(pts), 64)]
    q = base + g.normal(0.0, spread, base.shape)
    s1, d1 = path.project(q[:, 0], q[:, 1])
    s2, d2 = _numpy_project(path, q[:, 0], q[:, 1])
    np.testing.assert_array_equal(s1, s2)
    np.testing.assert_array_equal(d1, d2)


def test_compiled_projection_fallback_and_tight_bends() -> None:
    from nabrt.common import frenet

    if frenet._project_compiled is None:
        pytest.skip("numba missing")
    # a hairpin-like polyline: points inside the bend have no strip that contains them
    xy = np.array([[0, 0], [10, 0], [12, 3], [11, 6], [5, 7], [0, 9]], dtype=float)
    path = FrenetPath(xy)
    g = np.random.default_rng(1)
    q = g.uniform(-15, 25, (4000, 2))
    s1, d1 = path.project(q[:, 0], q[:, 1])
    s2, d2 = _numpy_project(path, q[:, 0], q[:, 1])
    np.testing.assert_array_equal(s1, s2)
    np.testing.assert_array_equal(d1, d2)


@SETTINGS
@given(xy=smooth_paths(), seed=st.integers(0, 2**31 - 1))
def test_relative_state_of_many_egos_equals_one_at_a_time(xy, seed) -> None:
    """The arbiter's call (N egos, one other, one projection for all) equals projecting each row
    alone, bit for bit."""
    path = FrenetPath(xy)
    g = np.random.default_rng(seed)
    pts = path.points
    n = int(g.integers(1, 9))
    egos = np.column_stack(
        [pts[g.integers(0, len(pts), n)] + g.normal(0, 3, (n, 2)), g.uniform(-4, 4, n), g.uniform(0, 15, n)]
    )
    other = np.concatenate([pts[0] + g.normal(0, 1, 2), [0.3, 7.0]])
    many = relative_state_frenet(egos, other, path)
    for i in range(n):
        one = relative_state_cartesian(to_frenet_state(egos[i], path), to_frenet_state(other, path))
        np.testing.assert_array_equal(many[i], one)


def test_unwrap_shortcut_equals_numpy() -> None:
    from nabrt.common.frenet import _unwrap

    g = np.random.default_rng(2)
    for scale in (0.01, 0.5, 2.0, 5.0):
        for n in (1, 2, 3, 17):
            psi = wrap_angle(np.cumsum(g.normal(0, scale, n)))
            psi[g.random(n) < 0.1] = -0.0
            np.testing.assert_array_equal(_unwrap(psi), np.unwrap(psi))
            assert np.array_equal(np.signbit(_unwrap(psi)), np.signbit(np.unwrap(psi)))


def _random_groups(g: np.random.Generator, n: int) -> list:
    """Prediction-like groups: smooth paths, stationary ones, jitter, sharp turns, repeated points,
    a non-finite value, a wrong shape."""
    groups = []
    for k in range(n):
        t = np.arange(31) * 0.1
        v = float(g.choice([0.0, 0.05, 0.5, 3.0, 12.0]))
        psi = float(g.uniform(-np.pi, np.pi))
        turn = float(g.normal(0, 0.3))
        ang = psi + turn * t
        xy = np.cumsum(np.stack([v * 0.1 * np.cos(ang), v * 0.1 * np.sin(ang)], -1), axis=0)
        xy += g.normal(0, 50, 2) + g.normal(0, float(g.choice([0.0, 0.01, 0.2])), xy.shape)
        kind = k % 9
        if kind == 1:
            xy[10:] = xy[10]  # stops
        elif kind == 2:
            xy[15:] = xy[15] - (xy[15:] - xy[15])  # turns back
        elif kind == 3:
            xy[5] = np.nan
        m = int(g.integers(1, 5))
        egos = np.column_stack([xy[0] + g.normal(0, 8, (m, 2)), g.uniform(-4, 4, m), g.uniform(0, 15, m)])
        other = (float(xy[0, 0]) if np.isfinite(xy[0, 0]) else 0.0, float(xy[0, 1]), psi, v)
        if kind == 4:
            egos = egos[:, :3]  # malformed
        groups.append((xy, psi, egos, other))
    return groups


def test_batched_prediction_frames_equal_one_group_at_a_time() -> None:
    """``relative_states_in_prediction_frames`` gives each group what ``prediction_frame`` +
    ``relative_state_frenet`` give it alone: the same bits, or the same exception type."""
    from nabrt.common import frenet

    g = np.random.default_rng(11)
    groups = _random_groups(g, 300)
    calls = []
    real_one = frenet._one_group

    def counting(*grp):
        calls.append(1)
        return real_one(*grp)

    frenet._one_group = counting
    try:
        got = frenet.relative_states_in_prediction_frames(groups)
    finally:
        frenet._one_group = real_one
    assert len(calls) < len(groups) // 2, "the batched path was hardly used"
    n_err = 0
    for grp, res in zip(groups, got):
        want = real_one(*grp)
        if isinstance(want, Exception):
            n_err += 1
            assert type(res) is type(want)
        else:
            assert isinstance(res, np.ndarray)
            np.testing.assert_array_equal(res, want)
    assert n_err > 0
