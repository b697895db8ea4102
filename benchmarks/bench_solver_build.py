"""Build time of a cache profile (`nabrt brt build --profile P`'s work) in a fresh directory.

Runs ``build_cache`` exactly as the CLI does, with the configuration defaults and the profile's
overrides, into a temporary cache root, with the default backend (the fused CPU kernel) or the torch
path (the previous default, ``--backend torch``: eager torch with the "auto" compile rule). Prints
and writes the wall time (solve, storage and the manifest's accuracy check), the solve's own wall
time and ns per node-step, the per-entry time, the load before and after, and — from the per-entry
time — an estimate for a profile with more entries (``--estimate-entries``).

    .venv/bin/python benchmarks/bench_solver_build.py --profile demo --json benchmarks/results/build_demo.json
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import tempfile
import time
from pathlib import Path

from nabrt.brt_cache.cache import build_cache, read_manifest
from nabrt.brt_cache.profiles import PROFILES
from nabrt.common.config import load_config


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--profile", choices=("default", "small", "demo"), default="demo")
    ap.add_argument("--backend", choices=("auto", "torch"), default="auto")
    ap.add_argument(
        "--threads", type=int, default=None, help="solver.threads (default: the configuration's, 0 = chosen)"
    )
    ap.add_argument(
        "--estimate-entries", type=int, default=37, help="entries of the profile to estimate (default 37)"
    )
    ap.add_argument("--json", default="bench_solver_build.json")
    args = ap.parse_args()
    overrides = PROFILES[args.profile]() if args.profile in PROFILES else {}
    if args.threads is not None:
        overrides["solver.threads"] = args.threads
    with tempfile.TemporaryDirectory() as tmp:
        cfg = load_config(env={}, overrides={**overrides, "cache.dir": tmp})
        load0 = os.getloadavg()
        t0 = time.perf_counter()
        directory = build_cache(cfg, progress=False, backend=args.backend)
        wall = time.perf_counter() - t0
        m = read_manifest(directory)
    n = len(m["entries"])
    solve = m.get("solve", {})
    check = m.get("accuracy_check", {}).get("this_grid", {})
    solve_wall = float(solve.get("last_build_wall_s", float("nan")))
    per_entry = solve_wall / n
    out = {
        "machine": platform.platform(),
        "cpus": os.cpu_count(),
        "profile": args.profile,
        "backend": args.backend,
        "overrides": overrides,
        "grid": m["params"]["grid"]["shape"],
        "scheme": m["params"]["scheme"],
        "entries": n,
        "build_wall_s": wall,
        "solve_wall_s": solve_wall,
        "solve": solve,
        "accuracy_check_wall_s": check.get("wall_s"),
        "accuracy_check": check,
        "per_entry_solve_s": per_entry,
        "load_before": load0,
        "load_after": os.getloadavg(),
        "estimate": {
            "entries": args.estimate_entries,
            "solve_s": per_entry * args.estimate_entries,
            "note": "per-entry solve time x entries (same grid and scheme); the accuracy check and "
            "storage come on top",
        },
        "time": time.strftime("%FT%TZ", time.gmtime()),
    }
    print(
        f"{args.profile} profile, backend {args.backend}: {n} entries on {'x'.join(map(str, out['grid']))}, "
        f"build {wall:.1f} s (solve {solve_wall:.1f} s = {per_entry:.1f} s per entry, "
        f"{solve.get('ns_per_node_step')} ns per node-step, {solve.get('backend')} {solve.get('threads')} threads; "
        f"accuracy check {check.get('wall_s')} s); load {load0[0]:.1f} -> {out['load_after'][0]:.1f}; "
        f"{args.estimate_entries} entries would take about {per_entry * args.estimate_entries / 60:.1f} min of solve"
    )
    Path(args.json).parent.mkdir(parents=True, exist_ok=True)
    with open(args.json, "w") as fh:
        json.dump(out, fh, indent=1)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
