"""The same problems for hj_reachability 0.7.0 (extra ``crosscheck``), to cross-check nabrt's solver.

Only the tests and ``benchmarks/bench_solver.py`` import this; it needs jax and hj_reachability.
The 5-D relative dynamics are written for hj with the same closed-form optimum (robot steering
through beta, exact on |beta| <= beta_max), the same speed saturation and the same exact
per-state dissipation magnitudes, so the two solvers differ only in their numerics.
"""

from __future__ import annotations

import math
import time
from typing import Any

import numpy as np

__all__ = ["RelativeDynamicsHJ", "hj_solve_air3d", "hj_solve_relative"]


def _import():
    import hj_reachability as hj
    import jax.numpy as jnp

    return hj, jnp


def RelativeDynamicsHJ(
    l_r: float,
    l_f: float,
    a_r: tuple[float, float],
    delta_max: float,
    a_h: tuple[float, float],
    omega_h: tuple[float, float],
    v_max: float,
):
    """An ``hj.Dynamics`` of paper eq. 3 with controls (a_r, beta) and disturbance (a_h, omega_h)."""
    hj, jnp = _import()
    bm = math.atan(l_r / (l_r + l_f) * math.tan(delta_max))
    sm, cm, tm = math.sin(bm), math.cos(bm), math.tan(bm)

    def sat(v, lo, hi):
        lo_e = jnp.where(v >= v_max, jnp.minimum(lo, 0.0), jnp.where(v <= 0.0, jnp.maximum(lo, 0.0), lo))
        hi_e = jnp.where(v >= v_max, jnp.minimum(hi, 0.0), jnp.where(v <= 0.0, jnp.maximum(hi, 0.0), hi))
        return lo_e, hi_e

    dynamics_base: Any = hj.Dynamics  # hj_reachability is imported at run time, untyped

    class _Dyn(dynamics_base):
        def __init__(self):
            control_space = hj.sets.Box(jnp.array([a_r[0], -bm]), jnp.array([a_r[1], bm]))
            disturbance_space = hj.sets.Box(jnp.array([a_h[0], omega_h[0]]), jnp.array([a_h[1], omega_h[1]]))
            super().__init__("max", "min", control_space, disturbance_space)

        def __call__(self, state, control, disturbance, time):
            x, y, psi, vr, vh = state
            ar, beta = control
            ah, om = disturbance
            rlo, rhi = sat(vr, a_r[0], a_r[1])
            hlo, hhi = sat(vh, a_h[0], a_h[1])
            sb, cb = jnp.sin(beta), jnp.cos(beta)
            return jnp.array(
                [
                    vr * y / l_r * sb + vh * jnp.cos(psi) - vr * cb,
                    -vr * x / l_r * sb + vh * jnp.sin(psi) - vr * sb,
                    om - vr / l_r * sb,
                    jnp.clip(ar, rlo, rhi),
                    jnp.clip(ah, hlo, hhi),
                ]
            )

        def optimal_control_and_disturbance(self, state, time, grad_value):
            x, y = state[0], state[1]
            p1, p2, p3, p4, p5 = grad_value
            A = (p1 * y - p2 * x - p3) / l_r - p2
            B = -p1
            inside = (B > 0) & (jnp.abs(A) <= B * tm)
            beta = jnp.where(
                inside, jnp.arctan2(A, jnp.where(inside, B, 1.0)), bm * jnp.where(A >= 0, 1.0, -1.0)
            )
            ar = jnp.where(p4 >= 0, a_r[1], a_r[0])
            ah = jnp.where(p5 >= 0, a_h[0], a_h[1])
            om = jnp.where(p3 >= 0, omega_h[0], omega_h[1])
            return jnp.array([ar, beta]), jnp.array([ah, om])

        def partial_max_magnitudes(self, state, time, value, grad_value_box):
            x, y, psi, vr, vh = state
            c = jnp.abs(y) / l_r
            g_min = jnp.where(jnp.arctan(c) <= bm, -jnp.sqrt(1 + c * c), -c * sm - cm)
            g_max = c * sm - cm
            hx = vh * jnp.cos(psi)
            ax = jnp.maximum(jnp.abs(vr * g_min + hx), jnp.abs(vr * g_max + hx))
            ay = vr * jnp.abs(x / l_r + 1.0) * sm + vh * jnp.abs(jnp.sin(psi))
            turn = vr * sm / l_r
            ap = jnp.maximum(jnp.abs(omega_h[1] + turn), jnp.abs(omega_h[0] - turn))
            rlo, rhi = sat(vr, a_r[0], a_r[1])
            hlo, hhi = sat(vh, a_h[0], a_h[1])
            return jnp.array(
                [ax, ay, ap, jnp.maximum(jnp.abs(rlo), jnp.abs(rhi)), jnp.maximum(jnp.abs(hlo), jnp.abs(hhi))]
            )

    return _Dyn()


def hj_solve_relative(
    shape,
    horizon_s: float,
    extent_m: float,
    v_max: float,
    radius_m: float,
    accuracy: str,
    a_r=(-4.0, 2.0),
    delta_max=0.3,
    a_h=(-4.0, 2.0),
    omega_h=(-0.4, 0.4),
    l_r=1.738,
    l_f=1.058,
) -> tuple[np.ndarray, dict[str, Any]]:
    """hj_reachability's BRT (``backwards_reachable_tube``) of the disc problem; (V, timing)."""
    hj, jnp = _import()
    import jax

    lo = np.array([-extent_m, -extent_m, -math.pi, 0.0, 0.0])
    hi = np.array([extent_m, extent_m, math.pi, v_max, v_max])
    grid = hj.Grid.from_lattice_parameters_and_boundary_conditions(
        hj.sets.Box(lo, hi), tuple(shape), periodic_dims=2
    )
    l_target = jnp.linalg.norm(grid.states[..., :2], axis=-1) - radius_m
    dyn = RelativeDynamicsHJ(l_r, l_f, a_r, delta_max, a_h, omega_h, v_max)
    settings = hj.SolverSettings.with_accuracy(
        accuracy, hamiltonian_postprocessor=hj.solver.backwards_reachable_tube
    )
    t0 = time.perf_counter()
    V = hj.solve(settings, dyn, grid, np.array([0.0, -horizon_s]), l_target, progress_bar=False)[-1]
    V = np.asarray(jax.block_until_ready(V))
    return V, {"wall_s": time.perf_counter() - t0}


def hj_solve_air3d(
    shape,
    horizon_s: float,
    accuracy: str,
    lo=(-6.0, -10.0, 0.0),
    hi=(20.0, 10.0, 2 * math.pi),
    radius_m: float = 5.0,
) -> np.ndarray:
    """hj_reachability's Air3D BRT on the given box (psi periodic)."""
    hj, jnp = _import()
    grid = hj.Grid.from_lattice_parameters_and_boundary_conditions(
        hj.sets.Box(np.array(lo), np.array(hi)), tuple(shape), periodic_dims=2
    )
    l_target = jnp.linalg.norm(grid.states[..., :2], axis=-1) - radius_m
    settings = hj.SolverSettings.with_accuracy(
        accuracy, hamiltonian_postprocessor=hj.solver.backwards_reachable_tube
    )
    return np.asarray(
        hj.solve(
            settings, hj.systems.Air3d(), grid, np.array([0.0, -horizon_s]), l_target, progress_bar=False
        )[-1]
    )
