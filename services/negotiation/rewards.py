"""Rewards R_h, R_r linear in features of a rollout (paper eq. 6), and their weight cards.

Q(pi_h, pi_r) = w . phi(rollout of pi_h, rollout of pi_r), with the features (``FEATURES``):

=============  =======================================================  ============
feature         definition over the horizon T (grid tau_n = n dt)         unit
=============  =======================================================  ============
progress        (s_N - s_0) / T: mean speed along the own path            m/s
accel           mean of a_n^2 (effective acceleration, after the clip)    (m/s^2)^2
jerk            mean of ((a_{n+1} - a_n) / dt)^2                          (m/s^3)^2
proximity       mean over tau_n of max(0, 1 - d_n^2 / R^2)                 1
collision       1 if d_n <= r_c at any tau_n, else 0                      1
=============  =======================================================  ============

d_n is the centre distance between the cars, R = ``prox_radius_m``, r_c = ``collision_radius_m``
(held in the card, since the weights mean nothing without them). Means instead of the paper's
sums make the weights independent of dt; the factor is absorbed by beta.

The quantal response is P(pi) ∝ exp(beta Q): only beta * w is identifiable from data, so a card
stores ``w`` normalised to unit Euclidean norm (in the units above) and ``beta = |beta w|``.

Defaults (``RewardWeights.defaults``, used when ``negotiation.weights = "defaults"`` or no card is
shipped): progress +2, accel -2, jerk -0.1, proximity -40, collision -100 for both cars, R = 6 m,
r_c = 3 m, with ``negotiation.beta`` as beta. Why these: alone on the road the best constant
acceleration is +0.5 m/s^2 (progress ~ a T/2 against a^2), a 3 m/s^2 brake held for 2 s costs
about 3 * 2 + 9 * 2 = 24, less than a car merging 2-4 m ahead costs a driver who keeps going
(proximity ~0.7 -> 28, plus collision 100): a follower yields, yet nobody brakes for no reason.
R = 6 m is about 0.5 s of headway at urban speeds.
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from nabrt.common.config import Config
from nabrt.services.negotiation.game import Rollout

__all__ = [
    "FEATURES",
    "OWN_FEATURES",
    "RewardWeights",
    "WeightsError",
    "own_features",
    "own_features_tm",
    "load_weights",
    "SHIPPED_WEIGHTS",
    "CARD_FORMAT",
]

FEATURES = ("progress", "accel", "jerk", "proximity", "collision")
OWN_FEATURES = 3  # the first three depend on one car's rollout only
CARD_FORMAT = "nabrt-negotiation-weights/1"
SHIPPED_WEIGHTS = Path(__file__).with_name("weights") / "taf_bw_maxent.json"

_DEFAULT_W = (2.0, -2.0, -0.1, -40.0, -100.0)
_DEFAULT_PROX_M = 6.0
_DEFAULT_COLLISION_M = 3.0


class WeightsError(ValueError):
    """A weights card that is missing, malformed or inconsistent."""


@dataclass(frozen=True)
class RewardWeights:
    """Weights (len(FEATURES),) of R_h and R_r, the rationality beta and the feature parameters."""

    human: np.ndarray
    robot: np.ndarray
    beta: float
    prox_radius_m: float = _DEFAULT_PROX_M
    collision_radius_m: float = _DEFAULT_COLLISION_M
    source: str = "defaults"
    card: Mapping[str, Any] = field(default_factory=dict, compare=False, repr=False)

    def __post_init__(self) -> None:
        for name in ("human", "robot"):
            w = np.asarray(getattr(self, name), dtype=np.float64).reshape(-1)
            if w.shape != (len(FEATURES),) or not np.all(np.isfinite(w)):
                raise WeightsError(f"{name} weights must be {len(FEATURES)} finite numbers, got {w}")
            object.__setattr__(self, name, w)
        for name in ("beta", "prox_radius_m", "collision_radius_m"):
            val = float(getattr(self, name))
            if not (math.isfinite(val) and val >= 0):
                raise WeightsError(f"{name} must be a finite number >= 0, got {val}")
            object.__setattr__(self, name, val)
        if not (0 < self.collision_radius_m < self.prox_radius_m):
            raise WeightsError("need 0 < collision_radius_m < prox_radius_m")

    @classmethod
    def defaults(cls, beta: float = 1.0) -> RewardWeights:
        w = np.array(_DEFAULT_W)
        return cls(w, w.copy(), float(beta), source="defaults")

    @property
    def theta_human(self) -> np.ndarray:
        """beta * w_h: what the quantal response uses."""
        return self.beta * self.human

    @property
    def theta_robot(self) -> np.ndarray:
        return self.beta * self.robot

    @classmethod
    def from_dict(cls, d: Mapping[str, Any], source: str = "card") -> RewardWeights:
        """Parse a card (see ``to_dict``); every error is a :class:`WeightsError`."""
        if not isinstance(d, Mapping):
            raise WeightsError("weights card must be a JSON object")
        if d.get("format") != CARD_FORMAT:
            raise WeightsError(f"weights card format must be {CARD_FORMAT!r}, got {d.get('format')!r}")
        feats = tuple(d.get("features", ()))
        if feats != FEATURES:
            raise WeightsError(f"weights card features {feats} differ from this code's {FEATURES}")
        try:
            human = [float(d["human"][f]) for f in FEATURES]
            robot = [float(d["robot"][f]) for f in FEATURES]
            params = d.get("feature_params", {})
            return cls(
                np.array(human),
                np.array(robot),
                float(d["beta"]),
                float(params.get("prox_radius_m", _DEFAULT_PROX_M)),
                float(params.get("collision_radius_m", _DEFAULT_COLLISION_M)),
                source=source,
                card=dict(d),
            )
        except (KeyError, TypeError, ValueError) as exc:
            if isinstance(exc, WeightsError):
                raise
            raise WeightsError(f"weights card is malformed: {exc!r}") from None

    def to_dict(self, **extra: Any) -> dict[str, Any]:
        out: dict[str, Any] = {
            "format": CARD_FORMAT,
            "features": list(FEATURES),
            "feature_units": ["m/s", "(m/s^2)^2", "(m/s^3)^2", "1", "1"],
            "human": {f: float(w) for f, w in zip(FEATURES, self.human)},
            "robot": {f: float(w) for f, w in zip(FEATURES, self.robot)},
            "beta": self.beta,
            "feature_params": {
                "prox_radius_m": self.prox_radius_m,
                "collision_radius_m": self.collision_radius_m,
            },
        }
        out.update(extra)
        return out

    @classmethod
    def load(cls, path: str | Path) -> RewardWeights:
        p = Path(path)
        try:
            data = json.loads(p.read_text())
        except FileNotFoundError:
            raise WeightsError(f"weights card {p} does not exist") from None
        except (OSError, json.JSONDecodeError) as exc:
            raise WeightsError(f"weights card {p}: {exc}") from None
        return cls.from_dict(data, source=str(p))


def load_weights(cfg: Config) -> RewardWeights:
    """``negotiation.weights``: a card path; ``"defaults"``; or empty = the shipped card if present."""
    name = cfg.negotiation.weights
    if name == "defaults":
        return RewardWeights.defaults(cfg.negotiation.beta)
    if name:
        return RewardWeights.load(name)
    if SHIPPED_WEIGHTS.exists():
        return RewardWeights.load(SHIPPED_WEIGHTS)
    return RewardWeights.defaults(cfg.negotiation.beta)


def own_features_tm(
    v_tm: np.ndarray, s_tm: np.ndarray, a_tm: np.ndarray, horizon_s: float, dt_s: float
) -> np.ndarray:
    """(R, 3) progress, accel, jerk from time-major rollouts (v, s (N+1, R); a (N, R))."""
    out = np.empty((s_tm.shape[1], 3))
    np.subtract(s_tm[-1], s_tm[0], out=out[:, 0])
    out[:, 0] /= horizon_s
    out[:, 1] = np.einsum("nr,nr->r", a_tm, a_tm) / a_tm.shape[0]
    if a_tm.shape[0] > 1:
        j = np.diff(a_tm, axis=0)
        out[:, 2] = np.einsum("nr,nr->r", j, j) / (j.shape[0] * dt_s * dt_s)
    else:
        out[:, 2] = 0.0
    return out


def own_features(ro: Rollout, horizon_s: float, dt_s: float) -> np.ndarray:
    """(K, 3) progress, accel, jerk of each rollout (see the table above)."""
    progress = (ro.s[:, -1] - ro.s[:, 0]) / horizon_s
    accel = (ro.a * ro.a).mean(axis=1)
    if ro.a.shape[1] > 1:
        j = np.diff(ro.a, axis=1) / dt_s
        jerk = (j * j).mean(axis=1)
    else:
        jerk = np.zeros_like(accel)
    return np.stack([progress, accel, jerk], axis=1)
