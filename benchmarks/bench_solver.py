"""nabrt's torch solver and hj_reachability 0.7.0 side by side on the 5-D relative dynamics.

Each solve runs in its own subprocess (so each peak RSS is its own), one after the other, on the
problem of NOTES.md: bounds a_r [-4, 2], delta_f [-0.3, 0.3], a_h [-4, 2], omega_h [-0.4, 0.4];
x, y in [-15, 15], psi periodic, speeds in [0, 18]; disc target of radius 3 m; horizon 2 s.
Prints wall time (including each solver's JIT/compile), ns per node-step, peak RSS, the time
ratio and the sign agreement / max difference of the two arrays, plus batched vs one-at-a-time
and float16 vs float32 storage. Writes JSON.

    .venv/bin/python benchmarks/bench_solver.py --json bench_solver.json
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

PROBLEM = dict(horizon_s=2.0, extent_m=15.0, v_max=18.0, radius_m=3.0)


def _worker(which: str, shape: tuple[int, ...], accuracy: str, out: str, batch: int, compile_mode: str) -> None:
    t0 = time.perf_counter()
    if which == "hj":
        from nabrt.brt_cache.hj_reference import hj_solve_relative

        V, info = hj_solve_relative(shape, PROBLEM["horizon_s"], PROBLEM["extent_m"], PROBLEM["v_max"],
                                    PROBLEM["radius_m"], accuracy)
        steps = None
        compile_s = None
        np.save(out, V.astype(np.float32))
    else:
        from nabrt.brt_cache.grid import relative_grid
        from nabrt.brt_cache.solver import ACCURACY, RelativeSystem, solve_brt, target_values
        from nabrt.common.dynamics import HumanBounds, RobotLimits

        class Car:
            l_r_m, l_f_m = 1.738, 1.058

        g = relative_grid(shape, PROBLEM["extent_m"], PROBLEM["extent_m"], PROBLEM["v_max"])
        humans = [HumanBounds(-4.0, 2.0, -0.4, 0.4)] * batch
        system = RelativeSystem(g, Car, RobotLimits(-4.0, 2.0, 0.3), humans, PROBLEM["v_max"])
        V, stats = solve_brt(system, target_values(g, "disc", radius_m=PROBLEM["radius_m"]), PROBLEM["horizon_s"],
                             ACCURACY[accuracy], compile=compile_mode)
        steps = stats.steps
        compile_s = stats.compile_s
        np.save(out, V[0])
    wall = time.perf_counter() - t0
    print(json.dumps({"wall_s": wall, "steps": steps, "compile_s": compile_s,
                      "peak_rss_gb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20}))


def _run(which, shape, accuracy, out, batch=1, compile_mode="auto") -> dict:
    cmd = [sys.executable, __file__, "--worker", which, "--shape", ",".join(map(str, shape)), "--accuracy", accuracy,
           "--out", out, "--batch", str(batch), "--compile", compile_mode]
    env = {**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parents[1])}
    res = subprocess.run(cmd, capture_output=True, text=True, env=env, check=False)
    if res.returncode != 0:
        raise RuntimeError(f"{which} worker failed:\n{res.stderr[-3000:]}")
    return json.loads(res.stdout.strip().splitlines()[-1])


def _steps_of(shape, accuracy) -> int:
    from nabrt.brt_cache.grid import relative_grid
    from nabrt.brt_cache.solver import RelativeSystem
    from nabrt.common.dynamics import HumanBounds, RobotLimits

    class Car:
        l_r_m, l_f_m = 1.738, 1.058

    g = relative_grid(shape, PROBLEM["extent_m"], PROBLEM["extent_m"], PROBLEM["v_max"])
    s = RelativeSystem(g, Car, RobotLimits(-4.0, 2.0, 0.3), [HumanBounds(-4.0, 2.0, -0.4, 0.4)], PROBLEM["v_max"])
    rate = max(float(np.max(sum(np.broadcast_to(a, g.shape) / dx for a, dx in zip(s.dissipation(), g.spacings)))), 1e-9)
    return int(np.ceil(PROBLEM["horizon_s"] / (0.75 / rate) - 1e-9))


def _float16_cost(V: np.ndarray, shape) -> dict:
    from nabrt.brt_cache.cache import _round_down_f16
    from nabrt.brt_cache.grid import relative_grid
    from nabrt.brt_cache.lookup import interpolate

    h = _round_down_f16(V)
    g = relative_grid(shape, PROBLEM["extent_m"], PROBLEM["extent_m"], PROBLEM["v_max"])
    rng = np.random.default_rng(0)
    n = 200_000
    s = np.stack([rng.uniform(-15, 15, n), rng.uniform(-15, 15, n), rng.uniform(-np.pi, np.pi, n),
                  rng.uniform(0, 18, n), rng.uniform(0, 18, n)], 1)
    v32 = interpolate(g, V, s)[0]
    v16 = interpolate(g, h, s)[0]
    return {"node_sign_flips": int(((h < 0) != (V < 0)).sum()), "nodes": int(V.size),
            "lookup_sign_flips": int(((v16 < 0) != (v32 < 0)).sum()), "lookups": n,
            "lookup_f16_unsafe_f32_safe": int(((v16 < 0) & (v32 >= 0)).sum()),
            "lookup_f16_safe_f32_unsafe": int(((v16 >= 0) & (v32 < 0)).sum()),
            "max_abs_diff": float(np.max(np.abs(h.astype(np.float32) - V)))}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--worker", choices=("hj", "nabrt"))
    ap.add_argument("--shape", default="31,31,15,9,9")
    ap.add_argument("--accuracy", default=None)
    ap.add_argument("--accuracies", default="low,high")
    ap.add_argument("--out")
    ap.add_argument("--batch", type=int, default=1)
    ap.add_argument("--batch-test", type=int, default=4, help="entries for the batched vs one-at-a-time run (0: skip)")
    ap.add_argument("--compile", default="auto", choices=("auto", "on", "off"))
    ap.add_argument("--json", default="bench_solver.json")
    args = ap.parse_args()
    shape = tuple(int(v) for v in args.shape.split(","))
    if args.worker:
        _worker(args.worker, shape, args.accuracy, args.out, args.batch, args.compile)
        return 0
    nodes = int(np.prod(shape))
    results = {"machine": platform.platform(), "cpus": os.cpu_count(), "problem": PROBLEM, "shape": list(shape),
               "time": time.strftime("%FT%TZ", time.gmtime()), "runs": 1, "load_avg_start": os.getloadavg()}
    with tempfile.TemporaryDirectory() as tmp:
        for acc in args.accuracies.split(","):
            steps = _steps_of(shape, acc)
            rk = {"low": 1, "medium": 2, "high": 3}[acc]
            row = {"steps": steps}
            for which in ("nabrt", "hj"):
                r = _run(which, shape, acc, f"{tmp}/{which}_{acc}.npy", compile_mode=args.compile)
                r["ns_per_node_step"] = r["wall_s"] * 1e9 / (nodes * steps)
                row[which] = r
                print(f"{acc:5s} {which:6s} wall {r['wall_s']:.1f} s (compile {r.get('compile_s')}) "
                      f"{r['ns_per_node_step']:.0f} ns/node-step "
                      f"(steps {steps}, RK{rk})  peak RSS {r['peak_rss_gb']:.2f} GB", flush=True)
            Vn, Vh = np.load(f"{tmp}/nabrt_{acc}.npy"), np.load(f"{tmp}/hj_{acc}.npy")
            d = np.abs(Vn - Vh)
            row["speedup"] = row["hj"]["wall_s"] / row["nabrt"]["wall_s"]
            row["sign_agreement"] = float(((Vn < 0) == (Vh < 0)).mean())
            row["max_abs_diff"] = float(d.max())
            row["max_abs_diff_interior"] = float(d[2:-2, 2:-2, :, 1:-1, 1:-1].max())
            print(f"{acc:5s} speedup {row['speedup']:.1f}x  sign agreement {100 * row['sign_agreement']:.3f}%  "
                  f"max |diff| {row['max_abs_diff']:.2e} (interior {row['max_abs_diff_interior']:.2e})", flush=True)
            if acc == "low":
                row["float16"] = _float16_cost(Vn, shape)
                print(f"float16 storage: {row['float16']}", flush=True)
            results[acc] = row
            with open(args.json, "w") as fh:  # partial results survive an interrupted run
                json.dump(results, fh, indent=1)
        if args.batch_test > 1:
            B = args.batch_test
            one = _run("nabrt", shape, "low", f"{tmp}/b1.npy", batch=1, compile_mode=args.compile)
            many = _run("nabrt", shape, "low", f"{tmp}/bB.npy", batch=B, compile_mode=args.compile)
            results["batch"] = {"entries": B, "one_entry_wall_s": one["wall_s"], "batched_wall_s": many["wall_s"],
                                "batched_per_entry_s": many["wall_s"] / B,
                                "one_at_a_time_estimate_s": one["wall_s"] * B,
                                "batched_peak_rss_gb": many["peak_rss_gb"]}
            print(f"batch of {B} (low): {many['wall_s']:.1f} s batched vs {one['wall_s'] * B:.1f} s one at a time "
                  f"({one['wall_s']:.1f} s each)", flush=True)
    results["load_avg_end"] = os.getloadavg()
    with open(args.json, "w") as fh:
        json.dump(results, fh, indent=1)
    print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
