"""Batched predictor inference on one CPU core: agents per second, with and without a map.

Histories are real: every vehicle window of the k733 recording (history_s before t0); a batch is
the first N of them. The timed call is ``Predictor.predict(histories, lane_map)`` — encoding, the
model, kinematics, bounds and output objects, i.e. what the service does per frame. Each
(batch size, map) point is run ``--runs`` times after one warm-up; the median is reported, with
the share of the median call spent encoding (features + lanes) and in the forward pass, so a fixed
per-call cost shows up at batch 1. The machine's load average is recorded: on a shared machine
the numbers are lower bounds.

    .venv/bin/python benchmarks/bench_predictor.py [--runs 7] [--json benchmarks/results/predictor.json]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=7)
    ap.add_argument("--batches", default="1,64,256,1024,4096")
    ap.add_argument("--json", default=str(REPO / "benchmarks" / "results" / "predictor.json"))
    args = ap.parse_args()

    import torch

    torch.set_num_threads(1)
    from nabrt.common.config import load_config
    from nabrt.common.logs import load_log
    from nabrt.common.maps import load_map_for_log
    from nabrt.services.predictor.dataset import windows_from_log
    from nabrt.services.predictor.features import encode_histories
    from nabrt.services.predictor.logic import Predictor

    cfg = load_config()
    log_path = REPO / "data/taf-bw/recorded_trackfiles/k733_2018-05-02/vehicle_tracks_000.csv"
    lg = load_log(log_path)
    lane_map = load_map_for_log(log_path)
    p = cfg.predictor
    hs = windows_from_log(lg, p.history_s, p.horizon_s, p.dt_s).histories
    pred = Predictor.load(None, cfg)
    results = []
    for use_map in (False, True):
        for n in (int(b) for b in args.batches.split(",")):
            batch = (hs * (n // len(hs) + 1))[:n]
            m = lane_map if use_map else None
            pred.predict(batch, m)  # warm-up
            times = []
            for _ in range(args.runs):
                t0 = time.perf_counter()
                pred.predict(batch, m)
                times.append(time.perf_counter() - t0)
            med = statistics.median(times)
            enc_t, fwd_t = [], []
            for _ in range(args.runs):
                t0 = time.perf_counter()
                inp = encode_histories(batch, m)
                t1 = time.perf_counter()
                pred.run_model(inp)
                enc_t.append(t1 - t0)
                fwd_t.append(time.perf_counter() - t1)
            row = {
                "encode_median_s": statistics.median(enc_t),
                "forward_median_s": statistics.median(fwd_t),
                "batch": n,
                "map": use_map,
                "median_s": med,
                "agents_per_s": n / med,
                "min_s": min(times),
                "max_s": max(times),
                "runs": args.runs,
            }
            results.append(row)
            print(
                f"map={'yes' if use_map else 'no ':3s} batch={n:5d}  median {med * 1000:9.2f} ms  "
                f"{n / med:9.0f} agents/s  (runs {args.runs}, min {min(times) * 1000:.2f} ms; encode "
                f"{row['encode_median_s'] * 1000:.2f} ms, forward {row['forward_median_s'] * 1000:.2f} ms)"
            )
    out = {
        "benchmark": "predictor_batched_inference",
        "torch_threads": torch.get_num_threads(),
        "machine": {
            "cpu": platform.processor() or platform.machine(),
            "cores": os.cpu_count(),
            "python": platform.python_version(),
            "torch": torch.__version__,
        },
        "model_version": pred.model_version,
        "load_average": os.getloadavg(),
        "results": results,
    }
    Path(args.json).parent.mkdir(parents=True, exist_ok=True)
    Path(args.json).write_text(json.dumps(out, indent=2) + "\n")
    print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
