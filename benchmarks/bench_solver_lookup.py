"""Lookup throughput: value and gradient of the union of 8 entries, batched, on one core.

Builds (or reuses) the small-profile cache under a temporary NABRT_HOME unless ``--cache`` names
one, then times ``BRTSet.lookup`` on uniformly random in-grid states. Prints the median over
``--runs`` and writes JSON.

    .venv/bin/python benchmarks/bench_solver_lookup.py --json bench_solver_lookup.json
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import tempfile
import time

os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np  # noqa: E402


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--cache", help="a cache directory (default: build the small profile in a temp dir)")
    ap.add_argument("--states", type=int, default=1_000_000)
    ap.add_argument("--entries", type=int, default=8)
    ap.add_argument("--runs", type=int, default=3)
    ap.add_argument("--json", default="bench_solver_lookup.json")
    args = ap.parse_args()
    from brt_cache.lookup import BRTSet

    tmp = None
    if args.cache:
        brt = BRTSet.open(args.cache)
    else:
        from brt_cache.cache import ensure_cache
        from brt_cache.profiles import small_overrides
        from common.config import load_config

        tmp = tempfile.mkdtemp(prefix="nabrt_bench_")
        cfg = load_config(env={}, overrides={**small_overrides(), "cache.dir": tmp})
        brt = BRTSet.open(ensure_cache(cfg, progress=False))
    g = brt.grid
    rng = np.random.default_rng(0)
    n = args.states
    states = np.stack([rng.uniform(g.lo[k], g.hi[k], n) for k in range(5)], 1)
    ids = brt.entries[: args.entries]
    brt.lookup(states[:1000], [ids])
    times = []
    for _ in range(args.runs):
        t0 = time.perf_counter()
        r = brt.lookup(states, [ids])
        times.append(time.perf_counter() - t0)
    med = statistics.median(times)
    out = {"machine": platform.platform(), "cache": str(brt.directory), "grid": list(g.shape),
           "store_dtype": brt.params["store_dtype"], "states": n, "entries_in_union": len(ids), "runs": args.runs,
           "times_s": times, "median_s": med, "M_states_per_s": n / med / 1e6, "load_avg": os.getloadavg(),
           "in_grid_fraction": float(r.in_grid.mean())}
    print(f"union of {len(ids)} entries, {n} states: median {med:.3f} s over {args.runs} runs -> "
          f"{out['M_states_per_s']:.2f} M states/s (load avg {os.getloadavg()[0]:.1f})")
    with open(args.json, "w") as fh:
        json.dump(out, fh, indent=1)
    print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
