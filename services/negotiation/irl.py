"""Maximum-entropy inverse reinforcement learning of the reward weights and beta (Ziebart 2008).

The demonstrations are windows of T seconds of recorded interacting pairs (``extract_pairs(log,
interacting=True)``; every car of a pair takes the human's part once, the other car is the
"robot"): the human's controller set spans the physical limits ``limits.a_h_mps2``; the
demonstrated controller is the one closest to the human's observed accelerations over the window
(eq. 9's distance); each controller is rolled out along the human's *driven* path of that window
(extended straight beyond its end) against the other car's *driven* trajectory, giving a feature
matrix Phi_i (K, F) (:mod:`.rewards`). The model is the follower's quantal response given the
other car's actual motion (as in Sadigh et al. 2016's reward learning):

    P(k | Phi_i) = exp(theta . Phi_i[k]) / sum_j exp(theta . Phi_i[j]),   theta = beta w,

and theta maximises the (convex) log-likelihood with a small ridge on standardised features
(L-BFGS with the exact gradient ``Phi_i[k_i] - E_P[Phi_i]``). The card stores w = theta / |theta|
and beta = |theta|; the robot's weights are the same (the recorded "robots" are human drivers).

The collision weight is not learned: no recorded window collides, and the colliding candidates are
the ones that come closest, so proximity already gives them almost no probability and the likelihood
is flat in the collision weight (on the TAF-BW demonstrations, train log-likelihood -632.021 at the
fitted theta = -1.33 and -632.017 at -10, -50 or -1000). The fit leaves it wherever it starts, and
a near-zero value lets a follower "pass" the robot through a collision whenever that is shorter than
waiting near it. So it is held at ``COLLISION_THETA`` (a collision costs more than any proximity,
whose theta is about -36): a driver does not choose to crash. ``collision_theta=None`` learns it.

Windows are dropped when the human stands still throughout (a queue at a red light says nothing
about these features) or when either car's samples do not cover the window without a gap.
Train/test split: by the human's track (crc32 of ``log/track`` modulo ``test_mod``), so the held-out
log-likelihood is on tracks never seen in the fit.
"""

from __future__ import annotations

import math
import zlib
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from nabrt.common.config import Config
from nabrt.services.negotiation.controllers import controller_set
from nabrt.services.negotiation.game import PathError, Polyline, pair_interaction, rollout, speed_profiles
from nabrt.services.negotiation.rewards import FEATURES, RewardWeights, own_features

if TYPE_CHECKING:
    from nabrt.common.logs import Log

__all__ = [
    "COLLISION_THETA",
    "Demo",
    "demos_from_log",
    "features_for",
    "build_dataset",
    "split_demos",
    "fit_maxent",
    "log_likelihood",
    "fit_card",
    "stack",
]

_STANDING_MPS = 0.5
#: theta (beta * w) of the collision feature, held out of the fit (see the module docstring)
COLLISION_THETA = -50.0
_MIN_PATH_M = 1.0


@dataclass(frozen=True)
class Demo:
    """One demonstration: feature matrix ``phi`` (K, F), demonstrated controller ``k``."""

    phi: np.ndarray
    k: int
    log: str
    human: int
    robot: int
    t0_ms: int
    rms_mps2: float  # RMS gap between the demonstrated controller and the observed accelerations


def _window(track: Any, t0_ms: int, n1: int, dt_ms: int) -> np.ndarray | None:
    """Indices of the samples at t0, t0 + dt, ... (n1 of them) in one gap-free segment, else None."""
    i = int(np.searchsorted(track.t_ms, t0_ms))
    j = i + n1
    if j > len(track.t_ms):
        return None
    want = t0_ms + dt_ms * np.arange(n1)
    if not np.array_equal(track.t_ms[i:j], want):
        return None
    for a, b in track.segments:
        if a <= i and j <= b:
            return np.arange(i, j)
    return None


def demos_from_log(
    log: Log,
    cfg: Config,
    stride_s: float = 0.5,
    pairs: Iterable[Any] | None = None,
    weights: RewardWeights | None = None,
    match: str = "accel",
) -> list[Demo]:
    """Demonstrations of every interacting pair of ``log`` (a ``common.logs.Log``)."""
    from nabrt.common.pairs import extract_pairs

    neg = cfg.negotiation
    w = weights or RewardWeights.defaults(neg.beta)
    n_steps = int(round(neg.horizon_s / neg.dt_s))
    dt_ms = int(round(neg.dt_s * 1000))
    if dt_ms % max(int(log.frame_interval_ms), 1) != 0:
        raise ValueError(
            f"{log.name}: negotiation.dt_s ({neg.dt_s}) is not a multiple of the log's "
            f"frame interval ({log.frame_interval_ms} ms)"
        )
    cs = controller_set(cfg.limits.a_h_mps2, neg.n_controllers, neg.horizon_s, neg.dt_s, neg.seed)
    prof = cs.profiles()
    if pairs is None:
        pairs = extract_pairs(
            log, range_m=cfg.pairs.range_m, interacting=True, min_overlap_s=cfg.pairs.min_overlap_s
        )
    stride_ms = max(int(round(stride_s * 1000)), dt_ms)
    out: list[Demo] = []
    for pair in pairs:
        hum, rob = log.tracks[pair.other], log.tracks[pair.ego]
        t0 = int(pair.t_start_ms)
        while t0 + n_steps * dt_ms <= pair.t_end_ms:
            d = _demo(hum, rob, t0, n_steps, dt_ms, cs, prof, w, cfg, match)
            if d is not None:
                out.append(Demo(d[0], d[1], log.name, hum.track_id, rob.track_id, t0, d[2]))
            t0 += stride_ms
    return out


def _demo(
    hum: Any,
    rob: Any,
    t0: int,
    n_steps: int,
    dt_ms: int,
    cs: Any,
    prof: np.ndarray,
    w: RewardWeights,
    cfg: Config,
    match: str,
) -> tuple[np.ndarray, int, float] | None:
    n1 = n_steps + 1
    ih, ir = _window(hum, t0, n1, dt_ms), _window(rob, t0, n1, dt_ms)
    if ih is None or ir is None:
        return None
    v = hum.v[ih]
    if v.max() < _STANDING_MPS:
        return None
    dt = dt_ms / 1000.0
    # observed accelerations: the derivative of the (smoothed) speed over the window
    lo, hi = max(ih[0] - 1, 0), min(ih[-1] + 1, len(hum.v) - 1)
    a_all = np.gradient(hum.v[lo : hi + 1], hum.t_ms[lo : hi + 1] / 1000.0)
    a_obs = a_all[ih[0] - lo : ih[0] - lo + n1]
    dist = ((prof - a_obs[None, :]) ** 2).sum(axis=1)
    if match == "speed":
        vk, _, _ = speed_profiles(np.full(prof.shape[0], float(v[0])), prof, dt, cfg.limits.v_max_mps)
        k = int(np.argmin(((vk - v[None, :]) ** 2).sum(axis=1)))
    else:
        k = int(np.argmin(dist))
    xy = np.stack([hum.x[ih], hum.y[ih]], axis=1)
    xy_r = np.stack([rob.x[ir], rob.y[ir]], axis=1)
    try:
        phi = features_for(xy, float(v[0]), xy_r, prof, cfg, w, heading_rad=float(hum.psi[ih[0]]))
    except PathError:
        return None
    return phi, k, float(math.sqrt(dist[k] / n1))


def features_for(
    path_xy: np.ndarray,
    v0_mps: float,
    other_xy: np.ndarray,
    profiles: np.ndarray,
    cfg: Config,
    weights: RewardWeights,
    heading_rad: float | None = None,
) -> np.ndarray:
    """Phi (K, F): every controller profile rolled out along ``path_xy`` from ``v0_mps`` against
    the other car's positions ``other_xy`` (N+1, 2) on the same time grid.

    A path shorter than 1 m (a car creeping) is replaced by a straight line along ``heading_rad``.
    """
    dt = cfg.negotiation.dt_s
    xy = np.asarray(path_xy, dtype=np.float64)
    seg = float(np.hypot(*np.diff(xy, axis=0).T).sum()) if len(xy) > 1 else 0.0
    if seg < _MIN_PATH_M:
        if heading_rad is None:
            raise PathError("path shorter than 1 m and no heading")
        path = Polyline.from_xy(np.stack([xy[0], xy[0] + [math.cos(heading_rad), math.sin(heading_rad)]]))
    else:
        path = Polyline.from_xy(xy)
    ro = rollout(path, 0.0, v0_mps, profiles, dt, cfg.limits.v_max_mps)
    own = own_features(ro, cfg.negotiation.horizon_s, dt)
    prox, coll = pair_interaction(
        ro.xy, np.asarray(other_xy, dtype=np.float64)[None], weights.prox_radius_m, weights.collision_radius_m
    )
    return np.concatenate([own, prox, coll], axis=1)


def build_dataset(
    paths: Sequence[str | Path],
    cfg: Config,
    stride_s: float = 0.5,
    match: str = "accel",
    smooth_s: float = 1.0,
    interacting: bool = True,
) -> list[Demo]:
    """Demonstrations of every log file in ``paths`` (logs without interacting pairs add none)."""
    from nabrt.common.logs import load_log
    from nabrt.common.pairs import extract_pairs

    demos: list[Demo] = []
    for p in paths:
        log = load_log(p, half_window_s=smooth_s)
        pairs = extract_pairs(
            log, range_m=cfg.pairs.range_m, interacting=interacting, min_overlap_s=cfg.pairs.min_overlap_s
        )
        demos.extend(demos_from_log(log, cfg, stride_s=stride_s, pairs=pairs, match=match))
    return demos


def split_demos(demos: Sequence[Demo], test_mod: int = 3) -> tuple[list[Demo], list[Demo]]:
    """(train, test): a demo is held out when crc32("log/human") % test_mod == 0."""
    train: list[Demo] = []
    test: list[Demo] = []
    for d in demos:
        key = f"{d.log}/{d.human}".encode()
        (test if zlib.crc32(key) % test_mod == 0 else train).append(d)
    return train, test


def stack(demos: Sequence[Demo]) -> tuple[np.ndarray, np.ndarray]:
    """(D, K, F) features and (D,) demonstrated indices."""
    if not demos:
        return np.zeros((0, 0, len(FEATURES))), np.zeros(0, dtype=np.int64)
    return np.stack([d.phi for d in demos]), np.array([d.k for d in demos], dtype=np.int64)


def log_likelihood(theta: np.ndarray, phis: np.ndarray, ks: np.ndarray) -> float:
    """Sum over demos of log P(k_i | Phi_i, theta)."""
    if phis.shape[0] == 0:
        return 0.0
    q = phis @ np.asarray(theta, dtype=np.float64)  # (D, K)
    qmax = q.max(axis=1, keepdims=True)
    lse = np.log(np.exp(q - qmax).sum(axis=1)) + qmax[:, 0]
    return float((q[np.arange(len(ks)), ks] - lse).sum())


def fit_maxent(
    phis: np.ndarray, ks: np.ndarray, l2: float = 1e-3, fixed: Mapping[int, float] | None = None
) -> tuple[np.ndarray, dict[str, Any]]:
    """theta maximising the log-likelihood (+ ridge ``l2`` * D on standardised features).

    ``fixed`` maps feature indices to theta values held out of the fit (no ridge on them).
    """
    from scipy.optimize import minimize

    D, K, F = phis.shape
    if D == 0:
        raise ValueError("no demonstrations to fit")
    scale = phis.reshape(-1, F).std(axis=0)
    scale = np.where(scale > 1e-12, scale, 1.0)
    z = phis / scale  # standardised features
    rows = np.arange(D)
    demo = z[rows, ks]  # (D, F)
    fixed = dict(fixed or {})
    free = np.array([f not in fixed for f in range(F)])
    t_fixed = np.zeros(F)
    for f, val in fixed.items():
        t_fixed[f] = float(val) * scale[f]

    def nll(x: np.ndarray) -> tuple[float, np.ndarray]:
        """Negative log-likelihood and gradient in the free coordinates (ridge on them only)."""
        t = t_fixed.copy()
        t[free] = x
        q = z @ t
        qmax = q.max(axis=1, keepdims=True)
        e = np.exp(q - qmax)
        s = e.sum(axis=1, keepdims=True)
        p = e / s
        lse = np.log(s[:, 0]) + qmax[:, 0]
        val = -(q[rows, ks] - lse).sum() + 0.5 * l2 * D * float(x @ x)
        grad = -(demo - np.einsum("dk,dkf->df", p, z)).sum(axis=0)[free] + l2 * D * x
        return float(val), grad

    res = minimize(nll, np.zeros(int(free.sum())), jac=True, method="L-BFGS-B", options={"maxiter": 500})
    t = t_fixed.copy()
    t[free] = res.x
    theta = t / scale
    info: dict[str, Any] = {
        "converged": bool(res.success),
        "iterations": int(res.nit),
        "message": str(res.message),
        "l2": l2,
    }
    if fixed:
        info["fixed"] = {FEATURES[f]: float(v) for f, v in sorted(fixed.items())}
    return theta, info


def fit_card(
    cfg: Config,
    paths: Sequence[str | Path],
    out_path: str | Path | None = None,
    stride_s: float = 0.5,
    test_mod: int = 3,
    l2: float = 1e-3,
    data_label: str = "",
    match: str = "accel",
    smooth_s: float = 1.0,
    interacting: bool = True,
    collision_theta: float | None = COLLISION_THETA,
) -> dict[str, Any]:
    """Build the dataset, fit, evaluate on held-out tracks and (optionally) write the card JSON.

    ``collision_theta``: the collision feature's theta, held out of the fit; ``None`` learns it.
    """
    import json

    demos = build_dataset(
        paths, cfg, stride_s=stride_s, match=match, smooth_s=smooth_s, interacting=interacting
    )
    train, test = split_demos(demos, test_mod)
    if not train or not test:
        raise ValueError(f"need demonstrations in both splits (train {len(train)}, test {len(test)})")
    phi_tr, k_tr = stack(train)
    phi_te, k_te = stack(test)
    fixed = {} if collision_theta is None else {FEATURES.index("collision"): float(collision_theta)}
    theta, info = fit_maxent(phi_tr, k_tr, l2=l2, fixed=fixed)
    beta = float(np.linalg.norm(theta))
    w = theta / beta if beta > 0 else theta
    defaults = RewardWeights.defaults(cfg.negotiation.beta)
    learned = RewardWeights(
        w, w.copy(), beta, defaults.prox_radius_m, defaults.collision_radius_m, source="fit"
    )
    K = phi_tr.shape[1]

    def ll(th: np.ndarray, phis: np.ndarray, ks: np.ndarray) -> dict[str, float]:
        tot = log_likelihood(th, phis, ks)
        return {"total": round(tot, 4), "per_demo": round(tot / max(len(ks), 1), 4)}

    card = learned.to_dict(
        data={
            "source": data_label or "TAF-BW (data/taf-bw, CC BY-NC-SA 4.0; see ATTRIBUTION.md)",
            "files": [str(Path(p).as_posix()).split("data/")[-1] for p in paths],
            "pairs": f"extract_pairs(interacting=True, range_m={cfg.pairs.range_m:g}, "
            f"min_overlap_s={cfg.pairs.min_overlap_s:g}), both orders",
            "window_s": cfg.negotiation.horizon_s,
            "stride_s": stride_s,
            "logs_with_demos": sorted({d.log for d in demos}),
            "n_demos": len(demos),
            "n_train": len(train),
            "n_test": len(test),
            "n_test_tracks": len({(d.log, d.human) for d in test}),
            "n_human_tracks": len({(d.log, d.human) for d in demos}),
            "split": f"held out: crc32('log/track') % {test_mod} == 0 (by human track)",
            "controllers": f"{K} over limits.a_h_mps2 {list(cfg.limits.a_h_mps2)}, seed {cfg.negotiation.seed}",
            "demo_match_rms_mps2_median": round(float(np.median([d.rms_mps2 for d in demos])), 4),
        },
        fit={
            **info,
            "method": "maximum-entropy IRL over the discrete controller set (L-BFGS)",
            "theta": [float(t) for t in theta],
            "robot": "same weights as the human",
        },
        log_likelihood={
            "train": {
                "learned": ll(theta, phi_tr, k_tr),
                "defaults": ll(defaults.theta_human, phi_tr, k_tr),
                "uniform": ll(np.zeros(len(FEATURES)), phi_tr, k_tr),
            },
            "test": {
                "learned": ll(theta, phi_te, k_te),
                "defaults": ll(defaults.theta_human, phi_te, k_te),
                "uniform": ll(np.zeros(len(FEATURES)), phi_te, k_te),
            },
        },
    )
    if out_path is not None:
        p = Path(out_path)
        p.parent.mkdir(parents=True, exist_ok=True)
        tmp = p.with_suffix(p.suffix + ".tmp")
        tmp.write_text(json.dumps(card, indent=2) + "\n")
        tmp.replace(p)
    return card
