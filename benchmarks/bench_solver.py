"""`nabrt brt solve` with its default flags and hj_reachability 0.7.0 side by side, in one sitting.

Every solve runs in its own subprocess, one after the other, alternating the solvers run by run, on
the problem of NOTES.md: bounds a_r [-4, 2], delta_f [-0.3, 0.3], a_h [-4, 2], omega_h [-0.4, 0.4],
no lateral-acceleration limit; x, y in [-15, 15], psi periodic, speeds in [0, 18]; disc target of
radius 3 m; horizon 2 s. nabrt is run as the command line a user types — `python -m nabrt brt
solve` with only the grid, the model and `--accuracy` (configuration defaults, no NABRT_*
variables) — so the benchmark measures exactly the CLI's default path. Per accuracy it prints the
median solve wall time (each solver's own JIT/compile included: hj_reachability's jit, numba's cached
kernel), the median process wall time, ns per node-step, the speedup, and the sign agreement and
max |difference| of the two arrays; the load average before and after every run; optionally the
torch path (the previous default: eager torch, "auto" compile rule) as the "before" figure, a
batched vs one-at-a-time run, and the exact advection check. Writes JSON.

    .venv/bin/python benchmarks/bench_solver.py --shape 25,25,13,9,9 --runs 2 \\
        --json benchmarks/results/bench_solver_default_path.json
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

PROBLEM = {"horizon_s": 2.0, "extent_m": 15.0, "v_max": 18.0, "radius_m": 3.0}
BOUNDS = {"a_r": (-4.0, 2.0), "delta_f": (-0.3, 0.3), "a_h": (-4.0, 2.0), "omega_h": (-0.4, 0.4)}
REPO = Path(__file__).resolve().parents[1]


def cli_command(shape: tuple[int, ...], accuracy: str, out: str) -> list[str]:
    """The user's command: grid, model and accuracy only."""
    b = BOUNDS
    return [
        sys.executable,
        "-m",
        "nabrt",
        "brt",
        "solve",
        "--shape",
        ",".join(map(str, shape)),
        "--extent-xy",
        str(PROBLEM["extent_m"]),
        "--v-max",
        str(PROBLEM["v_max"]),
        "--radius",
        str(PROBLEM["radius_m"]),
        "--horizon",
        str(PROBLEM["horizon_s"]),
        f"--a-r={b['a_r'][0]},{b['a_r'][1]}",
        f"--delta-f={b['delta_f'][0]},{b['delta_f'][1]}",
        f"--a-h={b['a_h'][0]},{b['a_h'][1]}",
        f"--omega-h={b['omega_h'][0]},{b['omega_h'][1]}",
        "--a-lat-max",
        "0",
        "--accuracy",
        accuracy,
        "--out",
        out,
    ]


def _clean_env() -> dict[str, str]:
    return {k: v for k, v in os.environ.items() if not k.startswith("NABRT_")}


def _parse_cli(text: str) -> dict:
    """The solve figures the CLI prints (``backend fused (2 threads), steps N (dt ...), wall X s, Y ns ...``)."""
    out: dict = {}
    for line in text.splitlines():
        if line.startswith("backend "):
            head, _, rest = line.partition(", steps ")
            out["backend"] = head.split()[1]
            out["threads"] = int(head.split("(")[1].split()[0]) if "(" in head else None
            out["steps"] = int(rest.split()[0])
            out["wall_s"] = float(rest.split("wall ")[1].split(" s")[0])
            out["ns_per_node_step_cli"] = float(rest.split("s, ")[1].split(" ns")[0])
            out["peak_rss_gb"] = float(rest.split("peak RSS ")[1].split(" GB")[0])
    if "wall_s" not in out:
        raise RuntimeError(f"could not read the CLI's output:\n{text}")
    return out


def _worker(which: str, shape: tuple[int, ...], accuracy: str, out: str, batch: int) -> None:
    t0 = time.perf_counter()
    if which == "hj":
        from nabrt.brt_cache.hj_reference import hj_solve_relative

        V, info = hj_solve_relative(
            shape, PROBLEM["horizon_s"], PROBLEM["extent_m"], PROBLEM["v_max"], PROBLEM["radius_m"], accuracy
        )
        np.save(out, V.astype(np.float32))
        res = {"wall_s": info["wall_s"]}
    else:  # the library with a chosen backend: "torch" is the previous default path
        from nabrt.brt_cache.grid import relative_grid
        from nabrt.brt_cache.solver import ACCURACY, RelativeSystem, solve_brt, target_values
        from nabrt.common.dynamics import HumanBounds, RobotLimits

        class Car:
            l_r_m, l_f_m = 1.738, 1.058

        g = relative_grid(shape, PROBLEM["extent_m"], PROBLEM["extent_m"], PROBLEM["v_max"])
        b = BOUNDS
        humans = [HumanBounds(*b["a_h"], *b["omega_h"])] * batch
        system = RelativeSystem(g, Car, RobotLimits(*b["a_r"], b["delta_f"][1]), humans, PROBLEM["v_max"])
        V, stats = solve_brt(
            system,
            target_values(g, "disc", radius_m=PROBLEM["radius_m"]),
            PROBLEM["horizon_s"],
            ACCURACY[accuracy],
            backend=which,
        )
        np.save(out, V[0])
        res = {
            "wall_s": stats.wall_s,
            "steps": stats.steps,
            "compile_s": stats.compile_s,
            "backend": stats.backend,
            "threads": stats.threads,
        }
    res["worker_wall_s"] = time.perf_counter() - t0
    res["peak_rss_gb"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20
    print(json.dumps(res))


def _run(kind: str, shape, accuracy: str, out: str, batch: int = 1) -> dict:
    load = os.getloadavg()
    t0 = time.perf_counter()
    if kind == "cli":
        res = subprocess.run(
            cli_command(shape, accuracy, out),
            capture_output=True,
            text=True,
            env=_clean_env(),
            cwd=REPO,
            check=False,
        )
        if res.returncode != 0:
            raise RuntimeError(f"nabrt brt solve failed:\n{res.stderr[-3000:]}")
        r = _parse_cli(res.stdout)
    else:
        cmd = [
            sys.executable,
            __file__,
            "--worker",
            kind,
            "--shape",
            ",".join(map(str, shape)),
            "--accuracy",
            accuracy,
            "--out",
            out,
            "--batch",
            str(batch),
        ]
        res = subprocess.run(cmd, capture_output=True, text=True, env=_clean_env(), check=False)
        if res.returncode != 0:
            raise RuntimeError(f"{kind} worker failed:\n{res.stderr[-3000:]}")
        r = json.loads(res.stdout.strip().splitlines()[-1])
    r["process_wall_s"] = time.perf_counter() - t0
    r["load_before"] = load
    r["load_after"] = os.getloadavg()
    return r


def _steps_of(shape, accuracy) -> int:
    from nabrt.brt_cache.grid import relative_grid
    from nabrt.brt_cache.solver import RelativeSystem, _time_step
    from nabrt.common.dynamics import HumanBounds, RobotLimits

    class Car:
        l_r_m, l_f_m = 1.738, 1.058

    g = relative_grid(shape, PROBLEM["extent_m"], PROBLEM["extent_m"], PROBLEM["v_max"])
    b = BOUNDS
    s = RelativeSystem(
        g,
        Car,
        RobotLimits(*b["a_r"], b["delta_f"][1]),
        [HumanBounds(*b["a_h"], *b["omega_h"])],
        PROBLEM["v_max"],
    )
    return _time_step(s, PROBLEM["horizon_s"], 0.75)[2]


def _float16_cost(V: np.ndarray, shape) -> dict:
    from nabrt.brt_cache.cache import _round_down_f16
    from nabrt.brt_cache.grid import relative_grid
    from nabrt.brt_cache.lookup import interpolate

    h = _round_down_f16(V)
    g = relative_grid(shape, PROBLEM["extent_m"], PROBLEM["extent_m"], PROBLEM["v_max"])
    rng = np.random.default_rng(0)
    n = 200_000
    s = np.stack(
        [
            rng.uniform(-15, 15, n),
            rng.uniform(-15, 15, n),
            rng.uniform(-np.pi, np.pi, n),
            rng.uniform(0, 18, n),
            rng.uniform(0, 18, n),
        ],
        1,
    )
    v32 = interpolate(g, V, s)[0]
    v16 = interpolate(g, h, s)[0]
    return {
        "node_sign_flips": int(((h < 0) != (V < 0)).sum()),
        "nodes": int(V.size),
        "lookup_sign_flips": int(((v16 < 0) != (v32 < 0)).sum()),
        "lookups": n,
        "max_abs_diff": float(np.max(np.abs(h.astype(np.float32) - V))),
    }


def _compare(a: np.ndarray, b: np.ndarray) -> dict:
    d = np.abs(a - b)
    return {
        "sign_agreement": float(((a < 0) == (b < 0)).mean()),
        "max_abs_diff": float(d.max()),
        "max_abs_diff_interior": float(d[2:-2, 2:-2, :, 1:-1, 1:-1].max()),
        "unsafe_fraction": [float((a < 0).mean()), float((b < 0).mean())],
    }


def _med(rows: list[dict], key: str) -> float:
    return float(statistics.median(r[key] for r in rows))


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--worker", choices=("hj", "torch", "fused"))
    ap.add_argument("--shape", default="25,25,13,9,9")
    ap.add_argument("--accuracy", default=None)
    ap.add_argument("--accuracies", default="low,high")
    ap.add_argument("--runs", type=int, default=2, help="runs per solver and accuracy (medians)")
    ap.add_argument(
        "--torch-runs", type=int, default=1, help="runs of the torch path, the previous default (0: skip)"
    )
    ap.add_argument("--out")
    ap.add_argument("--batch", type=int, default=1)
    ap.add_argument(
        "--batch-test", type=int, default=4, help="entries for batched vs one at a time (0: skip)"
    )
    ap.add_argument("--exact", action="store_true", help="also the exact advection check (31x31x8x5x5)")
    ap.add_argument("--json", default="bench_solver.json")
    args = ap.parse_args()
    shape = tuple(int(v) for v in args.shape.split(","))
    if args.worker:
        _worker(args.worker, shape, args.accuracy, args.out, args.batch)
        return 0
    nodes = int(np.prod(shape))
    results: dict = {
        "machine": platform.platform(),
        "cpus": os.cpu_count(),
        "problem": PROBLEM,
        "bounds": BOUNDS,
        "shape": list(shape),
        "nodes": nodes,
        "time": time.strftime("%FT%TZ", time.gmtime()),
        "runs": args.runs,
        "load_avg_start": os.getloadavg(),
        "cli_command": " ".join(cli_command(shape, "ACCURACY", "OUT.npy")[1:]),
        "note": "wall_s: the solve as each solver reports it (hj_reachability: hj.solve incl. its jit; "
        "nabrt: solve_brt's wall incl. kernel load); process_wall_s: the whole subprocess "
        "(imports included). ns per node-step uses nabrt's step count for both (CFL 0.75).",
    }

    def save() -> None:
        results["load_avg_end"] = os.getloadavg()
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        with open(args.json, "w") as fh:  # partial results survive an interrupted run
            json.dump(results, fh, indent=1)

    with tempfile.TemporaryDirectory() as tmp:
        for acc in args.accuracies.split(","):
            steps = _steps_of(shape, acc)
            row: dict = {"steps": steps, "cli": [], "hj": []}
            for k in range(args.runs):
                for which in ("cli", "hj") if k % 2 == 0 else ("hj", "cli"):
                    r = _run(which, shape, acc, f"{tmp}/{which}_{acc}.npy")
                    r["ns_per_node_step"] = r["wall_s"] * 1e9 / (nodes * steps)
                    row[which].append(r)
                    print(
                        f"{acc:5s} {which:5s} run {k + 1}: solve {r['wall_s']:.1f} s, process "
                        f"{r['process_wall_s']:.1f} s, {r['ns_per_node_step']:.0f} ns/node-step"
                        f"{' (' + str(r.get('backend')) + ', ' + str(r.get('threads')) + ' threads)' if which == 'cli' else ''}"
                        f"  load {r['load_before'][0]:.1f} -> {r['load_after'][0]:.1f}",
                        flush=True,
                    )
            for which in ("cli", "hj"):
                row[which + "_median"] = {
                    key: _med(row[which], key) for key in ("wall_s", "process_wall_s", "ns_per_node_step")
                }
            row["speedup_solve"] = row["hj_median"]["wall_s"] / row["cli_median"]["wall_s"]
            row["speedup_process"] = row["hj_median"]["process_wall_s"] / row["cli_median"]["process_wall_s"]
            Vn, Vh = np.load(f"{tmp}/cli_{acc}.npy"), np.load(f"{tmp}/hj_{acc}.npy")
            row.update(_compare(Vn, Vh))
            print(
                f"{acc:5s} median: nabrt {row['cli_median']['ns_per_node_step']:.1f} ns/node-step, hj_reachability "
                f"{row['hj_median']['ns_per_node_step']:.1f}: speedup {row['speedup_solve']:.1f}x (solve), "
                f"{row['speedup_process']:.1f}x (process); sign agreement {100 * row['sign_agreement']:.3f}%, "
                f"max |diff| {row['max_abs_diff']:.2e} (interior {row['max_abs_diff_interior']:.2e})",
                flush=True,
            )
            if args.torch_runs > 0:
                tr = [_run("torch", shape, acc, f"{tmp}/torch_{acc}.npy") for _ in range(args.torch_runs)]
                for r in tr:
                    r["ns_per_node_step"] = r["wall_s"] * 1e9 / (nodes * steps)
                row["torch_previous_default"] = tr
                row["torch_vs_cli"] = _compare(np.load(f"{tmp}/torch_{acc}.npy"), Vn)
                print(
                    f"{acc:5s} torch path (previous default): solve {_med(tr, 'wall_s'):.1f} s, "
                    f"{_med(tr, 'ns_per_node_step'):.0f} ns/node-step; vs the fused kernel: max |diff| "
                    f"{row['torch_vs_cli']['max_abs_diff']:.2e}, sign agreement "
                    f"{100 * row['torch_vs_cli']['sign_agreement']:.4f}%",
                    flush=True,
                )
            if acc == "low":
                row["float16"] = _float16_cost(Vn, shape)
            results[acc] = row
            save()
        if args.batch_test > 1:
            B = args.batch_test
            one = _run("fused", shape, "low", f"{tmp}/b1.npy", batch=1)
            many = _run("fused", shape, "low", f"{tmp}/bB.npy", batch=B)
            results["batch"] = {
                "entries": B,
                "one_entry_wall_s": one["wall_s"],
                "batched_wall_s": many["wall_s"],
                "batched_per_entry_s": many["wall_s"] / B,
                "one_at_a_time_estimate_s": one["wall_s"] * B,
                "batched_peak_rss_gb": many["peak_rss_gb"],
                "load": [one["load_before"], many["load_after"]],
            }
            print(
                f"batch of {B} (low, fused): {many['wall_s']:.1f} s batched vs {one['wall_s'] * B:.1f} s one at a "
                f"time ({one['wall_s']:.1f} s each)",
                flush=True,
            )
            save()
    if args.exact:
        from nabrt.brt_cache.exact import exact_check

        results["exact"] = {}
        for acc in ("low", "high"):
            r = exact_check((31, 31, 8, 5, 5), acc)
            results["exact"][acc] = r
            print(
                f"exact advection 31x31x8x5x5 {acc}: sign wrong {100 * r['sign_disagreement']:.2f}%, tube/exact "
                f"(clear) {r['tube_size_ratio_clear']:.3f}, missed clear unsafe "
                f"{100 * r['missed_clear_unsafe_fraction']:.2f}%",
                flush=True,
            )
    save()
    print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
