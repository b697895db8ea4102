"""How much the negotiation layer narrows the human's bound beyond the predictor's, step by step.

Runs the in-process evaluation on a log (no figures) and prints its ``negotiation_narrowing``
section (``services.evaluation.metrics.negotiation_narrowing``: at every pair-step where both
monitors have a valid lookup, the negotiation-aware union against the prediction's entry, its upper
end, and how many of the 200 controllers Algorithm 1 kept) with the flagged counts, as JSON (and
writes it with ``--json``).

    .venv/bin/python benchmarks/negotiation_narrowing.py --profile small \\
        --tracks data/taf-bw/recorded_trackfiles/k733_2018-05-02/vehicle_tracks_000.csv \\
        --map data/taf-bw/maps/k733_2018-05-02.osm
"""

from __future__ import annotations

import argparse
import json
import tempfile
from pathlib import Path

from nabrt.brt_cache.cache import ensure_cache
from nabrt.brt_cache.lookup import BRTSet
from nabrt.brt_cache.profiles import PROFILES
from nabrt.common.config import load_config
from nabrt.services.evaluation.evaluate import run_evaluation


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
        summary = run_evaluation(
            args.tracks,
            cfg,
            Path(tmp),
            map_path=args.map,
            pairs=args.pairs,
            progress=False,
            brt=brt,
            keep_runs=runs,
            figures=False,
        )
    out = {
        "tracks": args.tracks,
        "map": args.map,
        "pairs": args.pairs,
        "profile": args.profile,
        "weights": args.weights or "shipped",
        "flagged": {k: v["flagged"] for k, v in summary["monitors"].items()},
        **summary["negotiation_narrowing"],
    }
    text = json.dumps(out, indent=1)
    print(text)
    if args.json:
        Path(args.json).write_text(text + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
