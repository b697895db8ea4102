"""CPU per pair-step of each stage of the in-process pipeline, and its pair-steps per second.

The pipeline (``services.pipeline.run_inprocess``) verifies one shipped log with the default stages
(predictor, negotiation, arbiter with the local lookup) on the demo cache profile. Each stage's
``step``/``decide`` is wrapped to take its process CPU time and wall time; the pipeline's own
throughput is pair-steps over the wall time of the whole run. Run 0 warms up (compiles, loads the
cache); the median of the other runs is reported.

``--compare-backends`` runs the 'after' checkout once more with the negotiation on its numpy
reference (``NegotiationModel.backend = "numpy"``) and compares the verdicts: what the compiled
kernel changes, apart from every other change between the checkouts.

``--logs a|fleet|PATH,PATH…`` measures a fleet instead of one log: ``a`` = the four k729 files of
``bench_fleet.py`` part a (001, 004, 007, 010), ``fleet`` = every shipped TAF-BW (k729, k733) and SUMO
log. A checkout with ``services.pipeline.run_fleet_inprocess`` steps them in lockstep (one
``step_many`` per stage and one ``decide`` per frame index); one without it (the 'before') runs
``run_inprocess`` log after log, as ``nabrt eval`` did. ``--per-log`` forces the latter.

``--base DIR`` runs the same measurement a second time, in a subprocess, on another checkout of the
code (e.g. ``git worktree add /tmp/h4-base HEAD`` before a change): the two are printed side by
side, and their verdicts compared (breach, entries, degraded and reason identical; values within
1e-4). Both run on the same machine in one invocation, one after the other.

    nice -n 10 .venv/bin/python benchmarks/bench_stages.py [--runs 3] [--base /tmp/h4-base] \
        [--cache-dir DIR] [--json benchmarks/results/bench_stages.json]
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse  # noqa: E402
import json  # noqa: E402
import platform  # noqa: E402
import statistics  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402
from typing import Any  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
DEFAULT_LOG = REPO / "data/taf-bw/recorded_trackfiles/k729_2022-03-16/vehicle_tracks_004.csv"
STAGES = ("prediction", "negotiation", "arbiter")


class _Timed:
    """A stage whose ``step`` adds its CPU and wall seconds to ``acc[name]``."""

    def __init__(self, inner: Any, name: str, acc: dict[str, list[float]]) -> None:
        self.inner, self.name, self.acc = inner, name, acc

    def step(self, *args: Any) -> Any:
        c, t = time.process_time(), time.perf_counter()
        try:
            return self.inner.step(*args)
        finally:
            self.acc[self.name][0] += time.process_time() - c
            self.acc[self.name][1] += time.perf_counter() - t

    def __getattr__(self, name: str) -> Any:
        if name != "step_many" or not hasattr(self.inner, "step_many"):
            raise AttributeError(name)

        def step_many(items: Any) -> Any:
            c, t = time.process_time(), time.perf_counter()
            try:
                return self.inner.step_many(items)
            finally:
                self.acc[self.name][0] += time.process_time() - c
                self.acc[self.name][1] += time.perf_counter() - t

        return step_many


def fleet_paths(spec: str) -> list[Path]:
    """The logs of ``--logs``: ``a``, ``fleet`` or comma-separated paths."""
    if spec == "a":
        k729 = REPO / "data/taf-bw/recorded_trackfiles/k729_2022-03-16"
        return [k729 / f"vehicle_tracks_{i:03d}.csv" for i in (1, 4, 7, 10)]
    if spec == "fleet":
        out = sorted((REPO / "data/taf-bw/recorded_trackfiles").glob("k7*/vehicle_tracks_*.csv"))
        return out + sorted((REPO / "data/sumo-scenarios/recorded_trackfiles").glob("*/vehicle_tracks_*.csv"))
    return [Path(p) for p in spec.split(",") if p]


def _worker(args: argparse.Namespace) -> dict[str, Any]:
    """One implementation (whatever ``nabrt`` this interpreter imports), measured ``runs + 1`` times."""
    import nabrt.services.pipeline as pipeline
    from nabrt.brt_cache.cache import ensure_cache
    from nabrt.brt_cache.lookup import BRTSet
    from nabrt.brt_cache.profiles import demo_overrides
    from nabrt.common.config import load_config
    from nabrt.common.logs import load_log

    over = {**demo_overrides()}
    if args.cache_dir:
        over["cache.dir"] = args.cache_dir
    cfg = load_config(env={}, overrides=over)
    brt = BRTSet.open(ensure_cache(cfg, progress=False))
    paths = fleet_paths(args.logs) if args.logs else [Path(args.log)]
    logs = [load_log(p) for p in paths]
    log = logs[0]
    fleet = bool(args.logs) and hasattr(pipeline, "run_fleet_inprocess") and not args.per_log
    acc: dict[str, list[float]] = {s: [0.0, 0.0] for s in STAGES}

    base_arbiter = pipeline.Arbiter

    class TimedArbiter(base_arbiter):  # type: ignore[misc, valid-type]
        def decide(self, steps: Any, lookup: Any) -> Any:
            c, t = time.process_time(), time.perf_counter()
            try:
                return super().decide(steps, lookup)
            finally:
                acc["arbiter"][0] += time.process_time() - c
                acc["arbiter"][1] += time.perf_counter() - t

    pipeline.Arbiter = TimedArbiter  # type: ignore[misc]
    runs = []
    verdicts: list[Any] = []
    for r in range(args.runs + 1):
        pred, nego = pipeline.default_stages(cfg)
        if pred is None or nego is None:
            raise SystemExit(f"a stage failed to load (predictor {pred}, negotiation {nego}): see the log")
        if args.negotiation_backend:  # the model's game path (a checkout without it has no backend)
            nego.model.backend = args.negotiation_backend
        for s in STAGES:
            acc[s] = [0.0, 0.0]
        tp = None if pred is None else _Timed(pred, "prediction", acc)
        tn = None if nego is None else _Timed(nego, "negotiation", acc)
        c, t = time.process_time(), time.perf_counter()
        if r == 0 and args.logs:  # warm-up: the first log only (compiles, loads; not reported)
            results = [
                pipeline.run_inprocess(
                    log, args.pairs, cfg, run="bench0", predictor=tp, negotiator=tn, brt=brt
                )
            ]
        elif fleet:
            extra = {"frames_per_batch": args.frames_per_batch} if args.frames_per_batch > 1 else {}
            results = pipeline.run_fleet_inprocess(
                logs, args.pairs, cfg, run=f"bench{r}", predictor=tp, negotiator=tn, brt=brt, **extra
            )
        else:
            results = [
                pipeline.run_inprocess(
                    lg, args.pairs, cfg, run=f"bench{r}", predictor=tp, negotiator=tn, brt=brt
                )
                for lg in (logs if args.logs else [log])
            ]
        wall, cpu = time.perf_counter() - t, time.process_time() - c
        all_verdicts = sorted(
            (v for res in results for v in res.verdicts), key=lambda v: (v.log, v.seq, v.ego, v.other)
        )
        n = len(all_verdicts)
        run = {
            "pair_steps": n,
            "wall_s": wall,
            "cpu_s": cpu,
            "pair_steps_per_s": n / wall,
            "pair_steps_per_cpu_s": n / cpu if cpu else None,  # what one free core would do (under load)
            "cpu_ms_per_pair_step": {s: 1000.0 * acc[s][0] / max(n, 1) for s in STAGES},
            "wall_ms_per_pair_step": {s: 1000.0 * acc[s][1] / max(n, 1) for s in STAGES},
        }
        run["cpu_ms_per_pair_step"]["pipeline_total"] = 1000.0 * cpu / max(n, 1)
        print(
            f"  run {r}{' (warm-up)' if r == 0 else ''}: {n} pair-steps, {n / wall:.0f}/s wall, "
            + ", ".join(f"{s} {v:.3f}" for s, v in run["cpu_ms_per_pair_step"].items())
            + " CPU ms/pair-step",
            file=sys.stderr,
            flush=True,
        )
        if r:
            runs.append(run)
        verdicts = [
            [
                f"{v.log}/{int(v.seq)}" if args.logs else int(v.seq),
                int(v.ego),
                int(v.other),
                [
                    [m.monitor, bool(m.breach), list(m.entries), bool(m.degraded), m.reason, m.value]
                    for m in v.monitors
                ],
            ]
            for v in all_verdicts
        ]

    def med(key: str, sub: str | None = None) -> float:
        vals = [r[key] if sub is None else r[key][sub] for r in runs]
        return round(statistics.median(vals), 4)

    return {
        "pair_steps": runs[0]["pair_steps"],
        "pair_steps_per_s": med("pair_steps_per_s"),
        "pair_steps_per_cpu_s": med("pair_steps_per_cpu_s"),
        "cpu_ms_per_pair_step": {k: med("cpu_ms_per_pair_step", k) for k in runs[0]["cpu_ms_per_pair_step"]},
        "wall_ms_per_pair_step": {k: med("wall_ms_per_pair_step", k) for k in STAGES},
        "runs": runs,
        "verdicts": verdicts,
        "code": str(Path(pipeline.__file__).resolve().parents[1]),
        "mode": (f"fleet (run_fleet_inprocess, lockstep, {args.frames_per_batch} frame(s) per batch)")
        if fleet
        else "run_inprocess, log after log",
        "logs": [str(p) for p in paths] if args.logs else [str(args.log)],
        "negotiation_backend": getattr(nego.model, "backend", "numpy (no backend attribute)"),
    }


def _shim(tree: Path) -> Path:
    """A folder that imports ``nabrt`` from ``tree`` (a checkout): nabrt.common -> tree/common, etc."""
    root = Path(tempfile.mkdtemp(prefix="bench-stages-"))
    pkg = root / "nabrt"
    pkg.mkdir()
    for f in (tree / "nabrt").glob("*.py"):
        (pkg / f.name).symlink_to(f)
    for sub in ("common", "brt_cache", "services", "data"):
        (pkg / sub).symlink_to(tree / sub)
    return root


def _run_sub(args: argparse.Namespace, pythonpath: str | None, backend: str = "") -> dict[str, Any]:
    env = dict(os.environ)
    if pythonpath:
        env["PYTHONPATH"] = pythonpath
    with tempfile.NamedTemporaryFile(suffix=".json", delete=False) as fh:
        out = fh.name
    cmd = [sys.executable, __file__, "--worker", out, "--runs", str(args.runs), "--log", str(args.log)]
    cmd += ["--pairs", args.pairs] + (["--cache-dir", args.cache_dir] if args.cache_dir else [])
    cmd += (["--logs", args.logs] if args.logs else []) + (["--per-log"] if args.per_log else [])
    cmd += ["--frames-per-batch", str(args.frames_per_batch)]
    cmd += ["--negotiation-backend", backend] if backend else []
    subprocess.run(cmd, env=env, check=True, cwd="/")
    doc = json.loads(Path(out).read_text())
    os.unlink(out)
    return doc


def _compare(a: list[Any], b: list[Any]) -> dict[str, Any]:
    """Verdicts of two implementations: same keys; breach/entries/degraded/reason equal; max |dV|."""
    if [v[:3] for v in a] != [v[:3] for v in b]:
        return {"same_pair_steps": False}
    differ, dv = 0, 0.0
    for va, vb in zip(a, b):
        for ma, mb in zip(va[3], vb[3]):
            if ma[:5] != mb[:5]:
                differ += 1
            dv = max(dv, abs(ma[5] - mb[5]))
    return {"same_pair_steps": True, "monitor_verdicts_differing": differ, "max_abs_value_diff": dv}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=3, help="measured runs (after one warm-up)")
    ap.add_argument("--log", default=str(DEFAULT_LOG))
    ap.add_argument("--pairs", default="auto")
    ap.add_argument("--logs", default="", help="a fleet: 'a', 'fleet' or comma-separated paths (see above)")
    ap.add_argument("--per-log", action="store_true", help="fleet logs one after the other (run_inprocess)")
    ap.add_argument(
        "--frames-per-batch",
        type=int,
        default=1,
        help="fleet mode: consecutive frames of every log per batch (run_fleet_inprocess; 'after' only)",
    )
    ap.add_argument("--cache-dir", default="", help="cache.dir of the demo cache (built if missing)")
    ap.add_argument("--base", default="", help="another checkout to measure side by side (the 'before')")
    ap.add_argument("--after", default="", help="the checkout to measure as 'after' (default: this one)")
    ap.add_argument("--json", default=str(REPO / "benchmarks" / "results" / "bench_stages.json"))
    ap.add_argument("--worker", default="", help=argparse.SUPPRESS)
    ap.add_argument("--negotiation-backend", default="", help=argparse.SUPPRESS)
    ap.add_argument(
        "--compare-backends",
        action="store_true",
        help="also run the 'after' checkout with the numpy negotiation reference, and compare verdicts",
    )
    args = ap.parse_args()
    if args.worker:
        Path(args.worker).write_text(json.dumps(_worker(args)))
        return 0

    load0 = os.getloadavg()
    results: dict[str, Any] = {}
    if args.base:
        print(f"before: {args.base}", file=sys.stderr)
        results["before"] = _run_sub(args, str(_shim(Path(args.base).resolve())))
    print(f"after: {args.after or REPO}", file=sys.stderr)
    after_path = str(_shim(Path(args.after).resolve())) if args.after else None
    results["after"] = _run_sub(args, after_path)
    if args.compare_backends:
        print("after, negotiation on the numpy reference", file=sys.stderr)
        results["after_numpy"] = _run_sub(args, after_path, "numpy")
    load1 = os.getloadavg()

    names = list(results)
    what = f"{len(fleet_paths(args.logs))} logs ({args.logs})" if args.logs else Path(args.log).name
    print(f"\n{what}, pairs={args.pairs}, demo cache, {args.runs} runs (median), CPU ms per pair-step")
    print(f"{'':24s}" + "".join(f"{n:>12s}" for n in names))
    for k in results["after"]["cpu_ms_per_pair_step"]:
        print(f"{k:24s}" + "".join(f"{results[n]['cpu_ms_per_pair_step'][k]:12.3f}" for n in names))
    print(f"{'pair-steps/s (wall)':24s}" + "".join(f"{results[n]['pair_steps_per_s']:12.0f}" for n in names))
    print(f"{'pair-steps/CPU-s':24s}" + "".join(f"{results[n]['pair_steps_per_cpu_s']:12.0f}" for n in names))
    print(f"{'pair-steps':24s}" + "".join(f"{results[n]['pair_steps']:12d}" for n in names))
    doc: dict[str, Any] = {
        "benchmark": "in-process pipeline, CPU per pair-step per stage",
        "log": args.logs
        or (str(Path(args.log).relative_to(REPO)) if Path(args.log).is_relative_to(REPO) else args.log),
        "pairs": args.pairs,
        "checkouts": {n: results[n]["code"] for n in results},
        "profile": "demo",
        "runs": args.runs,
        "machine": {
            "platform": platform.platform(),
            "processor": platform.processor() or platform.machine(),
            "python": platform.python_version(),
            "os_cpu_count": os.cpu_count(),
            "load_avg_1m_start": load0[0],
            "load_avg_1m_end": load1[0],
        },
    }
    if "before" in results:
        cmp = _compare(results["before"]["verdicts"], results["after"]["verdicts"])
        print(f"verdicts before vs after: {cmp}")
        doc["verdicts_before_vs_after"] = cmp
    if "after_numpy" in results:
        cmp = _compare(results["after_numpy"]["verdicts"], results["after"]["verdicts"])
        print(f"verdicts after (kernel) vs after (numpy reference): {cmp}")
        doc["verdicts_kernel_vs_numpy"] = cmp
    for n in names:
        results[n].pop("verdicts")
    doc.update(results)
    out = Path(args.json)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(doc, indent=1) + "\n")
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
