"""How much the negotiation layer narrows the human's bound beyond the predictor's, step by step.

Runs the in-process evaluation on a log and compares, at every pair-step where both monitors have a
valid (not degraded) lookup, the negotiation-aware union of BRT entries with the prediction-based
entry: same set, narrower hull, or not narrower; the hull's upper end (what decides "can the human
reach the ego"); and how many of the 200 controllers Algorithm 1 kept. Prints JSON (and writes it
with ``--json``).

    .venv/bin/python benchmarks/negotiation_narrowing.py --profile small \\
        --tracks data/taf-bw/recorded_trackfiles/k733_2018-05-02/vehicle_tracks_000.csv \\
        --map data/taf-bw/maps/k733_2018-05-02.osm
"""

from __future__ import annotations

import argparse
import collections
import json
import tempfile
from pathlib import Path

import numpy as np

from brt_cache.cache import ensure_cache
from brt_cache.lattice import parse_entry_id
from brt_cache.lookup import BRTSet
from brt_cache.profiles import PROFILES
from common.config import load_config
from services.evaluation.evaluate import run_evaluation


def hull(entries, full_a_mps2: tuple[float, float]) -> tuple[float, float]:
    """The acceleration hull of a union of entries (``full`` counts as the full bound)."""
    lo, hi = np.inf, -np.inf
    for e in entries:
        b = parse_entry_id(e) or full_a_mps2
        lo, hi = min(lo, b[0]), max(hi, b[1])
    return float(lo), float(hi)


def compare(runs, full_a_mps2: tuple[float, float]) -> dict:
    """Counts and distributions over the pair-steps of ``runs`` (``runner.LogRun`` list)."""
    counts = collections.Counter()
    hi_pred, hi_neg, kept = [], [], []
    for r in runs:
        for key, verdicts in r.verdicts.items():
            pair = tuple(key)[-2:]
            for v in verdicts:
                m = {x.monitor: x for x in v.monitors}
                p, n = m["prediction"], m["negotiation"]
                if p.reason or n.reason:
                    counts["degraded_or_outside_grid"] += 1
                    continue
                (lp, hp), (ln, hn) = hull(p.entries, full_a_mps2), hull(n.entries, full_a_mps2)
                if set(p.entries) == set(n.entries):
                    counts["same"] += 1
                elif hn - ln < hp - lp - 1e-9:
                    counts["narrower"] += 1
                else:
                    counts["not_narrower"] += 1
                hi_pred.append(hp)
                hi_neg.append(hn)
                out = r.negotiations.get(v.timestamp_ms, {}).get(pair)
                if out is not None and out.kept:
                    kept.append(len(out.kept))
    hp, hn = np.asarray(hi_pred), np.asarray(hi_neg)
    return {
        "steps": dict(counts),
        "upper_end_mps2": {"prediction_median": float(np.median(hp)) if hp.size else None,
                           "negotiation_median": float(np.median(hn)) if hn.size else None,
                           "negotiation_below_prediction": float(np.mean(hn < hp - 1e-9)) if hp.size else None},
        "kept_controllers": ({"median": float(np.median(kept)), "p10": float(np.percentile(kept, 10)),
                              "p90": float(np.percentile(kept, 90))} if kept else None),
    }


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--tracks", nargs="+", required=True)
    ap.add_argument("--map", default=None)
    ap.add_argument("--pairs", default="interacting", help="auto | interacting | FILE")
    ap.add_argument("--profile", choices=sorted(PROFILES), default="small", help="BRT cache profile")
    ap.add_argument("--cache-dir", default="", help="cache root (default: the configured one)")
    ap.add_argument("--weights", default="", help="negotiation weights card (default: the shipped one)")
    ap.add_argument("--json", default="", help="also write the result here")
    args = ap.parse_args()
    ov = PROFILES[args.profile]()
    if args.cache_dir:
        ov["cache.dir"] = args.cache_dir
    if args.weights:
        ov["negotiation.weights"] = args.weights
    cfg = load_config(None, ov)
    brt = BRTSet.open(ensure_cache(cfg, progress=True))
    runs: list = []
    with tempfile.TemporaryDirectory() as tmp:
        summary = run_evaluation(args.tracks, cfg, Path(tmp), map_path=args.map, pairs=args.pairs,
                                 progress=False, brt=brt, keep_runs=runs, figures=False)
    out = {"tracks": args.tracks, "map": args.map, "pairs": args.pairs, "profile": args.profile,
           "weights": args.weights or "shipped",
           "flagged": {k: v["flagged"] for k, v in summary["monitors"].items()},
           **compare(runs, tuple(cfg.limits.a_h_mps2))}
    text = json.dumps(out, indent=1)
    print(text)
    if args.json:
        Path(args.json).write_text(text + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
