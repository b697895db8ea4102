"""Profile-band families (issue 19): family count and margin against accuracy, cache size, build time, memory.

For each (families, margin) it builds a cache (the demo grid and scheme; ``--lattice full`` keeps
the interval lattice to [-5, 3] and one omega level, so a configuration costs its families plus two
entries; ``--lattice demo`` builds the demo profile as shipped) and evaluates the tests' synthetic
scenes (``tests/eval_helpers.write_scenarios``: a colliding pair, a far pair, the yielding human),
recording per family set: build wall time, entries, bytes on disk, this process's peak RSS, the
three monitors' flags per scene, the negotiation-aware value of the yielding scene at 1.0-1.6 s
(issue 19's prototype: +0.35 / +2.13 / +1.69 / +0.79 with 4 envelopes of the kept controllers, m 0.5)
and its minimum after the braking began, and which entries the negotiation monitor used there.

    .venv/bin/python benchmarks/bench_profile_bands.py --configs 8:1.5 --json benchmarks/results/profile_bands.json
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "tests"))

YIELD_PAIR = (5, 6)
AT_MS = (1000, 1200, 1400, 1600)


def _measure(families: int, margin: float, lattice: str, root: Path, cache_root: Path | None) -> dict:
    from nabrt.brt_cache.cache import build_cache, cache_size_bytes, read_manifest
    from nabrt.brt_cache.lookup import BRTSet
    from nabrt.services.evaluation.evaluate import run_evaluation

    from eval_helpers import eval_config, write_scenarios

    extra: dict = {
        "cache.profile_families": families,
        "cache.profile_margin_mps2": margin,
        "cache.accuracy_check": False,  # the scheme check is the same for every family set
    }
    if lattice == "full":
        extra.update({"cache.a_lattice_step_mps2": 8.0, "cache.omega_levels_radps": [0.5]})
    cfg = eval_config(cache_root or root / "brt", **extra)
    load0 = os.getloadavg()
    t0 = time.perf_counter()
    d = build_cache(cfg, progress=False)
    build_s = time.perf_counter() - t0
    m = read_manifest(d)
    brt = BRTSet.open(d)
    log, pairs = write_scenarios(root / f"scen-{families}-{margin}")
    runs: list = []
    t1 = time.perf_counter()
    summary = run_evaluation(
        [log],
        cfg,
        root / f"out-{families}-{margin}",
        pairs=str(pairs),
        progress=False,
        brt=brt,
        keep_runs=runs,
    )
    eval_s = time.perf_counter() - t1
    scenes = {
        f"{p['ego']}->{p['other']}": {
            k: {"flagged": v["flagged"], "first_breach_ms": v.get("first_breach_ms")}
            for k, v in p["monitors"].items()
        }
        for p in summary["pairs"]
    }
    key = next(k for k in runs[0].verdicts if tuple(k)[-2:] == YIELD_PAIR)
    steps = []
    for v in runs[0].verdicts[key]:
        mon = {x.monitor: x for x in v.monitors}
        steps.append(
            {
                "t_ms": int(v.timestamp_ms),
                **{
                    f"{n}_value": round(float(mon[n].value), 3) for n in ("full", "prediction", "negotiation")
                },
                "negotiation_entries": list(mon["negotiation"].entries),
                "negotiation_reason": mon["negotiation"].reason,
            }
        )
    t_first = min(s["t_ms"] for s in steps)
    at = {
        str(ms): next((s["negotiation_value"] for s in steps if s["t_ms"] - t_first == ms), None)
        for ms in AT_MS
    }
    after = [s for s in steps if s["t_ms"] - t_first >= 800]
    return {
        "families": families,
        "margin_mps2": margin,
        "lattice": lattice,
        "entries": len(m["entries"]),
        "band_entries": sum(1 for e in m["entries"] if e.startswith("pb")),
        "cache_bytes": cache_size_bytes(d),
        "build_s": round(build_s, 1),
        "solve_ns_per_node_step": m.get("solve", {}).get("ns_per_node_step"),
        "eval_s": round(eval_s, 1),
        "peak_rss_mb": round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, 1),
        "load_before": [round(x, 2) for x in load0],
        "load_after": [round(x, 2) for x in os.getloadavg()],
        "scenes": scenes,
        "yield_negotiation_value_at_ms": at,
        "yield_min_after_0.8s": {
            n: min(s[f"{n}_value"] for s in after) for n in ("full", "prediction", "negotiation")
        },
        "yield_steps": steps,
    }


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--configs", default="8:1.5", help="families:margin, comma-separated (e.g. 4:0.5,8:1.5)")
    ap.add_argument("--lattice", choices=("full", "demo"), default="full")
    ap.add_argument("--json", default="profile_bands.json")
    ap.add_argument("--cache-root", default=None, help="keep the caches here (default: a temporary folder)")
    args = ap.parse_args()
    rows = []
    for spec in args.configs.split(","):
        k, m = spec.split(":")
        with tempfile.TemporaryDirectory() as tmp:
            row = _measure(
                int(k), float(m), args.lattice, Path(tmp), args.cache_root and Path(args.cache_root)
            )
        rows.append(row)
        print(
            json.dumps({k: v for k, v in row.items() if k not in ("yield_steps",)}, default=str), flush=True
        )
        Path(args.json).write_text(json.dumps({"command": " ".join(sys.argv), "rows": rows}, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
