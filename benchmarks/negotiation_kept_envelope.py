"""Why the negotiation-aware union keeps +3 m/s^2 (issue 19): what the demonstrations say about the
kept set's upper end, and what a policy term or a finer family partition could change.

On the IRL demonstrations of the shipped card (the same files, windows, controller set and matches
as ``nabrt negotiation fit``: ``irl.build_dataset``), per policy:

* calibration by the human's speed v0: the share of windows whose demonstrated controller holds
  >= 2 m/s^2 over the whole horizon (Pi has two: 1, constant +3, and 170), against the policy's
  mass on them; the same for controller 1 alone;
* Algorithm 1 at ``negotiation.delta`` on the follower policy (the quantal response to the other
  car's driven motion, the IRL model) without a predictor filter (at the first breaches of 36 flagged
  non-colliding SUMO pairs the predictor's bound reaches +3.0 at 33 and >= +2.57 at all: with the
  filter's 0.5 margin every controller up to +3 passes it): the median number
  kept, how often the demonstrated controller is kept (coverage: calibrated when ~ delta), how often
  controller 1 is kept;
* for profile-band partitions of Pi into F families (``brt_cache.profile_bands.build_families``,
  F = 8 as shipped, 16, 32 and 200 = one band per controller, margin ``cache.profile_margin_mps2``):
  how many families' bands reach the top of the limits in every piece of the first second (one BRT
  in which the human may hold the top from now on), the share of windows in which Algorithm 1 keeps
  such a family (the union of BRTs is the min over the kept families, so one such family is enough
  for the union to assume the top held), and the mean over windows of the largest kept family's
  mean upper end over the first second.

Policies (the candidates are not in the model; each is refitted here by maximum entropy and held out
by recording, leave one out, like the card):

* ``card``: the shipped theta;
* ``card+pos4``: the card's features plus the mean of max(a, 0)^4 over the horizon, a penalty on
  hard acceleration that a quadratic cannot express;
* ``card+bias``: the card's features plus one bias b_k per controller (ridge ``_BIAS_L2`` * D * |b|^2),
  P(k) ∝ exp(b_k + theta . phi_k): the log-measure of controller k's cell (the demonstrated
  controller is the closest of a finite set, so a controller in a sparse part of profile space
  collects more windows) and any context-free preference the features miss;
* ``card+bias_by_speed``: the same with one bias row per speed bin of v0 (the bins above).

    python benchmarks/negotiation_kept_envelope.py [--out JSON]

Measured 2026-12-18 00:51-01:09 UTC (load 6-12 on 2 cores shared with other sessions; tree 87cb1bf
plus this script; 7,810 windows): benchmarks/results/negotiation_kept_envelope.json,
summarised in services/evaluation/RESULTS.md ("Issue 19, lever 2").
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

REPO = Path(__file__).resolve().parents[1]
_SPEED_BINS = ((0.0, 2.0), (2.0, 6.0), (6.0, 10.0), (10.0, 40.0))
_FAMILY_COUNTS = (8, 16, 32, 200)
_FIRST_S = 1.0
_BIAS_L2 = 1e-3


def _dataset(cfg: Any) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(phis (D, K, F), ks (D,), logs (D,), v0 (D,), effective accelerations (D, K, N))."""
    from nabrt.common.logs import load_log
    from nabrt.common.pairs import extract_pairs
    from nabrt.services.negotiation.controllers import controller_set
    from nabrt.services.negotiation.game import speed_profiles
    from nabrt.services.negotiation.irl import demos_from_log, stack
    from nabrt.services.negotiation.rewards import SHIPPED_WEIGHTS

    card = json.loads(SHIPPED_WEIGHTS.read_text())
    neg = cfg.negotiation
    prof = controller_set(
        cfg.limits.a_h_mps2, neg.n_controllers, neg.horizon_s, neg.dt_s, neg.seed
    ).profiles()
    demos, v0 = [], []
    for f in card["data"]["files"]:
        log = load_log(REPO / "data" / f, half_window_s=float(card["data"].get("smooth_s", 1.0)))
        pairs = extract_pairs(
            log, range_m=cfg.pairs.range_m, interacting=True, min_overlap_s=cfg.pairs.min_overlap_s
        )
        got = demos_from_log(log, cfg, stride_s=float(card["data"].get("stride_s", 0.5)), pairs=pairs)
        for d in got:
            tr = log.tracks[d.human]
            v0.append(float(tr.v[int(np.searchsorted(tr.t_ms, d.t0_ms))]))
        demos += got
    phis, ks = stack(demos)
    v = np.asarray(v0)
    acc = np.stack(
        [speed_profiles(np.full(prof.shape[0], x), prof, neg.dt_s, cfg.limits.v_max_mps)[2] for x in v]
    )
    return phis, ks, np.array([d.log for d in demos]), v, acc


def _policy(theta: np.ndarray, phis: np.ndarray, groups: np.ndarray | None = None) -> np.ndarray:
    """P (D, K) of theta over phis (D, K, F); a theta longer than F holds per-controller biases after
    the feature weights (:func:`fit_with_bias`): one row of K per group, ``groups`` (D,) each
    window's (all 0 when None)."""
    D, K, F = phis.shape
    q = phis @ theta[:F]
    if theta.shape[0] > F:
        b = theta[F:].reshape(-1, K)
        q = q + b[np.zeros(D, dtype=np.int64) if groups is None else groups]
    q -= q.max(axis=1, keepdims=True)
    p = np.exp(q)
    return p / p.sum(axis=1, keepdims=True)


def fit_with_bias(
    phis: np.ndarray,
    ks: np.ndarray,
    groups: np.ndarray | None = None,
    n_groups: int = 1,
    l2: float = 1e-3,
    l2_bias: float = _BIAS_L2,
) -> np.ndarray:
    """(F + G K,) theta (raw feature units) then the biases b (G, K) flattened, maximising the
    log-likelihood of P(k) ∝ exp(b[g, k] + theta . phi_k), g = the window's group (``groups`` (D,),
    default all 0, G = ``n_groups``), with ridges on the standardised theta and on b."""
    from scipy.optimize import minimize

    D, K, F = phis.shape
    g_of = np.zeros(D, dtype=np.int64) if groups is None else np.asarray(groups, dtype=np.int64)
    G = int(n_groups)
    scale = phis.reshape(-1, F).std(axis=0)
    scale = np.where(scale > 1e-12, scale, 1.0)
    z = phis / scale
    demo = z[np.arange(D), ks]
    cnt = np.zeros((G, K))
    np.add.at(cnt, (g_of, ks), 1.0)

    def f(x: np.ndarray) -> tuple[float, np.ndarray]:
        t, b = x[:F], x[F:].reshape(G, K)
        q = z @ t + b[g_of]
        qm = q.max(axis=1, keepdims=True)
        e = np.exp(q - qm)
        s = e.sum(axis=1, keepdims=True)
        p = e / s
        ll = float((demo @ t).sum() + b[g_of, ks].sum() - (np.log(s[:, 0]) + qm[:, 0]).sum())
        pg = np.zeros((G, K))
        np.add.at(pg, g_of, p)
        g = np.concatenate([demo.sum(axis=0) - np.einsum("dk,dkf->f", p, z), (cnt - pg).ravel()])
        val = -ll / D + l2 * float(t @ t) + l2_bias * float((b * b).sum())
        return val, -g / D + np.concatenate([2 * l2 * t, 2 * l2_bias * b.ravel()])

    r = minimize(f, np.zeros(F + G * K), jac=True, method="L-BFGS-B", options={"maxiter": 1000})
    return np.concatenate([r.x[:F] / scale, r.x[F:]])


def _held_out(
    phis: np.ndarray, ks: np.ndarray, logs: np.ndarray, groups: np.ndarray | None = None, n_groups: int = 0
) -> dict[str, Any]:
    """Leave one recording out; ``n_groups`` > 0 fits biases (:func:`fit_with_bias`), else the card's
    maximum entropy fit."""
    from nabrt.services.negotiation.irl import fit_maxent

    per, tot = {}, 0.0
    for r in sorted(set(logs.tolist())):
        te = logs == r
        gt = None if groups is None else groups[te]
        if n_groups:
            th = fit_with_bias(phis[~te], ks[~te], None if groups is None else groups[~te], n_groups)
        else:
            th, _ = fit_maxent(phis[~te], ks[~te])
        ll = float(np.log(_policy(th, phis[te], gt)[np.arange(int(te.sum())), ks[te]]).sum())
        per[r] = round(ll / int(te.sum()), 4)
        tot += ll
    return {"pooled_per_demo": round(tot / len(ks), 4), "per_recording": per}


def _kept(p: np.ndarray, delta: float) -> list[np.ndarray]:
    from nabrt.services.negotiation.belief import algorithm1

    return [algorithm1(row, delta)[0] for row in p]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", default=None, help="write the JSON here too")
    a = ap.parse_args(argv)
    from nabrt.brt_cache.profile_bands import build_families, fixed_coefficients
    from nabrt.common.config import load_config
    from nabrt.services.negotiation.controllers import controller_set
    from nabrt.services.negotiation.irl import fit_maxent
    from nabrt.services.negotiation.rewards import SHIPPED_WEIGHTS, RewardWeights

    cfg = load_config(env={})
    neg, lim = cfg.negotiation, tuple(cfg.limits.a_h_mps2)
    t0 = time.perf_counter()
    phis, ks, logs, v0, acc = _dataset(cfg)
    build_s = time.perf_counter() - t0
    prof = controller_set(lim, neg.n_controllers, neg.horizon_s, neg.dt_s, neg.seed).profiles()
    hard = prof.min(axis=1) >= 2.0
    card = RewardWeights.load(SHIPPED_WEIGHTS)
    pos4 = (np.maximum(acc, 0.0) ** 4).mean(axis=2)[..., None]
    speed_bin = np.searchsorted(np.array([hi for _, hi in _SPEED_BINS[:-1]]), v0, side="right")
    # name: (features, theta or None = fit here, bias groups per window, number of groups)
    cands: dict[str, tuple[np.ndarray, np.ndarray | None, np.ndarray | None, int]] = {
        "card": (phis, card.theta_human, None, 0),
        "card+pos4": (np.concatenate([phis, pos4], axis=2), None, None, 0),
        "card+bias": (phis, None, None, 1),
        "card+bias_by_speed": (phis, None, speed_bin, len(_SPEED_BINS)),
    }
    coef = fixed_coefficients(neg.n_controllers, neg.horizon_s, neg.seed, lim)
    fams = {
        F: build_families(
            coef, neg.horizon_s, F, cfg.cache.profile_pieces, cfg.cache.profile_margin_mps2, lim, 1.0
        )
        for F in _FAMILY_COUNTS
    }
    out: dict[str, Any] = {
        "n_demos": int(len(ks)),
        "dataset_build_s": round(build_s, 1),
        "delta": float(neg.delta),
        "hard_controllers": np.nonzero(hard)[0].tolist(),
        "policies": {},
    }
    rows = np.arange(len(ks))
    for name, (P, theta, groups, n_groups) in cands.items():
        if theta is None and n_groups:
            theta = fit_with_bias(P, ks, groups, n_groups)
        elif theta is None:
            theta, _ = fit_maxent(P, ks)
        p = _policy(np.asarray(theta), P, groups)
        kept = _kept(p, float(neg.delta))
        nk = np.array([len(k) for k in kept])
        res: dict[str, Any] = {
            "theta": [round(float(x), 5) for x in theta],
            "held_out": _held_out(P, ks, logs, groups, n_groups),
            "median_kept": float(np.median(nk)),
            "demo_covered": round(float(np.mean([ks[i] in set(kept[i].tolist()) for i in rows])), 4),
            "controller1_kept": round(float(np.mean([1 in set(k.tolist()) for k in kept])), 4),
            "by_speed": [],
            "families": {},
        }
        for lo, hi in _SPEED_BINS:
            m = (v0 >= lo) & (v0 < hi)
            if not m.any():
                continue
            res["by_speed"].append(
                {
                    "v0_mps": [lo, hi],
                    "n": int(m.sum()),
                    "hard_demonstrated": round(float(hard[ks[m]].mean()), 4),
                    "hard_model_mass": round(float(p[m][:, hard].sum(axis=1).mean()), 4),
                    "controller1_demonstrated": round(float(np.mean(ks[m] == 1)), 4),
                    "controller1_model": round(float(p[m][:, 1].mean()), 4),
                    "controller1_kept": round(
                        float(np.mean([1 in set(kept[i].tolist()) for i in np.nonzero(m)[0]])), 4
                    ),
                }
            )
        for F, fam in fams.items():
            first = np.asarray(fam.edges_s[1:]) <= _FIRST_S + 1e-9
            holds = (fam.hi[:, first] >= lim[1] - 1e-9).all(axis=1)  # (families,) top held throughout
            early = fam.hi[:, first].mean(axis=1)  # each family's mean upper end over the first second
            kf = [np.unique(fam.family_of[k]) for k in kept]
            res["families"][str(F)] = {
                "families": int(fam.hi.shape[0]),
                "families_holding_top_first_s": int(holds.sum()),
                "kept_family_holds_top_first_s": round(float(np.mean([holds[f].any() for f in kf])), 4),
                "kept_max_mean_upper_end_first_s": round(float(np.mean([early[f].max() for f in kf])), 3),
            }
        out["policies"][name] = res
        print(name, json.dumps({k: v for k, v in res.items() if k != "theta"}), flush=True)
    if a.out:
        Path(a.out).write_text(json.dumps(out, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
