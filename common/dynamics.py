"""Relative dynamics of a robot (bicycle model) and a human car (extended unicycle), paper eq. 3.

State s = (x_rel, y_rel, psi_rel, v_r, v_h), robot control u = (a_r, delta_f), human control
(the disturbance) d = (a_h, omega_h)::

    dx   =  v_r*y/l_r*sin(b) + v_h*cos(psi) - v_r*cos(b)
    dy   = -v_r*x/l_r*sin(b) + v_h*sin(psi) - v_r*sin(b)
    dpsi =  omega_h - v_r/l_r*sin(b)
    dv_r =  a_r
    dv_h =  a_h,           b = beta_r = atan(l_r/(l_r+l_f) * tan(delta_f)).

Every function takes numpy arrays or torch tensors (vectorised over leading axes) and returns the
same kind. The HJ solver and the safety controller share the closed-form optima below, so that
the control the monitor applies is exactly the one its BRT assumed.

Closed form of the steering optimum: the terms in beta are v_r*(A*sin(b) + B*cos(b)) with
A = (p1*y - p2*x - p3)/l_r - p2 and B = -p1, i.e. v_r*R*cos(b - phi) with phi = atan2(A, B).
On |b| <= b_max < pi/2 its maximum is at b = phi when phi lies inside (B > 0 and
|A| <= B*tan(b_max)), value R = hypot(A, B); otherwise at the end b_max*sign(A), value
B*cos(b_max) + |A|*sin(b_max). This is exact (the only interior critical points are phi, the
maximum, and phi + pi, the minimum) and needs no trigonometry per state.

Speeds are saturated at the box [0, v_max] (docs/DESIGN.md §1.1): at v >= v_max an acceleration acts as
min(a, 0), at v <= 0 as max(a, 0), so a speed never leaves the box. Pass ``v_max_mps`` to apply it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

if TYPE_CHECKING:
    from nabrt.common.config import Config

__all__ = [
    "RobotLimits",
    "HumanBounds",
    "beta_from_delta",
    "delta_from_beta",
    "robot_limits_from_config",
    "human_bounds_full",
    "relative_dynamics",
    "state_jacobian",
    "saturated_accel_bounds",
    "optimal_control",
    "worst_disturbance",
    "hamiltonian",
    "steering_max",
    "steering_value",
    "beta_max",
    "beta_max_at",
    "partial_max_magnitudes",
]


@dataclass(frozen=True)
class RobotLimits:
    """Robot control box: a_r in [a_lo, a_hi] m/s^2, |delta_f| <= delta_max rad.

    ``a_lat_max_mps2`` > 0 also bounds the lateral acceleration v_r^2 sin(beta)/l_r of the
    kinematic bicycle (a friction limit): |sin beta| <= a_lat_max*l_r/v_r^2, so the steering bound
    shrinks with speed. Without it the model lets the robot swerve at 1.8 rad/s at 10 m/s (about
    18 m/s^2 laterally), which no car can, and the BRT then says almost every state is escapable.
    0 disables it (the plain model of the paper and of the hj_reachability cross-checks).
    """

    a_lo_mps2: float
    a_hi_mps2: float
    delta_max_rad: float
    a_lat_max_mps2: float = 0.0

    def __post_init__(self) -> None:
        if not (self.a_lo_mps2 <= self.a_hi_mps2):
            raise ValueError(
                f"robot acceleration bound must be ordered, got [{self.a_lo_mps2}, {self.a_hi_mps2}]"
            )
        if not (0.0 <= self.delta_max_rad < math.pi / 2):
            raise ValueError(f"delta_max_rad must be in [0, pi/2), got {self.delta_max_rad}")
        if not (self.a_lat_max_mps2 >= 0.0 and math.isfinite(self.a_lat_max_mps2)):
            raise ValueError(f"a_lat_max_mps2 must be finite and >= 0, got {self.a_lat_max_mps2}")


@dataclass(frozen=True)
class HumanBounds:
    """Human control box: a_h in [a_lo, a_hi] m/s^2, omega_h in [omega_lo, omega_hi] rad/s."""

    a_lo_mps2: float
    a_hi_mps2: float
    omega_lo_radps: float
    omega_hi_radps: float

    def __post_init__(self) -> None:
        if not (self.a_lo_mps2 <= self.a_hi_mps2 and self.omega_lo_radps <= self.omega_hi_radps):
            raise ValueError(f"human bounds must be ordered, got {self}")

    @classmethod
    def symmetric(cls, a_lo: float, a_hi: float, omega_max: float) -> HumanBounds:
        return cls(float(a_lo), float(a_hi), -float(omega_max), float(omega_max))


def _is_torch(x: Any) -> bool:
    return type(x).__module__.startswith("torch")


def _xp(x: Any):
    if _is_torch(x):
        import torch

        return torch
    return np


def beta_from_delta(delta_f: Any, l_r: float, l_f: float) -> Any:
    """Slip angle at the centre of mass, beta = atan(l_r/(l_r+l_f) * tan(delta_f))."""
    xp = _xp(delta_f) if not isinstance(delta_f, (int, float)) else np
    return xp.arctan(l_r / (l_r + l_f) * xp.tan(delta_f))


def delta_from_beta(beta: Any, l_r: float, l_f: float) -> Any:
    """Inverse of :func:`beta_from_delta` (monotone on |delta| < pi/2)."""
    xp = _xp(beta) if not isinstance(beta, (int, float)) else np
    return xp.arctan((l_r + l_f) / l_r * xp.tan(beta))


def robot_limits_from_config(cfg: Config) -> RobotLimits:
    """The robot's control box from ``limits.*``."""
    lo, hi = cfg.limits.a_r_mps2
    return RobotLimits(
        float(lo), float(hi), float(cfg.limits.delta_f_max_rad), float(cfg.limits.a_lat_max_mps2)
    )


def human_bounds_full(cfg: Config) -> HumanBounds:
    """The full human bound (``limits.a_h_mps2``, ``|omega_h| <= limits.omega_h_max_radps``)."""
    lo, hi = cfg.limits.a_h_mps2
    return HumanBounds.symmetric(lo, hi, cfg.limits.omega_h_max_radps)


def _car_lengths(car: Any) -> tuple[float, float]:
    if hasattr(car, "l_r_m"):
        return float(car.l_r_m), float(car.l_f_m)
    l_r, l_f = car
    return float(l_r), float(l_f)


def saturated_accel_bounds(v: Any, lo: Any, hi: Any, v_max_mps: float | None) -> tuple[Any, Any]:
    """Per-state acceleration interval after saturation at the speed box [0, v_max]."""
    xp = _xp(v)
    lo_a = xp.zeros_like(v) + lo
    hi_a = xp.zeros_like(v) + hi
    if v_max_mps is None:
        return lo_a, hi_a
    top = v >= v_max_mps
    bottom = v <= 0.0
    lo_a = xp.where(top, xp.clip(lo_a, None, 0.0), lo_a)
    hi_a = xp.where(top, xp.clip(hi_a, None, 0.0), hi_a)
    lo_a = xp.where(bottom, xp.clip(lo_a, 0.0, None), lo_a)
    hi_a = xp.where(bottom, xp.clip(hi_a, 0.0, None), hi_a)
    return lo_a, hi_a


def relative_dynamics(s: Any, u: Any, d: Any, car: Any, v_max_mps: float | None = None) -> Any:
    """ds/dt for states (...,5), robot controls (...,2) = (a_r, delta_f), human (...,2) = (a_h, omega_h).

    ``car`` is a ``CarConfig`` (or ``(l_r, l_f)``). With ``v_max_mps`` the accelerations are
    saturated at the speed box.
    """
    xp = _xp(s)
    l_r, l_f = _car_lengths(car)
    x, y, psi, vr, vh = (s[..., i] for i in range(5))
    a_r, delta = u[..., 0], u[..., 1]
    a_h, om = d[..., 0], d[..., 1]
    b = beta_from_delta(delta, l_r, l_f)
    sb, cb = xp.sin(b), xp.cos(b)
    if v_max_mps is not None:
        a_r = xp.where(vr >= v_max_mps, xp.clip(a_r, None, 0.0), a_r)
        a_r = xp.where(vr <= 0.0, xp.clip(a_r, 0.0, None), a_r)
        a_h = xp.where(vh >= v_max_mps, xp.clip(a_h, None, 0.0), a_h)
        a_h = xp.where(vh <= 0.0, xp.clip(a_h, 0.0, None), a_h)
    dx = vr * y / l_r * sb + vh * xp.cos(psi) - vr * cb
    dy = -vr * x / l_r * sb + vh * xp.sin(psi) - vr * sb
    dpsi = om - vr / l_r * sb
    return xp.stack([dx, dy, dpsi, a_r + 0.0 * x, a_h + 0.0 * x], -1)


def state_jacobian(s: Any, u: Any, d: Any, car: Any) -> Any:
    """d f / d s, shape (...,5,5) (no saturation: the derivative inside the speed box)."""
    xp = _xp(s)
    l_r, l_f = _car_lengths(car)
    x, y, psi, vr, vh = (s[..., i] for i in range(5))
    b = beta_from_delta(u[..., 1], l_r, l_f)
    sb, cb = xp.sin(b), xp.cos(b)
    z = 0.0 * x
    rows = [
        [z, vr / l_r * sb, -vh * xp.sin(psi), y / l_r * sb - cb, xp.cos(psi) + z],
        [-vr / l_r * sb, z, vh * xp.cos(psi), -x / l_r * sb - sb, xp.sin(psi) + z],
        [z, z, z, -sb / l_r + z, z],
        [z, z, z, z, z],
        [z, z, z, z, z],
    ]
    return xp.stack([xp.stack(r, -1) for r in rows], -2)


def beta_max(limits: RobotLimits, car: Any) -> float:
    """Largest slip angle the steering limit allows."""
    l_r, l_f = _car_lengths(car)
    return _beta_max(limits, l_r, l_f)


def _beta_max(limits: RobotLimits, l_r: float, l_f: float) -> float:
    return float(math.atan(l_r / (l_r + l_f) * math.tan(limits.delta_max_rad)))


def beta_max_at(v_r: Any, limits: RobotLimits, car: Any) -> Any:
    """Slip-angle bound at robot speed ``v_r`` (array like ``v_r``): the steering limit, tightened by
    the lateral-acceleration limit |v_r^2 sin(beta)/l_r| <= a_lat_max where that is set."""
    l_r, l_f = _car_lengths(car)
    bm = _beta_max(limits, l_r, l_f)
    xp = _xp(v_r)
    if limits.a_lat_max_mps2 <= 0.0:
        return xp.zeros_like(v_r) + bm
    v2 = v_r * v_r
    cap = limits.a_lat_max_mps2 * l_r / xp.where(v2 > 1e-12, v2, xp.ones_like(v2) * 1e-12)
    sin_b = xp.where(cap < math.sin(bm), cap, xp.zeros_like(cap) + math.sin(bm))
    return xp.arcsin(sin_b)


def _trig(bm: Any) -> tuple[Any, Any, Any]:
    if isinstance(bm, (int, float)):
        return math.sin(bm), math.cos(bm), math.tan(bm)
    xp = _xp(bm)
    return xp.sin(bm), xp.cos(bm), xp.tan(bm)


def steering_max(A: Any, B: Any, beta_max: Any) -> tuple[Any, Any]:
    """(max, argmax) over |beta| <= beta_max of A*sin(beta) + B*cos(beta), exactly (module docstring).

    ``beta_max`` is a scalar or an array broadcasting with ``A`` (a speed-dependent bound)."""
    xp = _xp(A)
    sm, cm, tm = _trig(beta_max)
    absA = xp.abs(A)
    inside = (B > 0) & (absA <= B * tm)
    interior = xp.sqrt(A * A + B * B)
    edge = B * cm + absA * sm
    value = xp.where(inside, interior, edge)
    sign = xp.where(A >= 0, xp.ones_like(A), -xp.ones_like(A))
    b_int = xp.arctan2(A, xp.where(inside, B, xp.ones_like(B)))
    beta = xp.where(inside, b_int, beta_max * sign)
    return value, beta


def steering_value(A: Any, B: Any, beta_max: Any) -> Any:
    """max over |beta| <= beta_max of A*sin(beta) + B*cos(beta) (value only; the solver's hot path)."""
    xp = _xp(A)
    sm, cm, tm = _trig(beta_max)
    absA = xp.abs(A)
    inside = (B > 0) & (absA <= B * tm)
    return xp.where(inside, xp.sqrt(A * A + B * B), B * cm + absA * sm)


def _steer_coeffs(s: Any, p: Any, l_r: float) -> tuple[Any, Any]:
    x, y = s[..., 0], s[..., 1]
    p1, p2, p3 = p[..., 0], p[..., 1], p[..., 2]
    A = (p1 * y - p2 * x - p3) / l_r - p2
    B = -p1
    return A, B


def optimal_control(s: Any, grad: Any, limits: RobotLimits, car: Any, v_max_mps: float | None = None) -> Any:
    """The robot control (a_r, delta_f) maximising grad·f at each state, shape (...,2).

    Ties (a zero costate component) pick the upper acceleration bound. With ``v_max_mps`` the
    returned acceleration is the saturated one the speed box lets act.
    """
    xp = _xp(s)
    l_r, l_f = _car_lengths(car)
    A, B = _steer_coeffs(s, grad, l_r)
    _, beta = steering_max(A, B, beta_max_at(s[..., 3], limits, car))
    lo, hi = saturated_accel_bounds(s[..., 3], limits.a_lo_mps2, limits.a_hi_mps2, v_max_mps)
    p4 = grad[..., 3]
    a = xp.where(p4 >= 0, xp.zeros_like(p4) + hi, xp.zeros_like(p4) + lo)
    return xp.stack([a, delta_from_beta(beta, l_r, l_f)], -1)


def worst_disturbance(s: Any, grad: Any, bounds: HumanBounds, v_max_mps: float | None = None) -> Any:
    """The human control (a_h, omega_h) minimising grad·f at each state, shape (...,2)."""
    xp = _xp(s)
    lo, hi = saturated_accel_bounds(s[..., 4], bounds.a_lo_mps2, bounds.a_hi_mps2, v_max_mps)
    p3, p5 = grad[..., 2], grad[..., 4]
    z = xp.zeros_like(p5)
    a = xp.where(p5 >= 0, z + lo, z + hi)
    om = xp.where(p3 >= 0, z + bounds.omega_lo_radps, z + bounds.omega_hi_radps)
    return xp.stack([a, om], -1)


def hamiltonian(
    s: Any, grad: Any, limits: RobotLimits, bounds: HumanBounds, car: Any, v_max_mps: float | None = None
) -> Any:
    """H(s, p) = max_u min_d p·f(s, u, d) (separable, so max-min = min-max), shape (...)."""
    xp = _xp(s)
    l_r, l_f = _car_lengths(car)
    psi, vr, vh = s[..., 2], s[..., 3], s[..., 4]
    p1, p2, p3, p4, p5 = (grad[..., i] for i in range(5))
    A, B = _steer_coeffs(s, grad, l_r)
    steer = steering_value(A, B, beta_max_at(vr, limits, car))
    rlo, rhi = saturated_accel_bounds(vr, limits.a_lo_mps2, limits.a_hi_mps2, v_max_mps)
    hlo, hhi = saturated_accel_bounds(vh, bounds.a_lo_mps2, bounds.a_hi_mps2, v_max_mps)
    zero = 0.0
    robot_a = rhi * xp.clip(p4, zero, None) + rlo * xp.clip(p4, None, zero)
    human_a = hlo * xp.clip(p5, zero, None) + hhi * xp.clip(p5, None, zero)
    human_om = bounds.omega_lo_radps * xp.clip(p3, zero, None) + bounds.omega_hi_radps * xp.clip(
        p3, None, zero
    )
    return vh * (p1 * xp.cos(psi) + p2 * xp.sin(psi)) + vr * steer + robot_a + human_a + human_om


def partial_max_magnitudes(
    s: Any, limits: RobotLimits, bounds: HumanBounds, car: Any, v_max_mps: float | None = None
) -> Any:
    """Per state, max over all controls of |f_i| (...,5): the local Lax–Friedrichs coefficients.

    Exact for every component (the maximum is attained): each f_i is a sum of a term that sweeps an
    interval as the controls sweep their box and a fixed term, so max |f_i| is the larger magnitude
    at the interval's two ends; the dx interval follows from the steering closed form.
    """
    xp = _xp(s)
    l_r, l_f = _car_lengths(car)
    x, y, psi, vr, vh = (s[..., i] for i in range(5))
    bm = beta_max_at(vr, limits, car)
    sm, cm, _ = _trig(bm)
    # v_r*(c*sin(b) - cos(b)), c = y/l_r, sweeps [v_r*g_min, v_r*g_max] as b sweeps the range:
    # g_max at an end (|c|*sin(b_max) - cos(b_max)); g_min = -hypot(1, c) at b = -atan(c) if that is
    # inside, else the other end.
    c = xp.abs(y) / l_r
    g_min = xp.where(xp.arctan(c) <= bm, -xp.sqrt(1 + c * c), -c * sm - cm)
    g_max = c * sm - cm
    hx = vh * xp.cos(psi)
    ax = (
        xp.maximum(xp.abs(vr * g_min + hx), xp.abs(vr * g_max + hx))
        if xp is np
        else xp.where(
            xp.abs(vr * g_min + hx) > xp.abs(vr * g_max + hx),
            xp.abs(vr * g_min + hx),
            xp.abs(vr * g_max + hx),
        )
    )
    # dy: -v_r*(x/l_r + 1)*sin(b) sweeps a symmetric interval.
    ay = vr * xp.abs(x / l_r + 1.0) * sm + vh * xp.abs(xp.sin(psi))
    turn = vr * sm / l_r
    apsi1 = xp.abs(bounds.omega_hi_radps + turn)
    apsi2 = xp.abs(bounds.omega_lo_radps - turn)
    apsi = xp.where(apsi1 > apsi2, apsi1, apsi2)
    rlo, rhi = saturated_accel_bounds(vr, limits.a_lo_mps2, limits.a_hi_mps2, v_max_mps)
    hlo, hhi = saturated_accel_bounds(vh, bounds.a_lo_mps2, bounds.a_hi_mps2, v_max_mps)
    avr = xp.where(xp.abs(rlo) > xp.abs(rhi), xp.abs(rlo), xp.abs(rhi))
    avh = xp.where(xp.abs(hlo) > xp.abs(hhi), xp.abs(hlo), xp.abs(hhi))
    return xp.stack([ax, ay, apsi, avr + 0.0 * x, avh + 0.0 * x], -1)
