"""Lookup throughput: value and gradient of the union of 1 and of 8 entries, batched, on one thread.

Builds (or reuses) the small-profile cache under a temporary NABRT_HOME unless ``--cache`` names
one, then times ``BRTSet.lookup`` on uniformly random in-grid states. numba, numpy (BLAS/OpenMP) and
torch run on one thread. The first call (numba compiling the kernel, or loading it from its on-disk
cache) is timed on its own; ``--fresh-numba-cache`` points numba at an empty cache directory so that
it measures a real compile. Prints the median over ``--runs`` of the wall time and of the process's
CPU time (on a shared machine the wall time also counts the time other jobs hold the core) with the
load average, and writes JSON.

    .venv/bin/python benchmarks/bench_solver_lookup.py --cache DIR --runs 7 --json OUT.json
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import sys
import tempfile
import time

from _common import write_json

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "NUMBA_NUM_THREADS"):
    os.environ[_var] = "1"


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--cache", help="a cache directory (default: build the small profile in a temp dir)")
    ap.add_argument("--states", type=int, default=1_000_000)
    ap.add_argument("--entries", default="1,8", help="union sizes to time, comma-separated")
    ap.add_argument("--runs", type=int, default=7)
    ap.add_argument("--fresh-numba-cache", action="store_true", help="compile the kernel from scratch")
    ap.add_argument("--json", default="bench_solver_lookup.json")
    args = ap.parse_args()
    if args.fresh_numba_cache:
        os.environ["NUMBA_CACHE_DIR"] = tempfile.mkdtemp(prefix="nabrt_numba_")
    import numpy as np
    import torch

    torch.set_num_threads(1)
    t_import = time.perf_counter()
    from nabrt.brt_cache.lookup import BRTSet

    import_s = time.perf_counter() - t_import
    if args.cache:
        brt = BRTSet.open(args.cache)
    else:
        from nabrt.brt_cache.cache import ensure_cache
        from nabrt.brt_cache.profiles import small_overrides
        from nabrt.common.config import load_config

        tmp = tempfile.mkdtemp(prefix="nabrt_bench_")
        cfg = load_config(env={}, overrides={**small_overrides(), "cache.dir": tmp})
        brt = BRTSet.open(ensure_cache(cfg, progress=False))
    g = brt.grid
    rng = np.random.default_rng(0)
    n = args.states
    states = np.stack([rng.uniform(g.lo[k], g.hi[k], n) for k in range(5)], 1)
    sizes = [int(x) for x in args.entries.split(",")]
    t0, c0 = time.perf_counter(), time.process_time()
    brt.lookup(states[:1000], [brt.entries[: max(sizes)]])
    first_call_s, first_call_cpu_s = time.perf_counter() - t0, time.process_time() - c0
    print(
        f"import {import_s:.2f} s, first call {first_call_s:.2f} s ({first_call_cpu_s:.2f} s CPU) "
        f"({'fresh numba cache: compile' if args.fresh_numba_cache else 'compile or numba cache load'})"
    )
    results = []
    for m in sizes:
        ids = brt.entries[:m]
        times, cpu = [], []
        for _ in range(args.runs):
            t, c = time.perf_counter(), time.process_time()
            r = brt.lookup(states, [ids])
            times.append(time.perf_counter() - t)
            cpu.append(time.process_time() - c)
        med, med_cpu = statistics.median(times), statistics.median(cpu)
        load = os.getloadavg()
        results.append(
            {
                "entries_in_union": len(ids),
                "times_s": times,
                "median_s": med,
                "M_states_per_s": n / med / 1e6,
                "cpu_times_s": cpu,
                "median_cpu_s": med_cpu,
                "M_states_per_cpu_s": n / med_cpu / 1e6,
                "load_avg_after": load,
                "in_grid_fraction": float(r.in_grid.mean()),
            }
        )
        print(
            f"union of {len(ids)} entries, {n} states: median {med:.3f} s over {args.runs} runs -> "
            f"{n / med / 1e6:.2f} M states/s, {n / med_cpu / 1e6:.2f} M per CPU second "
            f"(load avg {load[0]:.1f} {load[1]:.1f} {load[2]:.1f})"
        )
    impl = (
        "numba kernel" if hasattr(sys.modules["nabrt.brt_cache.lookup_kernel"], "_lookup_kernel") else "numpy"
    )
    out = {
        "machine": platform.platform(),
        "cpu_count": os.cpu_count(),
        "implementation": impl,
        "cache": str(brt.directory),
        "grid": list(g.shape),
        "cache_entries": len(brt.entries),
        "store_dtype": brt.params["store_dtype"],
        "states": n,
        "runs": args.runs,
        "threads": 1,
        "import_s": import_s,
        "first_call_s": first_call_s,
        "first_call_cpu_s": first_call_cpu_s,
        "fresh_numba_cache": args.fresh_numba_cache,
        "results": results,
    }
    return write_json(args.json, out)


if __name__ == "__main__":
    raise SystemExit(main())
