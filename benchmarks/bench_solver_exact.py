"""Exact-solution benchmark: per scheme and resolution, the sign disagreement with the exact BRT of
the zero-bound (pure advection) problem, the tube's size relative to the exact one, and the error
(convergence order from successive resolutions). Prints a table and writes JSON.

    .venv/bin/python benchmarks/bench_solver_exact.py --json bench_solver_exact.json
"""

from __future__ import annotations

import argparse
import math
import platform
import time

from _common import write_json

from nabrt.brt_cache.exact import exact_check


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--shapes", default="21,21,15,9,9;31,31,15,9,9;41,41,15,9,9")
    ap.add_argument("--accuracies", default="low,medium,high")
    ap.add_argument("--compile", default="auto", choices=("auto", "on", "off"))
    ap.add_argument("--threads", type=int, default=0)
    ap.add_argument("--json", default="bench_solver_exact.json")
    args = ap.parse_args()
    shapes = [tuple(int(v) for v in s.split(",")) for s in args.shapes.split(";")]
    rows = []
    for acc in args.accuracies.split(","):
        prev = None
        for shape in shapes:
            r = exact_check(shape, acc, compile=args.compile, threads=args.threads)
            if prev is not None:
                r["order_mean_interior"] = math.log(
                    prev["mean_abs_error_interior"] / r["mean_abs_error_interior"]
                ) / math.log(prev["spacing_xy_m"] / r["spacing_xy_m"])
            prev = r
            rows.append(r)
            print(
                f"{acc:6s} {'x'.join(map(str, shape)):14s} dx {r['spacing_xy_m']:.3f} m  sign-wrong "
                f"{100 * r['sign_disagreement']:.2f}%  tube/exact {r['tube_size_ratio']:.3f}  missed "
                f"{100 * r['missed_unsafe_fraction']:.2f}%  clear: tube/exact {r['tube_size_ratio_clear']:.3f} missed "
                f"{100 * r['missed_clear_unsafe_fraction']:.2f}% extra {100 * r['extra_clear_safe_fraction']:.2f}%  mean|err| {r['mean_abs_error_interior']:.4f}  "
                f"max|err| {r['max_abs_error_interior']:.3f}  order {r.get('order_mean_interior', float('nan')):.2f}  "
                f"({r['wall_s']} s)",
                flush=True,
            )
    out = {
        "machine": platform.platform(),
        "processor": platform.processor(),
        "time": time.strftime("%FT%TZ", time.gmtime()),
        "problem": "zero bounds (pure advection), disc r=3, x,y in [-15,15], v in [0,18], horizon 2 s",
        "rows": rows,
    }
    return write_json(args.json, out)


if __name__ == "__main__":
    raise SystemExit(main())
