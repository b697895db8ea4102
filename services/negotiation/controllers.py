"""Finite acceleration controller sets Pi (paper Sec. III-B, "Implementation details").

A controller is a second-order polynomial acceleration profile over the horizon T,
``a(tau) = c0 + c1 tau + c2 tau^2`` for ``tau in [0, T]``.

Two uses of the unit set. With profile bands (``cache.profile_families`` > 0, issue 19) the set is
*fixed*: the unit set mapped once onto the full human bound (``brt_cache.profile_bands``), which
the predictor's bound filters (``ControllerSet.filter_bound_mps2``, applied by
``NegotiationModel.select``) instead of reshaping, so braking the bound leaves out stays
representable and every controller has its offline BRT (its family). Without them (the paper's
interval form):

Why a *unit* set: the set must lie within the predictor's widened bound ``[lo, hi]`` (which
changes every step) and within the physical limits. We sample once, deterministically
(``negotiation.seed``), ``n`` profiles ``u(tau)`` whose values stay in ``[0, 1]`` over the whole
horizon, and map them affinely, ``a = lo + (hi - lo) u``: an affine image of a quadratic is a
quadratic, the range maps exactly, and the per-step cost is one multiply-add. The first
controllers are canonical so the bound's extremes are always in the set:

====  ==================================  ================================
 idx  unit profile u(tau)                  in m/s^2
====  ==================================  ================================
 0    0                                    constant ``lo`` (hardest braking)
 1    1                                    constant ``hi``
 2    1/2                                  constant midpoint
 3    tau / T                              ramp lo -> hi
 4    1 - tau / T                          ramp hi -> lo
 5    4 (tau/T - 1/2)^2                    hi -> lo (at T/2) -> hi
 6    1 - 4 (tau/T - 1/2)^2                lo -> hi (at T/2) -> lo
 7    (2/5 in [0,1]) constant              "keep speed" when the bound is [-5, 3] etc.
====  ==================================  ================================

The rest are drawn by rejection: values at tau = 0, T/2, T uniform in [0, 1], the quadratic
through them kept only if its extremum over [0, T] stays within [0, 1] (so ``lo <= a(tau) <= hi``
holds for every tau, not just on the sample grid).

``ControllerSet.intervals()`` gives each controller's exact range ``[min a, max a]`` over
[0, T] (closed form: ends and vertex); Algorithm 1 rounds those outward onto the BRT lattice.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from nabrt.brt_cache.profile_bands import quadratic_range_on as _range_on
from nabrt.brt_cache.profile_bands import unit_coefficients
from nabrt.common.config import Config
from nabrt.services.negotiation import kernel as _kernel

__all__ = [
    "ControllerSet",
    "unit_coefficients",
    "controller_set",
    "clip_bound",
    "BoundError",
    "figure1_data",
    "N_CANONICAL",
]

N_CANONICAL = 8
_STOP_GRID = 201  # time points over T that place a stop and a start again (10 ms at T = 2 s)


class BoundError(ValueError):
    """An acceleration bound that is not finite or does not intersect the physical limits."""


def _range(coef: np.ndarray, T: float) -> tuple[np.ndarray, np.ndarray]:
    """Exact (min, max) of each quadratic over [0, T]."""
    n = len(coef)
    return _range_on(coef, np.zeros(n), np.full(n, float(T)))


def clip_bound(
    a_bound_mps2: tuple[float, float] | np.ndarray, limits_mps2: tuple[float, float]
) -> tuple[float, float]:
    """The bound intersected with the physical limits; :class:`BoundError` when empty or not finite."""
    try:
        lo, hi = (float(a_bound_mps2[0]), float(a_bound_mps2[1]))
    except (TypeError, IndexError, ValueError):
        raise BoundError(f"acceleration bound must be (lo, hi), got {a_bound_mps2!r}") from None
    if not (math.isfinite(lo) and math.isfinite(hi)):
        raise BoundError(f"acceleration bound is not finite: ({lo}, {hi})")
    if lo > hi:
        raise BoundError(f"acceleration bound has lo > hi: ({lo}, {hi})")
    plo, phi = float(limits_mps2[0]), float(limits_mps2[1])
    lo2, hi2 = max(lo, plo), min(hi, phi)
    if lo2 > hi2:
        raise BoundError(
            f"acceleration bound ({lo:.2f}, {hi:.2f}) lies outside the physical limits ({plo:.2f}, {phi:.2f})"
        )
    return lo2, hi2


@dataclass(frozen=True)
class ControllerSet:
    """``coeffs_mps2[k] = (c0, c1, c2)`` of controller k; profiles on the grid ``tau = 0, dt, ..., T``."""

    coeffs_mps2: np.ndarray  # (K, 3)
    horizon_s: float
    dt_s: float
    bound_mps2: tuple[float, float]
    # The fixed set Pi (profile bands, issue 19): the predictor's bound that *filters* it (it is not
    # mapped onto it); None for a set mapped onto ``bound_mps2``.
    filter_bound_mps2: tuple[float, float] | None = None

    @property
    def n(self) -> int:
        return int(self.coeffs_mps2.shape[0])

    @property
    def n_steps(self) -> int:
        """Number of dt steps in T (the grid has n_steps + 1 points)."""
        return int(round(self.horizon_s / self.dt_s))

    def times_s(self) -> np.ndarray:
        return np.arange(self.n_steps + 1) * self.dt_s

    def accel_at(self, tau_s: np.ndarray) -> np.ndarray:
        """(K, len(tau)) accelerations at the given offsets (m/s^2)."""
        tau = np.asarray(tau_s, dtype=np.float64)
        c = self.coeffs_mps2
        return c[:, :1] + c[:, 1:2] * tau[None, :] + c[:, 2:3] * (tau * tau)[None, :]

    def profiles(self) -> np.ndarray:
        """(K, n_steps + 1) accelerations on the time grid."""
        return self.accel_at(self.times_s())

    def intervals(self) -> np.ndarray:
        """(K, 2) exact [min a, max a] of each controller over [0, T]."""
        lo, hi = _range(self.coeffs_mps2, self.horizon_s)
        return np.stack([lo, hi], axis=1)

    def acting_intervals(self, v0_mps: float, rows: np.ndarray | None = None) -> np.ndarray:
        """(K, 2) the range of each controller's acceleration over the times it acts on the car.

        A car that has come to a stop under a braking command stays stopped whatever that command
        is, and so does the BRT's human at v_h = 0 (the speed box saturates a_h at 0 from below,
        ``common.dynamics.saturated_accel_bounds``) for any bound with ``lo <= 0``. So only the
        times when the car moves, or a positive command starts it again, need to lie inside the
        BRT's bound: [0, tau_stop] and, from the first positive command after the stop, [tau_go, T]
        (the whole rest, so a car that starts again and brakes again is covered). Where the car
        stands for a while, ``lo`` is at most 0. ``intervals`` when the car never stops.

        Sound on both sides of the grid: ``tau_stop`` is the first grid time (``_STOP_GRID``
        points) at which the exact speed ``v0 + c0 tau + c1 tau^2/2 + c2 tau^3/3`` is <= 0, which
        is at or after the true stop; ``tau_go`` is one grid step before the first grid time
        after it with a positive command, at or before the true one. ``rows`` picks controllers.
        """
        coef = self.coeffs_mps2 if rows is None else self.coeffs_mps2[np.asarray(rows, dtype=np.int64)]
        v0 = max(float(v0_mps), 0.0)
        if _kernel.available():  # the same operations, compiled (tests/test_negotiation_fast.py)
            return _kernel.acting_intervals(coef, self.horizon_s, v0, _stop_grid(self.horizon_s))
        return _acting_intervals_reference(coef, self.horizon_s, v0)


def _stop_grid(horizon_s: float) -> np.ndarray:
    """``np.linspace(0, T, _STOP_GRID)``, made once per horizon (read-only)."""
    g = _STOP_GRIDS.get(horizon_s)
    if g is None:
        g = np.linspace(0.0, horizon_s, _STOP_GRID)
        g.setflags(write=False)
        _STOP_GRIDS[horizon_s] = g
    return g


_STOP_GRIDS: dict[float, np.ndarray] = {}


def _acting_intervals_reference(coef: np.ndarray, T: float, v0: float) -> np.ndarray:
    """The numpy form of :meth:`ControllerSet.acting_intervals` (``v0`` already >= 0): the oracle
    of the compiled one, and the path without numba."""
    lo, hi = _range(coef, T)
    # speed(tau) >= v0 + tau min(a): a controller with v0 + T min(a) > 0 never stops (its whole range)
    may_stop = np.nonzero(v0 + T * np.minimum(lo, 0.0) <= 0.0)[0]
    if may_stop.size == 0:
        return np.stack([lo, hi], axis=1)
    c = coef[may_stop]
    tau = np.linspace(0.0, T, _STOP_GRID)
    c0, c1, c2 = c[:, :1], c[:, 1:2], c[:, 2:3]
    speed = v0 + tau * (c0 + tau * (c1 / 2.0 + tau * c2 / 3.0))  # (S, G), before any stop
    stopped = speed <= 0.0
    i_stop = np.where(stopped.any(axis=1), stopped.argmax(axis=1), _STOP_GRID - 1)
    t_stop = tau[i_stop]
    after = (np.arange(_STOP_GRID)[None, :] >= i_stop[:, None]) & ((c0 + tau * (c1 + tau * c2)) > 0.0)
    has_go = after.any(axis=1)
    t_go = np.where(has_go, tau[np.maximum(after.argmax(axis=1) - 1, 0)], T)
    slo, shi = _range_on(c, np.zeros(len(c)), t_stop)
    lo_go, hi_go = _range_on(c, t_go, np.full(len(c), T))
    slo = np.where(has_go, np.minimum(slo, lo_go), slo)
    shi = np.where(has_go, np.maximum(shi, hi_go), shi)
    stands = t_go > t_stop + 1e-12  # some time at rest under a braking command
    lo[may_stop] = np.where(stands, np.minimum(slo, 0.0), slo)
    hi[may_stop] = shi
    return np.stack([lo, hi], axis=1)


def controller_set(
    bound_mps2: tuple[float, float], n: int, horizon_s: float, dt_s: float, seed: int
) -> ControllerSet:
    """The unit set mapped onto ``[lo, hi]`` (already intersected with the physical limits)."""
    lo, hi = float(bound_mps2[0]), float(bound_mps2[1])
    if not (math.isfinite(lo) and math.isfinite(hi)) or lo > hi:
        raise BoundError(f"bad acceleration bound ({lo}, {hi})")
    if not (0 < dt_s <= horizon_s):
        raise ValueError(f"need 0 < dt_s <= horizon_s, got dt_s={dt_s}, horizon_s={horizon_s}")
    u = unit_coefficients(int(n), float(horizon_s), int(seed))
    coef = u * (hi - lo)
    coef[:, 0] += lo
    return ControllerSet(coef, float(horizon_s), float(dt_s), (lo, hi))


def figure1_data(
    cfg: Config, bound_mps2: tuple[float, float] | None = None, n_times: int = 41
) -> dict[str, Any]:
    """The sampled human controller set on a time grid: the data of the paper's Fig. 1 (left).

    ``bound_mps2`` defaults to the full human bound ``limits.a_h_mps2``.
    """
    neg = cfg.negotiation
    bound = clip_bound(bound_mps2 if bound_mps2 is not None else cfg.limits.a_h_mps2, cfg.limits.a_h_mps2)
    cs = controller_set(bound, neg.n_controllers, neg.horizon_s, neg.dt_s, neg.seed)
    tau = np.linspace(0.0, neg.horizon_s, n_times)
    return {
        "times_s": tau.tolist(),
        "accel_mps2": cs.accel_at(tau).round(5).tolist(),
        "coeffs_mps2": cs.coeffs_mps2.round(6).tolist(),
        "bound_mps2": list(bound),
        "n_controllers": cs.n,
        "seed": neg.seed,
        "horizon_s": neg.horizon_s,
    }
