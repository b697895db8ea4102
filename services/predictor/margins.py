"""Safety margins from the predictor's own errors (paper Sec. III-A, docs/DESIGN.md §1.4).

On held-out data the errors e_a(t) = a_true(t) - a_pred(t) (longitudinal acceleration) and
e_omega(t) = omega_true(t) - kappa(s(t)) v_true(t) (the heading rate the human has in the Frenet frame
of the predicted path, where the nominal one is 0; ``evaluate.frenet_heading_rate_error``) are
collected over every step of the horizon. With percentile p:

- ``a_hi_margin = max(0, P_p(e_a))`` and ``a_lo_margin = max(0, -P_(100-p)(e_a))`` (one tail each);
- ``omega_margin = P_p(|e_omega|)`` over steps where the true speed is at least 1 m/s (the heading
  of a car that barely moves is noise and its turning hardly moves it).

The bound of one prediction is ``D_a = [min_t a_pred - a_lo_margin, max_t a_pred + a_hi_margin]``
and ``D_omega = [-omega_margin, omega_margin]``, both intersected with the physical limits
(``limits.a_h_mps2``, ``limits.omega_h_max_radps``). Every margin is monotone in p.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import asdict, dataclass

import numpy as np

__all__ = ["Margins", "margins_from_errors", "widen", "full_bound", "coverage"]


@dataclass(frozen=True)
class Margins:
    """Widening of the predicted acceleration range and the Frenet heading-rate bound."""

    percentile: float
    a_lo_margin_mps2: float
    a_hi_margin_mps2: float
    omega_margin_radps: float
    n_a_errors: int
    n_omega_errors: int

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> Margins:
        return cls(**{k: d[k] for k in cls.__dataclass_fields__})

    @property
    def version(self) -> str:
        """Short content hash: a Prediction names the margins that produced its bound."""
        blob = json.dumps(self.to_dict(), sort_keys=True).encode()
        return f"p{self.percentile:g}-" + hashlib.sha256(blob).hexdigest()[:10]


def margins_from_errors(e_a: np.ndarray, e_omega: np.ndarray, percentile: float) -> Margins:
    """Margins at ``percentile`` from flat arrays of acceleration and heading-rate errors."""
    if not 50.0 <= percentile <= 100.0:
        raise ValueError(f"percentile must be in [50, 100], got {percentile}")
    e_a = np.asarray(e_a, dtype=np.float64).ravel()
    e_omega = np.asarray(e_omega, dtype=np.float64).ravel()
    e_a = e_a[np.isfinite(e_a)]
    e_omega = e_omega[np.isfinite(e_omega)]
    if e_a.size == 0 or e_omega.size == 0:
        raise ValueError("no finite errors to take margins from")
    hi = max(0.0, float(np.percentile(e_a, percentile)))
    lo = max(0.0, -float(np.percentile(e_a, 100.0 - percentile)))
    om = float(np.percentile(np.abs(e_omega), percentile))
    return Margins(float(percentile), lo, hi, om, int(e_a.size), int(e_omega.size))


def full_bound(
    a_limits_mps2: tuple[float, float], omega_max_radps: float
) -> tuple[tuple[float, float], tuple[float, float]]:
    """The conservative bound: the whole physical human control set."""
    return (float(a_limits_mps2[0]), float(a_limits_mps2[1])), (
        -float(omega_max_radps),
        float(omega_max_radps),
    )


def widen(
    a_pred_mps2: np.ndarray, margins: Margins, a_limits_mps2: tuple[float, float], omega_max_radps: float
) -> tuple[np.ndarray, np.ndarray]:
    """Per-prediction bounds from (N, T) predicted accelerations: (N, 2) D_a and (N, 2) D_omega.

    A row with a non-finite prediction gets the full bound (never a narrow one from bad numbers).
    """
    a = np.asarray(a_pred_mps2, dtype=np.float64)
    a_min, a_max = float(a_limits_mps2[0]), float(a_limits_mps2[1])
    lo = np.nanmin(a, axis=1) - margins.a_lo_margin_mps2 if a.size else np.zeros(0)
    hi = np.nanmax(a, axis=1) + margins.a_hi_margin_mps2 if a.size else np.zeros(0)
    lo = np.clip(lo, a_min, a_max)
    hi = np.clip(hi, a_min, a_max)
    bad = ~np.isfinite(a).all(axis=1) | (hi < lo)
    lo[bad] = a_min
    hi[bad] = a_max
    om = min(margins.omega_margin_radps, float(omega_max_radps))
    d_a = np.stack([lo, hi], axis=1)
    d_om = np.tile([-om, om], (a.shape[0], 1))
    return d_a, d_om


def coverage(a_true_mps2: np.ndarray, d_a: np.ndarray) -> float:
    """Fraction of true accelerations (N, T) inside each row's [lo, hi] (finite samples only)."""
    a = np.asarray(a_true_mps2, dtype=np.float64)
    ok = np.isfinite(a)
    inside = (a >= d_a[:, :1]) & (a <= d_a[:, 1:2]) & ok
    n = int(ok.sum())
    return float(inside.sum()) / n if n else float("nan")
