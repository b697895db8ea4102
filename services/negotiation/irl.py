"""Maximum-entropy inverse reinforcement learning of the reward weights and beta (Ziebart 2008).

The demonstrations are windows of T seconds of recorded interacting pairs (``extract_pairs(log,
interacting=True)``; every car of a pair takes the human's part once, the other car is the
"robot") from the TAF-BW recordings and the SUMO scenarios (data/sumo-scenarios: thousands of
windows around real yields and conflicts): the human's controller set spans the physical limits
``limits.a_h_mps2``; the demonstrated controller is the one closest to the human's observed
accelerations over the window (eq. 9's distance); each controller is rolled out along the human's
*driven* path of that window (extended straight beyond its end) against the other car's *driven*
trajectory, giving a feature matrix Phi_i (K, F) (:mod:`.rewards`, the conflict terms included:
the other car's driven path and distances give its arrival at the conflict point). The model is the
follower's quantal response given the other car's actual motion (as in Sadigh et al. 2016's reward
learning):

    P(k | Phi_i) = exp(theta . Phi_i[k]) / sum_j exp(theta . Phi_i[j]),   theta = beta w,

and theta maximises the (convex) log-likelihood with a small ridge on standardised features
(L-BFGS from theta = 0 with the exact gradient ``Phi_i[k_i] - E_P[Phi_i]``: deterministic). The
card stores w = theta / |theta| and beta = |theta|; the robot's weights are the same (the recorded
"robots" are human drivers too).

The collision weight (centre distance <= 3 m) was once held at ``COLLISION_THETA`` (-50): on the
interacting pairs TAF-BW then gave, it was not identified. It is learned now (``collision_theta=``
in :func:`fit_card` still holds it): the SUMO scenarios have drivers that ignore a foe and collide,
and with same-path pairs it fires on TAF-BW windows where cars pass side by side (44 of 322
demonstrated windows, against 26 for the box contact), so holding it at -50 costs likelihood
(pooled held-out -5.02 per demo held, -4.34 learned, with the first ten features).

Windows are dropped when the human stands still throughout (a queue at a red light says nothing
about these features) or when either car's samples do not cover the window without a gap.
Held out by recording (:func:`recording_folds`, leave one recording out), never by vehicle inside a
recording: the cars of a recording interact, so any of its tracks in the training set has seen the
held-out one's behaviour.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from nabrt.common.config import Config
from nabrt.services.negotiation.controllers import controller_set
from nabrt.services.negotiation.game import PathError, Polyline, pair_interaction, rollout, speed_profiles
from nabrt.services.negotiation.rewards import (
    FEATURES,
    RewardWeights,
    box_features,
    own_features,
    pair_conflict_features,
    path_headings,
)

if TYPE_CHECKING:
    from nabrt.common.logs import Log

__all__ = [
    "COLLISION_THETA",
    "Demo",
    "demos_from_log",
    "features_for",
    "build_dataset",
    "fit_maxent",
    "log_likelihood",
    "fit_card",
    "recording_folds",
    "cross_validate",
    "desired_speed",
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
        phi = features_for(
            xy,
            float(v[0]),
            xy_r,
            prof,
            cfg,
            w,
            heading_rad=float(hum.psi[ih[0]]),
            other_v_mps=rob.v[ir],
            other_heading_rad=float(rob.psi[ir[0]]),
            other_psi_rad=rob.psi[ir],
        )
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
    other_v_mps: np.ndarray | None = None,
    other_heading_rad: float | None = None,
    other_psi_rad: np.ndarray | None = None,
) -> np.ndarray:
    """Phi (K, F): every controller profile rolled out along ``path_xy`` from ``v0_mps`` against
    the other car's positions ``other_xy`` (N+1, 2) on the same time grid.

    The other car's path is its driven one (straight beyond its end), its arc lengths the driven
    distances and its speeds ``other_v_mps`` (N+1,) (default: from the positions); that is what the
    conflict features (:func:`.rewards.pair_conflict_features`) read. Its box turns with its recorded
    headings ``other_psi_rad`` (N+1,) (default: its path's tangents, which a creeping car's position
    noise makes unreliable). A path shorter than 1 m (a car
    creeping or standing) is replaced by a straight line along its heading.
    """
    dt = cfg.negotiation.dt_s
    path = _path_of(path_xy, heading_rad)
    ro = rollout(path, 0.0, v0_mps, profiles, dt, cfg.limits.v_max_mps)
    own = own_features(ro, cfg.negotiation.horizon_s, dt)
    oxy = np.asarray(other_xy, dtype=np.float64)
    prox, coll = pair_interaction(ro.xy, oxy[None], weights.prox_radius_m, weights.collision_radius_m)
    seg = np.hypot(*np.diff(oxy, axis=0).T)
    s_r = np.concatenate([[0.0], np.cumsum(seg)])
    if other_v_mps is None:
        v_r = np.gradient(s_r, dt)
    else:
        v_r = np.asarray(other_v_mps, dtype=np.float64).reshape(-1)
    if other_heading_rad is None and s_r[-1] < _MIN_PATH_M:
        other_heading_rad = math.atan2(*(oxy[-1] - oxy[0])[::-1]) if s_r[-1] > 0 else 0.0
    path_r = _path_of(oxy, other_heading_rad)
    if s_r[-1] < _MIN_PATH_M:  # a standing or creeping car: on its straight line, from its start
        s_r = np.array([path_r.project_s(p) for p in oxy])
    conf = pair_conflict_features(
        path,
        ro.s.T,
        ro.v.T,
        path_r,
        s_r[:, None],
        np.maximum(v_r, 0.0)[:, None],
        cfg.negotiation.horizon_s,
        dt,
        weights,
    )
    conf = np.zeros((own.shape[0], 1, 3)) if conf is None else conf
    z_h = (ro.xy[..., 0] + 1j * ro.xy[..., 1]).T
    u_h = path_headings(path, ro.s).T
    z_r = (oxy[:, 0] + 1j * oxy[:, 1])[:, None]
    u_r = (path_headings(path_r, s_r) if other_psi_rad is None else np.exp(1j * np.asarray(other_psi_rad)))[
        :, None
    ]
    box_prox, contact = box_features(z_h, u_h, z_r, u_r, weights)
    return np.concatenate([own, prox, coll, conf[:, 0, :], box_prox, contact], axis=1)


def _path_of(xy: np.ndarray, heading_rad: float | None) -> Polyline:
    """The driven path, or a straight line along ``heading_rad`` when it is shorter than 1 m."""
    xy = np.asarray(xy, dtype=np.float64)
    seg = float(np.hypot(*np.diff(xy, axis=0).T).sum()) if len(xy) > 1 else 0.0
    if seg < _MIN_PATH_M:
        if heading_rad is None:
            raise PathError("path shorter than 1 m and no heading")
        return Polyline.from_xy(np.stack([xy[0], xy[0] + [math.cos(heading_rad), math.sin(heading_rad)]]))
    return Polyline.from_xy(xy)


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


def recording_folds(demos: Sequence[Demo]) -> list[tuple[str, list[Demo], list[Demo]]]:
    """Leave-one-recording-out folds: (held-out recording, train, test) per recording with demos.

    Held out by recording, never by vehicle inside one: the cars of a recording interact, so a
    track of the same recording in the training set has seen the held-out track's behaviour.
    """
    recs = sorted({d.log for d in demos})
    return [(r, [d for d in demos if d.log != r], [d for d in demos if d.log == r]) for r in recs]


def _ll(theta: np.ndarray, phis: np.ndarray, ks: np.ndarray) -> dict[str, float]:
    tot = log_likelihood(theta, phis, ks)
    return {"total": round(tot, 4), "per_demo": round(tot / max(len(ks), 1), 4)}


def cross_validate(
    demos: Sequence[Demo],
    baselines: Mapping[str, np.ndarray],
    l2: float = 1e-3,
    fixed: Mapping[int, float] | None = None,
) -> dict[str, Any]:
    """Held-out log-likelihood by recording (leave one out): the fit on the other recordings, each
    of ``baselines`` (name -> theta, fixed) and the uniform policy; per recording and pooled."""
    names = ["learned", *baselines, "uniform"]
    per: dict[str, Any] = {}
    pooled = {n: 0.0 for n in names}
    n_all = 0
    for rec, train, test in recording_folds(demos):
        if not train:
            continue
        phi_tr, k_tr = stack(train)
        phi_te, k_te = stack(test)
        theta, info = fit_maxent(phi_tr, k_tr, l2=l2, fixed=fixed)
        thetas = {"learned": theta, **baselines, "uniform": np.zeros(len(FEATURES))}
        row: dict[str, Any] = {"n_demos": len(test), "converged": info["converged"]}
        for n in names:
            row[n] = _ll(thetas[n], phi_te, k_te)
            pooled[n] += row[n]["total"]
        row["beta_learned"] = round(float(np.linalg.norm(theta)), 4)
        per[rec] = row
        n_all += len(test)
    return {
        "folds": "leave one recording out",
        "n_demos": n_all,
        "pooled": {
            n: {"total": round(pooled[n], 4), "per_demo": round(pooled[n] / max(n_all, 1), 4)} for n in names
        },
        "per_recording": per,
    }


def desired_speed(theta: np.ndarray) -> float | None:
    """The desired speed the progress and speed_sq weights imply (-(v - v_des)^2), if they do."""
    tp, ts = float(theta[FEATURES.index("progress")]), float(theta[FEATURES.index("speed_sq")])
    return tp / (2.0 * -ts) if ts < 0 and tp > 0 else None


def fit_card(
    cfg: Config,
    paths: Sequence[str | Path],
    out_path: str | Path | None = None,
    stride_s: float = 0.5,
    l2: float = 1e-3,
    data_label: str = "",
    match: str = "accel",
    smooth_s: float = 1.0,
    interacting: bool = True,
    collision_theta: float | None = None,
    baseline: RewardWeights | None = None,
    cv: bool = True,
) -> dict[str, Any]:
    """Build the dataset, fit on all of it, evaluate held out by recording and (optionally) write
    the card JSON.

    ``collision_theta``: the collision feature's theta, held out of the fit; ``None`` learns it.
    ``baseline``: weights to compare against in the held-out likelihood (e.g. the card in use).
    """
    import json

    demos = build_dataset(
        paths, cfg, stride_s=stride_s, match=match, smooth_s=smooth_s, interacting=interacting
    )
    recs = sorted({d.log for d in demos})
    if len(recs) < 2 and cv:
        raise ValueError(f"need demonstrations from at least 2 recordings to hold one out, got {recs}")
    if not demos:
        raise ValueError("no demonstrations in the given logs")
    fixed = {} if collision_theta is None else {FEATURES.index("collision"): float(collision_theta)}
    phi, ks = stack(demos)
    theta, info = fit_maxent(phi, ks, l2=l2, fixed=fixed)
    beta = float(np.linalg.norm(theta))
    w = theta / beta if beta > 0 else theta
    defaults = RewardWeights.defaults(cfg.negotiation.beta)
    learned = RewardWeights(
        w, w.copy(), beta, defaults.prox_radius_m, defaults.collision_radius_m, source="fit"
    )
    baselines = {"defaults": defaults.theta_human}
    if baseline is not None:
        baselines = {"current": baseline.theta_human, **baselines}
    K = phi.shape[1]
    v_des = desired_speed(theta)
    counts = {r: sum(d.log == r for d in demos) for r in recs}
    card = learned.to_dict(
        data={
            "source": data_label
            or "TAF-BW (data/taf-bw, CC BY-NC-SA 4.0; see ATTRIBUTION.md) and the SUMO scenarios "
            "(data/sumo-scenarios, generated by this project)",
            "files": [str(Path(p).as_posix()).split("data/")[-1] for p in paths],
            "pairs": f"extract_pairs(interacting={interacting}, range_m={cfg.pairs.range_m:g}, "
            f"min_overlap_s={cfg.pairs.min_overlap_s:g}), both orders",
            "window_s": cfg.negotiation.horizon_s,
            "stride_s": stride_s,
            "smooth_s": smooth_s,
            "demos_per_recording": counts,
            "n_demos": len(demos),
            "n_human_tracks": len({(d.log, d.human) for d in demos}),
            "controllers": f"{K} over limits.a_h_mps2 {list(cfg.limits.a_h_mps2)}, seed {cfg.negotiation.seed}",
            "seed": cfg.negotiation.seed,
            "demo_match_rms_mps2_median": round(float(np.median([d.rms_mps2 for d in demos])), 4),
        },
        fit={
            **info,
            "method": "maximum-entropy IRL over the discrete controller set (L-BFGS from theta = 0, "
            "deterministic); the weights are the fit on all recordings",
            "theta": [float(t) for t in theta],
            "desired_speed_mps": None if v_des is None else round(v_des, 3),
            "robot": "same weights as the human",
        },
        log_likelihood={
            "train_all": {n: _ll(t, phi, ks) for n, t in {"learned": theta, **baselines}.items()}
            | {"uniform": _ll(np.zeros(len(FEATURES)), phi, ks)},
            "held_out": cross_validate(demos, baselines, l2=l2, fixed=fixed) if cv else None,
        },
    )
    if out_path is not None:
        p = Path(out_path)
        p.parent.mkdir(parents=True, exist_ok=True)
        tmp = p.with_suffix(p.suffix + ".tmp")
        tmp.write_text(json.dumps(card, indent=2) + "\n")
        tmp.replace(p)
    return card
