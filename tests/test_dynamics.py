"""Property tests of common/dynamics.py: closed-form optima against brute force, derivatives
against finite differences, numpy against torch."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from nabrt.common.config import load_config
from nabrt.common.dynamics import (
    HumanBounds,
    RobotLimits,
    beta_from_delta,
    beta_max_at,
    delta_from_beta,
    hamiltonian,
    human_bounds_full,
    optimal_control,
    partial_max_magnitudes,
    relative_dynamics,
    robot_limits_from_config,
    state_jacobian,
    steering_max,
    worst_disturbance,
)

CFG = load_config(env={})
CAR = CFG.car
LIM = robot_limits_from_config(CFG)
HUM = human_bounds_full(CFG)
VMAX = CFG.limits.v_max_mps


def _states(rng: np.random.Generator, n: int) -> np.ndarray:
    return np.stack(
        [
            rng.uniform(-15, 15, n),
            rng.uniform(-10, 10, n),
            rng.uniform(-math.pi, math.pi, n),
            rng.uniform(0.5, 17.5, n),
            rng.uniform(0.5, 17.5, n),
        ],
        -1,
    )


def _control_samples(lim: RobotLimits, hum: HumanBounds, n_delta: int = 801):
    a_r = np.linspace(lim.a_lo_mps2, lim.a_hi_mps2, 5)
    delta = np.linspace(-lim.delta_max_rad, lim.delta_max_rad, n_delta)
    U = np.stack(np.meshgrid(a_r, delta, indexing="ij"), -1).reshape(-1, 2)
    a_h = np.linspace(hum.a_lo_mps2, hum.a_hi_mps2, 5)
    om = np.linspace(hum.omega_lo_radps, hum.omega_hi_radps, 5)
    D = np.stack(np.meshgrid(a_h, om, indexing="ij"), -1).reshape(-1, 2)
    return U, D


def _at_state(U: np.ndarray, s_i: np.ndarray, lim: RobotLimits = LIM) -> np.ndarray:
    """The sampled robot controls with steering rescaled into the bound at this state's speed
    (the lateral-acceleration limit makes it speed-dependent)."""
    d_max = float(delta_from_beta(beta_max_at(np.float64(s_i[3]), lim, CAR), CAR.l_r_m, CAR.l_f_m))
    out = U.copy()
    out[:, 1] *= d_max / lim.delta_max_rad if lim.delta_max_rad > 0 else 0.0
    return out


def _brute_hamiltonian(s, p, U0, D):
    """max over sampled u of min over sampled d of p·f, for each state."""
    out = np.empty(len(s))
    for i in range(len(s)):
        U = _at_state(U0, s[i])
        si = np.broadcast_to(s[i], (len(U), len(D), 5))
        f = relative_dynamics(
            si,
            np.broadcast_to(U[:, None, :], si.shape[:2] + (2,)),
            np.broadcast_to(D[None, :, :], si.shape[:2] + (2,)),
            CAR,
        )
        val = f @ p[i]
        out[i] = val.min(axis=1).max()
    return out


def test_beta_delta_round_trip():
    d = np.linspace(-0.49, 0.49, 101)
    b = beta_from_delta(d, CAR.l_r_m, CAR.l_f_m)
    assert np.allclose(delta_from_beta(b, CAR.l_r_m, CAR.l_f_m), d, atol=1e-12)
    assert np.all(np.diff(b) > 0)
    assert abs(beta_from_delta(0.497, 1.738, 1.058) - 0.325) < 2e-3  # Li et al.'s |beta_r| <= 0.325


def test_steering_max_against_dense_search():
    rng = np.random.default_rng(1)
    A, B = rng.normal(size=(2, 1500)) * rng.uniform(0.01, 10, size=(2, 1500))
    for bm in (0.05, 0.325, 1.0, 1.5):
        beta = np.linspace(-bm, bm, 4001)
        brute = (A[:, None] * np.sin(beta) + B[:, None] * np.cos(beta)).max(axis=1)
        value, arg = steering_max(A, B, bm)
        assert np.all(value >= brute - 1e-9)
        assert np.allclose(value, brute, atol=1e-6 * (np.abs(A) + np.abs(B)).max())
        assert np.allclose(A * np.sin(arg) + B * np.cos(arg), value, atol=1e-9)
        assert np.all(np.abs(arg) <= bm + 1e-12)


@pytest.mark.parametrize("seed", [0, 1])
def test_hamiltonian_matches_brute_force(seed):
    rng = np.random.default_rng(seed)
    s = _states(rng, 60)
    p = rng.normal(size=(60, 5))
    p[:10, 0] = 0.0  # degenerate costates are included
    p[10:20, 4] = 0.0
    U, D = _control_samples(LIM, HUM)
    brute = _brute_hamiltonian(s, p, U, D)
    h = hamiltonian(s, p, LIM, HUM, CAR)
    scale = np.abs(p).sum(axis=1) * 20
    assert np.all(h >= brute - 1e-9 * scale)  # closed form is never beaten by a sample
    assert np.all(h - brute <= 2e-4 * scale)  # and the samples come close to it
    u = optimal_control(s, p, LIM, CAR)
    d = worst_disturbance(s, p, HUM)
    f = relative_dynamics(s, u, d, CAR)
    assert np.allclose(np.einsum("ni,ni->n", f, p), h, atol=1e-9 * scale.max())
    assert np.all(np.abs(u[:, 1]) <= LIM.delta_max_rad + 1e-12)
    assert np.all((u[:, 0] >= LIM.a_lo_mps2) & (u[:, 0] <= LIM.a_hi_mps2))


def test_optimal_pair_is_a_saddle():
    """No sampled robot control does better against d*, no sampled human control does worse against u*."""
    rng = np.random.default_rng(3)
    s = _states(rng, 40)
    p = rng.normal(size=(40, 5))
    U, D = _control_samples(LIM, HUM, n_delta=201)
    u = optimal_control(s, p, LIM, CAR)
    d = worst_disturbance(s, p, HUM)
    h = hamiltonian(s, p, LIM, HUM, CAR)
    for i in range(len(s)):
        Ui = _at_state(U, s[i])
        fu = relative_dynamics(
            np.broadcast_to(s[i], (len(U), 5)), Ui, np.broadcast_to(d[i], (len(U), 2)), CAR
        )
        fd = relative_dynamics(np.broadcast_to(s[i], (len(D), 5)), np.broadcast_to(u[i], (len(D), 2)), D, CAR)
        assert (fu @ p[i]).max() <= h[i] + 1e-9
        assert (fd @ p[i]).min() >= h[i] - 1e-9


def test_state_jacobian_matches_finite_differences():
    rng = np.random.default_rng(4)
    s = _states(rng, 50)
    u = np.stack([rng.uniform(-5, 3, 50), rng.uniform(-0.49, 0.49, 50)], -1)
    d = np.stack([rng.uniform(-5, 3, 50), rng.uniform(-0.5, 0.5, 50)], -1)
    J = state_jacobian(s, u, d, CAR)
    eps = 1e-6
    for k in range(5):
        e = np.zeros(5)
        e[k] = eps
        fd = (relative_dynamics(s + e, u, d, CAR) - relative_dynamics(s - e, u, d, CAR)) / (2 * eps)
        assert np.allclose(J[..., :, k], fd, atol=1e-6)


def test_hamiltonian_costate_derivative_is_the_optimal_flow():
    """Envelope theorem: dH/dp = f(s, u*, d*) where the optimum is unique (checked by finite differences)."""
    rng = np.random.default_rng(5)
    s = _states(rng, 200)
    p = rng.normal(size=(200, 5))
    p[:, [2, 3, 4]] += np.sign(p[:, [2, 3, 4]]) * 0.1  # away from the bang-bang switching surfaces
    f = relative_dynamics(s, optimal_control(s, p, LIM, CAR), worst_disturbance(s, p, HUM), CAR)
    eps = 1e-6
    for k in range(5):
        e = np.zeros(5)
        e[k] = eps
        g = (hamiltonian(s, p + e, LIM, HUM, CAR) - hamiltonian(s, p - e, LIM, HUM, CAR)) / (2 * eps)
        assert np.allclose(g, f[:, k], atol=1e-5)


def test_partial_max_magnitudes_bound_every_control_tightly():
    rng = np.random.default_rng(6)
    s = _states(rng, 100)
    U, D = _control_samples(LIM, HUM, n_delta=2001)
    alpha = partial_max_magnitudes(s, LIM, HUM, CAR)
    for i in range(len(s)):
        si = np.broadcast_to(s[i], (len(U), len(D), 5))
        Ui = _at_state(U, s[i])
        f = relative_dynamics(
            si,
            np.broadcast_to(Ui[:, None, :], si.shape[:2] + (2,)),
            np.broadcast_to(D[None, :, :], si.shape[:2] + (2,)),
            CAR,
        )
        m = np.abs(f).reshape(-1, 5).max(axis=0)
        assert np.all(alpha[i] >= m - 1e-9)
        assert np.all(alpha[i] - m <= 1e-3 * (1 + m))


def test_speed_saturation_keeps_speeds_in_the_box():
    s = np.array([[1.0, 2.0, 0.3, VMAX, 0.0], [1.0, 2.0, 0.3, 0.0, VMAX]])
    p = np.array([[0.0, 0.0, 0.0, 1.0, 1.0], [0.0, 0.0, 0.0, -1.0, -1.0]])
    u = optimal_control(s, p, LIM, CAR, v_max_mps=VMAX)
    d = worst_disturbance(s, p, HUM, v_max_mps=VMAX)
    f = relative_dynamics(s, u, d, CAR, v_max_mps=VMAX)
    assert f[0, 3] <= 0 and f[1, 3] >= 0 and f[0, 4] >= 0 and f[1, 4] <= 0
    h = hamiltonian(s, p, LIM, HUM, CAR, v_max_mps=VMAX)
    assert np.allclose(h, np.einsum("ni,ni->n", f, p))
    assert h[0] == pytest.approx(VMAX * (-1.0 * math.cos(0) * 0) + 0.0 + 0.0, abs=10)  # finite
    # robot at v_max wanting to accelerate gets 0; human at 0 wanting to slow gets 0.
    assert u[0, 0] == 0.0 and d[0, 0] == 0.0


@settings(max_examples=50, deadline=None)
@given(st.lists(st.floats(-20, 20), min_size=10, max_size=10))
def test_torch_matches_numpy(vals):
    s = np.array([vals[0], vals[1], vals[2] / 6, abs(vals[3]), abs(vals[4])], dtype=np.float64)[None]
    p = np.array(vals[5:10], dtype=np.float64)[None]
    st_, pt = torch.from_numpy(s), torch.from_numpy(p)
    for fn in (
        lambda a, b: hamiltonian(a, b, LIM, HUM, CAR, VMAX),
        lambda a, b: optimal_control(a, b, LIM, CAR, VMAX),
        lambda a, b: worst_disturbance(a, b, HUM, VMAX),
        lambda a, b: partial_max_magnitudes(a, LIM, HUM, CAR, VMAX),
    ):
        assert np.allclose(fn(st_, pt).numpy(), fn(s, p), atol=1e-9)


def test_bad_limits_are_refused():
    with pytest.raises(ValueError):
        RobotLimits(1.0, -1.0, 0.3)
    with pytest.raises(ValueError):
        RobotLimits(-1.0, 1.0, 2.0)
    with pytest.raises(ValueError):
        HumanBounds(0.0, 1.0, 0.5, -0.5)


def test_lateral_acceleration_limit_bounds_the_optimal_steering():
    """|v_r^2 sin(beta)/l_r| <= a_lat_max for the optimal control; a_lat_max = 0 is the plain model."""
    rng = np.random.default_rng(7)
    s = _states(rng, 500)
    p = rng.normal(size=(500, 5))
    u = optimal_control(s, p, LIM, CAR)
    beta = beta_from_delta(u[:, 1], CAR.l_r_m, CAR.l_f_m)
    a_lat = s[:, 3] ** 2 * np.abs(np.sin(beta)) / CAR.l_r_m
    assert LIM.a_lat_max_mps2 > 0
    assert np.all(a_lat <= LIM.a_lat_max_mps2 + 1e-9)
    plain = RobotLimits(LIM.a_lo_mps2, LIM.a_hi_mps2, LIM.delta_max_rad)
    bm = beta_max_at(s[:, 3], plain, CAR)
    assert np.allclose(bm, beta_from_delta(LIM.delta_max_rad, CAR.l_r_m, CAR.l_f_m))
    # at walking pace the steering limit binds, at speed the friction limit
    slow, fast = beta_max_at(np.array([1.0, 15.0]), LIM, CAR)
    assert slow == pytest.approx(beta_from_delta(LIM.delta_max_rad, CAR.l_r_m, CAR.l_f_m))
    assert math.sin(fast) == pytest.approx(LIM.a_lat_max_mps2 * CAR.l_r_m / 15.0**2)
