"""Rewards R_h, R_r linear in features of a rollout (paper eq. 6), and their weight cards.

Q(pi_h, pi_r) = w . phi(rollout of pi_h, rollout of pi_r), with the features (``FEATURES``):

=============  =======================================================  ============
feature         definition over the horizon T (grid tau_n = n dt)         unit
=============  =======================================================  ============
progress        (s_N - s_0) / T: mean speed along the own path            m/s
accel           mean of a_n^2 (effective acceleration, after the clip)    (m/s^2)^2
jerk            mean of ((a_{n+1} - a_n) / dt)^2                          (m/s^3)^2
speed_sq        mean over n = 1..N of v_n^2                               (m/s)^2
speed_change    mean over n = 1..N of (v_n - v_0)^2                       (m/s)^2
proximity       mean over tau_n of max(0, 1 - d_n^2 / R^2)                 1
collision       1 if d_n <= r_c at any tau_n, else 0                      1
conflict        max(0, 1 - |t_h - t_r| / tau_c) at the paths' conflict    1
takes_way       1 if the car passes the conflict first though the other   1
                would be there first at constant speeds (within T)
gives_way       1 if the car passes second though it would be first       1
box_proximity   mean over tau_n of clip(1 - g_n / G, 0, 1)                1
contact         1 if g_n <= 0 at any tau_n (the boxes touch), else 0      1
=============  =======================================================  ============

g_n is the gap between the cars' boxes (length x width ``car_length_m`` x ``car_width_m``, both
cars, heading along their paths), G = ``box_gap_m``: in the human's frame, the longitudinal and
lateral separation less the half extents of the human's box plus the other box's extent along
those axes, the larger of the two (:func:`box_features`; exact for parallel and perpendicular
headings, never larger than the true gap otherwise). Centre distance <= 3 m (``collision``) fires for
cars side by side in adjacent lanes and misses a rear-end at 4 m; the box gap does neither.

Why the speed terms: with progress alone (linear in speed) the best free-road acceleration is
``theta_progress T / (4 |theta_accel|)``, which the data put at the acceleration limit; progress with
``speed_sq`` is ``-(v - v_des)^2`` up to a constant, with the desired speed ``v_des = theta_progress
/ (2 |theta_speed_sq|)`` learned, and ``speed_change`` pulls towards the car's own current speed.

Why the conflict terms: centre distance sees a car only once it is within R; a driver judges the
gap in *time* at the point where the paths meet and who is entitled to go first. The conflict point
(:func:`conflict_point`) is the first point of the human's path ahead of it that lies within
``conflict_eps_m`` of the other car's path ahead of that car: a crossing, a merge, or, on a shared
lane, where the car ahead is now (then |t_h - t_r| is the time headway). ``t_h``, ``t_r`` are each
rollout's arrival times there (:func:`arrival_times`, extrapolated at the final speed beyond T).
Right of way is first come, first served at constant speeds (no map priority yet). The other car's
reward sees the same terms from its side: ``takes_way`` and ``gives_way`` swap.

d_n is the centre distance between the cars, R = ``prox_radius_m``, r_c = ``collision_radius_m``
(held in the card, since the weights mean nothing without them). Means instead of the paper's
sums make the weights independent of dt; the factor is absorbed by beta.

The quantal response is P(pi) ∝ exp(beta Q): only beta * w is identifiable from data, so a card
stores ``w`` normalised to unit Euclidean norm (in the units above) and ``beta = |beta w|``. A card
written for fewer features (format 1: the first three and proximity, collision) loads with the
missing weights at 0, which is exactly the reward it was fitted for.

Defaults (``RewardWeights.defaults``, used when ``negotiation.weights = "defaults"`` or no card is
shipped): progress +2, accel -2, jerk -0.1, proximity -40, collision -100 for both cars, the new
terms 0, R = 6 m, r_c = 3 m, with ``negotiation.beta`` as beta. Why these: alone on the road the best
constant acceleration is +0.5 m/s^2 (progress ~ a T/2 against a^2), a 3 m/s^2 brake held for 2 s
costs about 3 * 2 + 9 * 2 = 24, less than a car merging 2-4 m ahead costs a driver who keeps going
(proximity ~0.7 -> 28, plus collision 100): a follower yields, yet nobody brakes for no reason.
R = 6 m is about 0.5 s of headway at urban speeds.
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from nabrt.common.config import Config

if TYPE_CHECKING:
    from nabrt.services.negotiation.game import Polyline, Rollout

__all__ = [
    "FEATURES",
    "FEATURE_UNITS",
    "OWN_FEATURES",
    "IX_PROXIMITY",
    "IX_COLLISION",
    "IX_CONFLICT",
    "IX_BOX",
    "box_features",
    "box_q",
    "path_headings",
    "RewardWeights",
    "WeightsError",
    "own_features",
    "own_features_tm",
    "conflict_point",
    "conflict_point_sampled",
    "samples_box",
    "conflict_samples",
    "arrival_times",
    "conflict_features",
    "conflict_q",
    "conflict_reach",
    "human_first_at_constant_speed",
    "pair_conflict_features",
    "load_weights",
    "SHIPPED_WEIGHTS",
    "CARD_FORMAT",
]

FEATURES = (
    "progress",
    "accel",
    "jerk",
    "speed_sq",
    "speed_change",
    "proximity",
    "collision",
    "conflict",
    "takes_way",
    "gives_way",
    "box_proximity",
    "contact",
)
FEATURE_UNITS = ("m/s", "(m/s^2)^2", "(m/s^3)^2", "(m/s)^2", "(m/s)^2", "1", "1", "1", "1", "1", "1", "1")
OWN_FEATURES = 5  # the first five depend on one car's rollout only
IX_PROXIMITY = FEATURES.index("proximity")
IX_COLLISION = FEATURES.index("collision")
IX_CONFLICT = slice(FEATURES.index("conflict"), FEATURES.index("gives_way") + 1)
IX_BOX = slice(FEATURES.index("box_proximity"), FEATURES.index("contact") + 1)
CARD_FORMAT = "nabrt-negotiation-weights/2"
_OLD_FORMATS = {"nabrt-negotiation-weights/1"}
SHIPPED_WEIGHTS = Path(__file__).with_name("weights") / "taf_bw_maxent.json"

_DEFAULT_W = (2.0, -2.0, -0.1, 0.0, 0.0, -40.0, -100.0, 0.0, 0.0, 0.0, 0.0, 0.0)
_DEFAULT_PROX_M = 6.0
_DEFAULT_COLLISION_M = 3.0
_DEFAULT_CONFLICT_TAU_S = 2.0
_DEFAULT_CONFLICT_EPS_M = 1.5
_DEFAULT_CAR_LENGTH_M = 4.5
_DEFAULT_CAR_WIDTH_M = 1.8
_DEFAULT_BOX_GAP_M = 2.0
_CONFLICT_STEP_M = 0.5
_MAX_REACH_M = 120.0
_MIN_SPEED_MPS = 0.1
_NEVER_S = 1e3  # arrival time of a car that does not move towards the point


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
    conflict_tau_s: float = _DEFAULT_CONFLICT_TAU_S
    conflict_eps_m: float = _DEFAULT_CONFLICT_EPS_M
    car_length_m: float = _DEFAULT_CAR_LENGTH_M
    car_width_m: float = _DEFAULT_CAR_WIDTH_M
    box_gap_m: float = _DEFAULT_BOX_GAP_M

    def __post_init__(self) -> None:
        for name in ("human", "robot"):
            w = np.asarray(getattr(self, name), dtype=np.float64).reshape(-1)
            if w.shape != (len(FEATURES),) or not np.all(np.isfinite(w)):
                raise WeightsError(f"{name} weights must be {len(FEATURES)} finite numbers, got {w}")
            object.__setattr__(self, name, w)
        for name in (
            "beta",
            "prox_radius_m",
            "collision_radius_m",
            "conflict_tau_s",
            "conflict_eps_m",
            "car_length_m",
            "car_width_m",
            "box_gap_m",
        ):
            val = float(getattr(self, name))
            if not (math.isfinite(val) and val >= 0):
                raise WeightsError(f"{name} must be a finite number >= 0, got {val}")
            object.__setattr__(self, name, val)
        if not (0 < self.collision_radius_m < self.prox_radius_m):
            raise WeightsError("need 0 < collision_radius_m < prox_radius_m")
        if not (self.conflict_tau_s > 0 and self.conflict_eps_m > 0):
            raise WeightsError("need conflict_tau_s > 0 and conflict_eps_m > 0")
        if not (self.car_length_m > 0 and self.car_width_m > 0 and self.box_gap_m > 0):
            raise WeightsError("need car_length_m, car_width_m and box_gap_m > 0")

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

    @property
    def uses_conflict(self) -> bool:
        """Whether any conflict weight is non-zero (else the game may skip computing them)."""
        return bool(np.any(self.human[IX_CONFLICT] != 0) or np.any(self.robot[IX_CONFLICT] != 0))

    @property
    def uses_box(self) -> bool:
        """Whether the box terms weigh anything (else the game may skip computing them)."""
        return bool(np.any(self.human[IX_BOX] != 0) or np.any(self.robot[IX_BOX] != 0))

    @classmethod
    def from_dict(cls, d: Mapping[str, Any], source: str = "card") -> RewardWeights:
        """Parse a card (see ``to_dict``); every error is a :class:`WeightsError`.

        A card with fewer features (format 1, or one fitted before a feature was added) loads with
        the features it lacks at weight 0: exactly the reward it was fitted for.
        """
        if not isinstance(d, Mapping):
            raise WeightsError("weights card must be a JSON object")
        fmt = d.get("format")
        if fmt != CARD_FORMAT and fmt not in _OLD_FORMATS:
            raise WeightsError(f"weights card format must be {CARD_FORMAT!r}, got {fmt!r}")
        feats = tuple(d.get("features", ()))
        if not feats or not set(feats) <= set(FEATURES) or len(set(feats)) != len(feats):
            raise WeightsError(f"weights card features {feats} are not a subset of this code's {FEATURES}")
        try:
            human = [float(d["human"][f]) if f in feats else 0.0 for f in FEATURES]
            robot = [float(d["robot"][f]) if f in feats else 0.0 for f in FEATURES]
            params = d.get("feature_params", {})
            return cls(
                np.array(human),
                np.array(robot),
                float(d["beta"]),
                float(params.get("prox_radius_m", _DEFAULT_PROX_M)),
                float(params.get("collision_radius_m", _DEFAULT_COLLISION_M)),
                source=source,
                card=dict(d),
                conflict_tau_s=float(params.get("conflict_tau_s", _DEFAULT_CONFLICT_TAU_S)),
                conflict_eps_m=float(params.get("conflict_eps_m", _DEFAULT_CONFLICT_EPS_M)),
                car_length_m=float(params.get("car_length_m", _DEFAULT_CAR_LENGTH_M)),
                car_width_m=float(params.get("car_width_m", _DEFAULT_CAR_WIDTH_M)),
                box_gap_m=float(params.get("box_gap_m", _DEFAULT_BOX_GAP_M)),
            )
        except (KeyError, TypeError, ValueError) as exc:
            if isinstance(exc, WeightsError):
                raise
            raise WeightsError(f"weights card is malformed: {exc!r}") from None

    def to_dict(self, **extra: Any) -> dict[str, Any]:
        out: dict[str, Any] = {
            "format": CARD_FORMAT,
            "features": list(FEATURES),
            "feature_units": list(FEATURE_UNITS),
            "human": {f: float(w) for f, w in zip(FEATURES, self.human)},
            "robot": {f: float(w) for f, w in zip(FEATURES, self.robot)},
            "beta": self.beta,
            "feature_params": {
                "prox_radius_m": self.prox_radius_m,
                "collision_radius_m": self.collision_radius_m,
                "conflict_tau_s": self.conflict_tau_s,
                "conflict_eps_m": self.conflict_eps_m,
                "car_length_m": self.car_length_m,
                "car_width_m": self.car_width_m,
                "box_gap_m": self.box_gap_m,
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
    """(R, OWN_FEATURES) from time-major rollouts (v, s (N+1, R); a (N, R)); see the table above."""
    out = np.empty((s_tm.shape[1], OWN_FEATURES))
    np.subtract(s_tm[-1], s_tm[0], out=out[:, 0])
    out[:, 0] /= horizon_s
    out[:, 1] = np.einsum("nr,nr->r", a_tm, a_tm) / a_tm.shape[0]
    if a_tm.shape[0] > 1:
        j = np.diff(a_tm, axis=0)
        out[:, 2] = np.einsum("nr,nr->r", j, j) / (j.shape[0] * dt_s * dt_s)
    else:
        out[:, 2] = 0.0
    v1 = v_tm[1:]
    out[:, 3] = np.einsum("nr,nr->r", v1, v1) / v1.shape[0]
    dv = v1 - v_tm[:1]
    out[:, 4] = np.einsum("nr,nr->r", dv, dv) / v1.shape[0]
    return out


def own_features(ro: Rollout, horizon_s: float, dt_s: float) -> np.ndarray:
    """(K, OWN_FEATURES) of each rollout (see the table above)."""
    return own_features_tm(ro.v.T, ro.s.T, ro.a.T, horizon_s, dt_s)


def conflict_point(
    path_h: Polyline,
    s0_h: float,
    reach_h_m: float,
    path_r: Polyline,
    s0_r: float,
    reach_r_m: float,
    eps_m: float = _DEFAULT_CONFLICT_EPS_M,
) -> tuple[float, float] | None:
    """(s_h, s_r): arc lengths on each path of the first point of the human's path ahead (within
    ``reach_h_m`` of ``s0_h``) that lies within ``eps_m`` of the other's path ahead (within
    ``reach_r_m`` of ``s0_r``); ``None`` when the paths ahead do not meet.

    Both paths are sampled every 0.5 m (beyond their ends along the end tangents, as the game's
    positions are); the point on the other's path is the closest sample to the human's one.
    """
    sh, zh = conflict_samples(path_h, s0_h, reach_h_m)
    sr, zr = conflict_samples(path_r, s0_r, reach_r_m)
    return conflict_point_sampled(sh, zh, sr, zr, eps_m)


def conflict_samples(path: Polyline, s0_m: float, reach_m: float) -> tuple[np.ndarray, np.ndarray]:
    """One path's samples for :func:`conflict_point`: arc lengths every 0.5 m from ``s0_m`` over
    ``reach_m`` (clipped to [0, 120 m]) and their positions (complex); they depend on one car only."""
    step = _CONFLICT_STEP_M
    r = min(max(float(reach_m), 0.0), _MAX_REACH_M)
    ss = s0_m + np.arange(0.0, r + step, step)
    return ss, path.positions_complex(ss)


def samples_box(z: np.ndarray) -> tuple[float, float, float, float]:
    """(x min, x max, y min, y max) of complex samples: one car's part of the cheap rejection of
    :func:`conflict_point_sampled` (computed once per car when it meets several others)."""
    return (float(z.real.min()), float(z.real.max()), float(z.imag.min()), float(z.imag.max()))


def conflict_point_sampled(
    sh: np.ndarray,
    zh: np.ndarray,
    sr: np.ndarray,
    zr: np.ndarray,
    eps_m: float = _DEFAULT_CONFLICT_EPS_M,
    box_h: tuple[float, float, float, float] | None = None,
    box_r: tuple[float, float, float, float] | None = None,
) -> tuple[float, float] | None:
    """:func:`conflict_point` of the two paths' :func:`conflict_samples` (human's first);
    ``box_h``/``box_r``: their :func:`samples_box` where known already."""
    # cheap rejection by bounding boxes first
    hx0, hx1, hy0, hy1 = samples_box(zh) if box_h is None else box_h
    rx0, rx1, ry0, ry1 = samples_box(zr) if box_r is None else box_r
    if hx0 - rx1 > eps_m or rx0 - hx1 > eps_m or hy0 - ry1 > eps_m or ry0 - hy1 > eps_m:
        return None
    d = np.abs(zh[:, None] - zr[None, :])
    near = (d <= eps_m).any(axis=1)
    if not near.any():
        return None
    i = int(np.argmax(near))
    return float(sh[i]), float(sr[int(np.argmin(d[i]))])


def arrival_times(s_tm: np.ndarray, v_tm: np.ndarray, s_star: float, dt_s: float) -> np.ndarray:
    """(R,) time at which each rollout (time-major arc lengths and speeds (N+1, R)) reaches
    ``s_star``: interpolated on the grid, extrapolated at the final speed beyond it (a car that
    stands at the end never arrives: ``_NEVER_S``)."""
    s = np.asarray(s_tm, dtype=np.float64)
    n1, R = s.shape
    reached = s >= s_star
    anyr = reached.any(axis=0)
    idx = np.argmax(reached, axis=0)
    out = np.empty(R)
    # reached on the grid: linear between the last sample before and the first at or beyond
    i1 = np.maximum(idx, 1)
    cols = np.arange(R)
    sa, sb = s[i1 - 1, cols], s[i1, cols]
    with np.errstate(divide="ignore", invalid="ignore"):
        frac = np.where(sb > sa, (s_star - sa) / (sb - sa), 0.0)
    out[:] = (i1 - 1 + np.clip(frac, 0.0, 1.0)) * dt_s
    out[anyr & (idx == 0)] = 0.0
    vN = np.asarray(v_tm, dtype=np.float64)[-1]
    rest = (s_star - s[-1]) / np.maximum(vN, _MIN_SPEED_MPS)
    late = np.where(vN >= _MIN_SPEED_MPS, (n1 - 1) * dt_s + rest, _NEVER_S)
    out[~anyr] = np.minimum(late[~anyr], _NEVER_S)
    return out


def _cv_time(dist_m: float, v0_mps: float) -> float:
    """Arrival at constant speed (the first-come reference of the right of way)."""
    if dist_m <= 0:
        return 0.0
    return dist_m / v0_mps if v0_mps >= _MIN_SPEED_MPS else _NEVER_S


def human_first_at_constant_speed(dist_h_m: float, v0_h_mps: float, dist_r_m: float, v0_r_mps: float) -> bool:
    """Right of way, first come first served: the human reaches the conflict point first when both
    keep their current speeds (distances along each path to the point; ties go to the other car)."""
    return _cv_time(dist_h_m, v0_h_mps) < _cv_time(dist_r_m, v0_r_mps)


def conflict_reach(s_tm: np.ndarray, v_tm: np.ndarray, tau_s: float) -> float:
    """How far ahead of its start a set of rollouts (time-major (N+1, R)) may meet the other car:
    the farthest rollout's distance over T plus ``tau_s`` at the largest final speed."""
    return float(s_tm[-1].max() - s_tm[0, 0]) + tau_s * float(v_tm[-1].max())


def conflict_features(
    t_h: np.ndarray,
    t_r: np.ndarray,
    dist_h_m: float,
    v0_h_mps: float,
    dist_r_m: float,
    v0_r_mps: float,
    horizon_s: float,
    tau_s: float,
) -> np.ndarray:
    """(K, M, 3) conflict, takes_way, gives_way from the human's side, for arrival times ``t_h``
    (K,) and ``t_r`` (M,); ``dist_*`` and ``v0_*`` (distance to the point, current speed) decide
    who is first at constant speeds. The other car's side: swap the last two."""
    th = np.asarray(t_h, dtype=np.float64)[:, None]
    tr = np.asarray(t_r, dtype=np.float64)[None, :]
    out = np.zeros((th.shape[0], tr.shape[1], 3))
    np.maximum(0.0, 1.0 - np.abs(th - tr) / tau_s, out=out[..., 0])
    h_first_cv = human_first_at_constant_speed(dist_h_m, v0_h_mps, dist_r_m, v0_r_mps)
    within = np.minimum(th, tr) <= horizon_s + 1e-9
    if h_first_cv:
        out[..., 2] = (th > tr) & within
    else:
        out[..., 1] = (th < tr) & within
    return out


def conflict_q(
    theta_h: np.ndarray, theta_r: np.ndarray, feats_h: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """(theta_h . phi_h, theta_r . phi_r), (K, M) each, of the conflict features ``feats_h`` (K, M, 3)
    seen from the human's side (the robot's side swaps takes_way and gives_way)."""
    wh = np.asarray(theta_h, dtype=np.float64)[IX_CONFLICT]
    wr = np.asarray(theta_r, dtype=np.float64)[IX_CONFLICT]
    return feats_h @ wh, feats_h @ wr[[0, 2, 1]]


def pair_conflict_features(
    path_h: Polyline,
    s_h_tm: np.ndarray,
    v_h_tm: np.ndarray,
    path_r: Polyline,
    s_r_tm: np.ndarray,
    v_r_tm: np.ndarray,
    horizon_s: float,
    dt_s: float,
    weights: RewardWeights,
) -> np.ndarray | None:
    """(K, M, 3) conflict features (human's side) of K human and M other rollouts on their paths
    (time-major absolute arc lengths and speeds, (N+1, K) and (N+1, M), all from one start each);
    ``None`` when the paths ahead do not meet (all three are then 0)."""
    s0_h, s0_r = float(s_h_tm[0, 0]), float(s_r_tm[0, 0])
    tau = weights.conflict_tau_s
    reach_h, reach_r = conflict_reach(s_h_tm, v_h_tm, tau), conflict_reach(s_r_tm, v_r_tm, tau)
    cp = conflict_point(path_h, s0_h, reach_h, path_r, s0_r, reach_r, weights.conflict_eps_m)
    if cp is None:
        return None
    t_h = arrival_times(s_h_tm, v_h_tm, cp[0], dt_s)
    t_r = arrival_times(s_r_tm, v_r_tm, cp[1], dt_s)
    return conflict_features(
        t_h, t_r, cp[0] - s0_h, float(v_h_tm[0, 0]), cp[1] - s0_r, float(v_r_tm[0, 0]), horizon_s, tau
    )


def path_headings(path: Polyline, s: np.ndarray) -> np.ndarray:
    """Unit tangents ``cos + i sin`` of ``path`` at arc lengths ``s`` (any shape): the direction of
    the chord from s - 1 m to s + 1 m (beyond the ends, the end tangents; a 2 m chord so that a
    recorded path's centimetre jitter does not turn a box)."""
    s = np.asarray(s, dtype=np.float64)
    d = path.positions_complex(s + 1.0) - path.positions_complex(s - 1.0)
    mag = np.abs(d)
    ok = mag > 1e-9
    if ok.all():  # the usual case: no zero chord, the same quotient without the masks
        return d / mag
    u = d / np.where(ok, mag, 1.0)
    u[~ok] = 1.0 + 0j
    return u


def box_features(
    z_h: np.ndarray, u_h: np.ndarray, z_r: np.ndarray, u_r: np.ndarray, weights: RewardWeights
) -> tuple[np.ndarray, np.ndarray]:
    """(box_proximity (K, M), contact (K, M)) of rollouts at complex positions ``z_h`` (N+1, K) with
    unit headings ``u_h`` (N+1, K) and ``z_r``, ``u_r`` (N+1, M); see the table above.

    Times at which the two sets' bounding boxes are farther apart than the largest extent plus G
    add nothing and are skipped.
    """
    L, W, G = weights.car_length_m, weights.car_width_m, weights.box_gap_m
    n1, K = z_h.shape
    M = z_r.shape[1]
    prox = np.zeros((K, M))
    contact = np.zeros((K, M), dtype=bool)
    reach = L + G  # no gap can be below G farther than this between the centres
    for n in range(n1):
        zh, zr = z_h[n], z_r[n]
        if (
            zh.real.min() - zr.real.max() > reach
            or zr.real.min() - zh.real.max() > reach
            or zh.imag.min() - zr.imag.max() > reach
            or zr.imag.min() - zh.imag.max() > reach
        ):
            continue
        ch = np.conj(u_h[n])[:, None]
        rel = (zr[None, :] - zh[:, None]) * ch  # the other's centre in the human's frame
        rot = u_r[n][None, :] * ch  # the other's heading in the human's frame
        c, sn = np.abs(rot.real), np.abs(rot.imag)
        ex = 0.5 * L + 0.5 * (c * L + sn * W)
        ey = 0.5 * W + 0.5 * (sn * L + c * W)
        g = np.maximum(np.abs(rel.real) - ex, np.abs(rel.imag) - ey)
        prox += np.clip(1.0 - g / G, 0.0, 1.0)
        contact |= g <= 0.0
    return prox / n1, contact.astype(np.float64)


def box_q(
    theta_h: np.ndarray,
    theta_r: np.ndarray,
    z_h: np.ndarray,
    u_h: np.ndarray,
    z_r: np.ndarray,
    u_r: np.ndarray,
    weights: RewardWeights,
) -> tuple[np.ndarray, np.ndarray]:
    """(theta_h . phi_box, theta_r . phi_box), (K, M) each: the box terms (:func:`box_features`,
    the same for both cars) weighted for the human and for the other car."""
    bp, ct = box_features(z_h, u_h, z_r, u_r, weights)
    wh = np.asarray(theta_h, dtype=np.float64)[IX_BOX]
    wr = np.asarray(theta_r, dtype=np.float64)[IX_BOX]
    return wh[0] * bp + wh[1] * ct, wr[0] * bp + wr[1] * ct
