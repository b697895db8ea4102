"""How sharp the negotiation policy is and whether its role belief names the yielding car.

For each weights card, in one pass over a log (the predictor runs once; one negotiation stage per
card sees the same predictions and plans), per pair-step: the number of controllers Algorithm 1
keeps, the entropy of the mixed policy b P_l + (1 - b) P_f (nats; uniform over 200 = 5.30), and
whether the kept set's upper acceleration end rounds out to the lattice's top. With a scenarios
``truth.json`` the role metric (``services.evaluation.roles.role_metric``) of every yield: does the
belief put the yielding car on "follower" (and the one that passed on "leader") between the
yield's start and the first car's pass.

    python benchmarks/negotiation_policy.py LOG.csv [--truth truth.json] --card NAME=PATH ...

Pairs: with a truth, the pairs of its yields (both orders); else ``--pairs`` (default interacting).

``--human oracle`` (default) gives the negotiation, instead of the predictor's output, the human's
own logged path over the next 8 s (geometry only: its speed enters as the current one) and the
physical acceleration limits as its bound: the policy's own sharpness, apart from the predictor's.
``--human predictor`` runs the shipped predictor.

Measured 2026-12-17 16:10-16:33 UTC (load 14-17 on 2 cores, tree at b49d3e8 plus the others'
uncommitted work; "old" = the card before 501b7fc, "new" = the card of 501b7fc):

================================  ===============  ===============
                                   old              new
================================  ===============  ===============
SUMO, 11 logs, oracle (43,438)     kept 109, H 4.79  kept 82, H 4.43
  follower at the pass / before    125 / 71 of 156   135 / 94 of 156
  the yielding car stops           (80.1% / 45.5%)   (86.5% / 60.3%)
  leader at the pass               82 of 156         67 of 156
k733, oracle (2,690)               kept 109, H 4.63  kept 83, H 4.48
k733, predictor (2,715)            kept 87, H 4.63   kept 71, H 4.48
upper end at the lattice top       all steps but 2   all steps
================================  ===============  ===============

(kept: median of the per-log medians; H: mean entropy, nats.) Sharper is not supported by the
data: scaling the fitted theta on the held-out recordings gives -4.524 (x0.5), -4.383 (x1),
-4.465 (x1.5), -4.666 (x2), -5.255 (x3), -11.141 (x10) per demo.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np


def _entropy(p: np.ndarray) -> float:
    q = p[p > 0]
    return float(-(q * np.log(q)).sum())


def _oracle(log: Any, frame: Any, tracks: list[int], cfg: Any) -> dict[int, Any]:
    """Prediction-like inputs from the log: the track's path over 8 s, the physical bound."""
    from types import SimpleNamespace

    from nabrt.services.replay.logic import plan_for

    out = {}
    for tr in tracks:
        p = plan_for(log, tr, frame.timestamp_ms, 8.0, cfg.negotiation.dt_s)
        if p is None or len(p[0]) < 2:
            continue
        out[tr] = SimpleNamespace(
            path_xy=p[1],
            speed_mps=p[2],
            a_bound_mps2=tuple(cfg.limits.a_h_mps2),
            omega_bound_radps=(-0.1, 0.1),
        )
    return out


def run(
    log_path: str, cards: dict[str, str], truth_path: str | None, pairs_spec: str, human: str = "oracle"
) -> dict[str, Any]:
    """Per-card kept-set statistics (and the role metric with a truth) of one log."""
    from nabrt.common.config import load_config
    from nabrt.common.identity import pair_steps_of_frame
    from nabrt.common.logs import load_log
    from nabrt.services.negotiation.logic import NegotiationModel, NegotiationStage
    from nabrt.services.negotiation.rewards import RewardWeights
    from nabrt.services.predictor.logic import PredictionStage
    from nabrt.services.replay.logic import frames_of, load_pairs, plans_for_frame

    cfg = load_config()
    log = load_log(log_path)
    truth_log = None
    if truth_path:
        from nabrt.services.evaluation.roles import role_cases

        key = f"{Path(log_path).parent.name}/{Path(log_path).stem}"
        truth_log = json.loads(Path(truth_path).read_text())["logs"][key]
        pair_list = sorted({(c.ego, c.other) for c in role_cases(truth_log)})
    else:
        pair_list = load_pairs(log, pairs_spec, cfg)
    pred = PredictionStage.from_config(cfg) if human == "predictor" else None
    stages = {
        n: NegotiationStage(NegotiationModel(cfg, weights=RewardWeights.load(p))) for n, p in cards.items()
    }
    rows: dict[str, list[tuple[int, float, bool, float]]] = {n: [] for n in cards}
    negs: dict[str, dict[int, dict[tuple[int, int], Any]]] = {n: {} for n in cards}
    t0 = time.perf_counter()
    for frame in frames_of(log, "policy"):
        present = pair_steps_of_frame((a.track_id for a in frame.agents), pair_list)
        if not present:
            if pred is not None:
                pred.step(frame, [])
            for st in stages.values():
                st.observe(frame)
            continue
        others = sorted({o for _, o in present})
        preds = pred.step(frame, others) if pred is not None else _oracle(log, frame, others, cfg)
        plans = {p.track_id: p for p in plans_for_frame(log, frame, present, cfg)}
        for n, st in stages.items():
            st.observe(frame)
            got = st.negotiate(frame, present, preds, plans)
            top = st.model.lattice.a_points_mps2
            for key, (res, _) in got.items():
                negs[n].setdefault(int(frame.timestamp_ms), {})[key] = res
                if res.degraded or res.game is None:
                    continue
                g, b = res.game, res.belief_leader
                p = b * g.p_leader + (1.0 - b) * g.p_follower
                iv = np.asarray(res.a_intervals).reshape(-1, 2)
                at_top = bool(iv.size) and float(iv[:, 1].max()) > float(top[-2]) + 1e-9
                rows[n].append((len(res.kept), _entropy(p), at_top, b))
    out: dict[str, Any] = {
        "log": log_path,
        "pairs": len(pair_list),
        "seconds": round(time.perf_counter() - t0, 1),
    }
    for n in cards:
        r = rows[n]
        kept = np.array([x[0] for x in r])
        ent = np.array([x[1] for x in r])
        res_n: dict[str, Any] = {
            "pair_steps": len(r),
            "median_kept": float(np.median(kept)) if r else math.nan,
            "mean_entropy_nats": round(float(ent.mean()), 3) if r else math.nan,
            "upper_end_at_lattice_top": int(sum(x[2] for x in r)),
        }
        if truth_log is not None:
            from nabrt.services.evaluation.roles import role_metric

            m = role_metric(truth_log, negs[n], log=log)
            res_n["roles"] = m["summary"]
        out[n] = res_n
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("logs", nargs="+")
    ap.add_argument("--card", action="append", required=True, metavar="NAME=PATH")
    ap.add_argument("--truth", default=None)
    ap.add_argument("--pairs", default="interacting")
    ap.add_argument("--human", choices=("oracle", "predictor"), default="oracle")
    ap.add_argument("--out", default=None, help="write the JSON here too")
    a = ap.parse_args(argv)
    cards = dict(c.split("=", 1) for c in a.card)
    results = []
    for p in a.logs:
        results.append(run(p, cards, a.truth, a.pairs, a.human))
        print(json.dumps(results[-1]), flush=True)
        if a.out:
            Path(a.out).write_text(json.dumps(results, indent=1) + "\n")
    print(json.dumps(summarize(results, list(cards)), indent=1))
    return 0


def summarize(results: list[dict[str, Any]], names: list[str]) -> dict[str, Any]:
    """Pooled over logs: pair-steps, the median of the per-log medians of kept controllers, the
    mean entropy weighted by pair-steps, the share at the lattice top, and the role counts."""
    out: dict[str, Any] = {}
    for n in names:
        rs = [r[n] for r in results]
        steps = sum(r["pair_steps"] for r in rs)
        row: dict[str, Any] = {
            "pair_steps": steps,
            "median_of_log_median_kept": float(np.median([r["median_kept"] for r in rs])),
            "mean_entropy_nats": round(
                sum(r["mean_entropy_nats"] * r["pair_steps"] for r in rs) / max(steps, 1), 3
            ),
            "upper_end_at_lattice_top": sum(r["upper_end_at_lattice_top"] for r in rs),
        }
        if all("roles" in r for r in rs):
            for role in ("follower", "leader"):
                scored = sum(r["roles"][role]["scored"] for r in rs)
                ok = sum(r["roles"][role]["correct_at_pass"] for r in rs)
                ok_stop = sum(r["roles"][role].get("correct_before_stop", 0) for r in rs)
                row[role] = {"cases": sum(r["roles"][role]["cases"] for r in rs), "scored": scored,
                             "correct_at_pass": ok, "share_at_pass": round(ok / scored, 3) if scored else None,
                             "correct_before_stop": ok_stop,
                             "share_before_stop": round(ok_stop / scored, 3) if scored else None}  # fmt: skip
        out[n] = row
    return out


if __name__ == "__main__":
    sys.exit(main())
