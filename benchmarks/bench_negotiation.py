"""Negotiation pair-steps on one CPU core: one at a time, and batched over pairs.

A pair-step is ``NegotiationModel.step``: belief update (eq. 8-9), the 200-controller human set,
rollouts along both paths, the follower (200 x plan) and the leader (200 x 200 robot best
responses, 20-step rollouts), Algorithm 1 and the cache entries. Inputs are real: every window of
the k733 recording's interacting pairs (stride 0.5 s): the human's logged next 3 s as its
"predicted" path (bound: the logged accelerations +-1 m/s^2), the ego's logged next 2 s as the
robot's plan, the human's logged accelerations of the last 2 s as observations. Each pair's steps
run in time order. A second, worst-case set is synthetic: a robot merging 1-5 m in front of the
human at 8-13 m/s, where every time slab of the 200 x 200 interaction is active (no pruning helps).
The process is pinned to one core and BLAS to one thread; both wall-clock and process CPU time are
reported (on a shared machine the CPU time is the per-core figure; wall includes waiting for it).

    .venv/bin/python benchmarks/bench_negotiation.py [--runs 5] [--batch 64] \
        [--json benchmarks/results/negotiation.json]

``--stage``: the in-process stage (``NegotiationStage.step``, and ``step_many`` where the tree has
it) side by side with another checkout (``--base``, e.g. ``git worktree add /tmp/base-A ea27278``),
on the same inputs: the predictor's outputs and the replay's plans of k729 file 004 (``auto``
pairs, whole log) and of a k733 window (``interacting`` pairs), made once by this tree with the
demo BRT profile and handed to both as wire messages. Each tree runs in its own process (the
editable install's package map pointed at it); rounds alternate base and this tree, so both see
the same machine load. Prints CPU ms per pair-step (medians) and whether every output (kept,
kept_mass, entries, a_intervals, degraded, belief) is identical; writes
``benchmarks/results/negotiation_fast.json``::

    nice .venv/bin/python benchmarks/bench_negotiation.py --stage --base /tmp/base-A \
        --cache-dir ~/.cache/nabrt/brt [--rounds 3] [--runs 3]
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse  # noqa: E402
import json  # noqa: E402
import platform  # noqa: E402
import statistics  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))


def _items(cfg, max_items: int):
    import numpy as np

    from nabrt.common.logs import load_log
    from nabrt.common.pairs import extract_pairs
    from nabrt.services.negotiation.logic import HumanInput, Observation, RobotPlan

    log = load_log(
        REPO / "data/taf-bw/recorded_trackfiles/k733_2018-05-02/vehicle_tracks_000.csv", half_window_s=1.0
    )
    seqs = []  # per pair: list of (t_ms, human, plan, obs)
    for pair in extract_pairs(log, interacting=True):
        h, r = log.tracks[pair.other], log.tracks[pair.ego]
        steps = []
        for t0 in range(pair.t_start_ms, pair.t_end_ms - 2000 + 1, 500):
            ih = np.nonzero((h.t_ms >= t0) & (h.t_ms <= t0 + 3000))[0]
            ir = np.nonzero((r.t_ms >= t0) & (r.t_ms <= t0 + 2000))[0]
            io = np.nonzero((h.t_ms >= t0 - 2000) & (h.t_ms <= t0))[0]
            if len(ih) < 21 or len(ir) < 21 or len(io) < 3:
                continue
            a = np.gradient(h.v, h.t_ms / 1000.0)
            lo, hi = float(a[ih].min()) - 1.0, float(a[ih].max()) + 1.0
            human = HumanInput(
                np.stack([h.x[ih], h.y[ih]], 1),
                h.v[ih],
                (lo, hi),
                (-0.1, 0.1),
                v0_mps=float(h.v[ih[0]]),
                heading_rad=float(h.psi[ih[0]]),
            )
            plan = RobotPlan(
                (r.t_ms[ir] - t0) / 1000.0,
                np.stack([r.x[ir], r.y[ir]], 1),
                r.v[ir],
                heading_rad=float(r.psi[ir[0]]),
            )
            steps.append((t0, human, plan, Observation(h.t_ms[io], a[io])))
        if steps:
            seqs.append(steps)
    n = sum(len(s) for s in seqs)
    return seqs, n


def _merges(model, n: int):
    """Synthetic worst case: one step each of n merges (robot 1-5 m ahead, merging over 1.5 s)."""
    import numpy as np

    from nabrt.services.negotiation.logic import HumanInput, Observation, RobotPlan

    rng = np.random.default_rng(0)
    tau = np.arange(model.n_steps + 1) * model.dt_s
    seqs = []
    for _ in range(n):
        dx, vh, vr = rng.uniform(1, 5), rng.uniform(8, 13), rng.uniform(8, 13)
        xs = np.linspace(0.0, 40.0, 41)
        human = HumanInput(
            np.stack([xs, np.zeros_like(xs)], 1),
            np.full(41, vh),
            (-5.0, 3.0),
            (-0.1, 0.1),
            v0_mps=vh,
            heading_rad=0.0,
        )
        plan = RobotPlan(
            tau,
            np.stack([dx + vr * tau, 3.5 * np.clip(1 - tau / 1.5, 0, 1)], 1),
            np.full(tau.size, vr),
            heading_rad=0.0,
        )
        seqs.append([(0, human, plan, Observation.empty())])
    return seqs


# ------------------------------------------------------------------ --stage: side by side with a base tree
_STAGE_INPUTS = (
    ("k729_004", "data/taf-bw/recorded_trackfiles/k729_2022-03-16/vehicle_tracks_004.csv", "auto", None),
    ("k733_window", "data/taf-bw/recorded_trackfiles/k733_2018-05-02/vehicle_tracks_000.csv", "interacting",
     (20000, 60000)),
)  # fmt: skip


def _stage_cfg(cache_dir: str | None):
    from nabrt.brt_cache.profiles import demo_overrides
    from nabrt.common.config import load_config

    over = dict(demo_overrides())
    if cache_dir:
        over["cache.dir"] = os.path.expanduser(cache_dir)
    return load_config(env={}, overrides=over)


def _record(cfg, path: str, spec: str, t_range) -> tuple[list, int]:
    """Per frame (wire frame, pairs, wire predictions, wire plans), from this tree's predictor."""
    from nabrt.common.identity import pair_steps_of_frame
    from nabrt.common.logs import load_log
    from nabrt.services.pipeline import default_stages
    from nabrt.services.replay.logic import frames_of, load_pairs, plans_for_frame

    log = load_log(REPO / path)
    pairs = load_pairs(log, spec, cfg)
    pred, _ = default_stages(cfg)
    if pred is None:
        raise SystemExit("the predictor stage is unavailable: no inputs to record")
    rec, n = [], 0
    for fr in frames_of(log, "inprocess", t_range_ms=t_range):
        present = pair_steps_of_frame((a.track_id for a in fr.agents), pairs)
        if not present:
            pred.step(fr, [])
            rec.append([fr.to_wire(), [], [], []])
            continue
        preds = pred.step(fr, sorted({o for _, o in present}))
        plans = plans_for_frame(log, fr, present, cfg)
        rec.append(
            [fr.to_wire(), [list(p) for p in present], [p.to_wire() for p in preds.values()],
             [p.to_wire() for p in plans]]
        )  # fmt: skip
        n += len(present)
    return rec, n


def _child(tree: str, inputs: str, runs: int, mode: str, cache_dir: str | None, out: str) -> int:
    """One tree's stage on the recorded inputs: CPU ms per pair-step per run, and every output."""
    import importlib

    finder = importlib.import_module("__editable___nabrt_0_1_0_finder")
    root = str(REPO)
    for k in list(finder.MAPPING):
        finder.MAPPING[k] = finder.MAPPING[k].replace(root, tree)
    import msgpack
    import numpy as np

    from nabrt.common.messages import Frame, Plan, Prediction
    from nabrt.services.negotiation import logic

    if not logic.__file__ or not logic.__file__.startswith(tree):
        raise SystemExit(f"imported {logic.__file__}, not the tree {tree}")
    cfg = _stage_cfg(cache_dir)
    model = logic.NegotiationModel(cfg)
    res_all: dict = {}
    for name, data in msgpack.unpackb(Path(inputs).read_bytes()).items():
        items = []
        for fw, pairs, preds, plans in data:
            items.append(
                (
                    Frame.from_wire(fw),
                    [tuple(p) for p in pairs],
                    {p.track_id: p for p in map(Prediction.from_wire, preds)},
                    {p.track_id: p for p in map(Plan.from_wire, plans)},
                )
            )
        n = sum(len(it[1]) for it in items)
        times, res = [], []
        for r in range(runs + 1):  # run 0 warms up (numba's cache, first allocations)
            st = logic.NegotiationStage(model)
            c = time.process_time()
            if mode == "many":
                res = st.step_many(items)
            else:
                res = [st.step(*it) for it in items]
            if r:
                times.append((time.process_time() - c) * 1000.0 / max(n, 1))
        outs = [
            [it[0].seq, list(k), m.belief_leader, list(m.kept), m.kept_mass, list(m.entries),
             np.asarray(m.a_intervals).tolist(), m.degraded]
            for it, d in zip(items, res) for k, m in d.items()
        ]  # fmt: skip
        res_all[name] = {"cpu_ms_per_pair_step": times, "pair_steps": n, "outs": outs}
    Path(out).write_text(json.dumps(res_all))
    return 0


def _compare(a: list, b: list) -> dict:
    """Outputs of two runs: identical fields, and the largest belief difference."""
    same = len(a) == len(b)
    db, n_diff = 0.0, 0
    for x, y in zip(a, b):
        if x[:2] != y[:2] or x[3:] != y[3:]:
            n_diff += 1
        db = max(db, abs(x[2] - y[2]))
    return {
        "n": len(a),
        "same_count": same,
        "rows_with_other_fields_different": n_diff,
        "max_belief_diff": db,
    }


def stage_main(args) -> int:
    import subprocess
    import tempfile

    import msgpack

    cfg = _stage_cfg(args.cache_dir)
    tmp = Path(tempfile.mkdtemp(prefix="bench_nego_"))
    inputs = tmp / "inputs.msgpack"
    rec, counts = {}, {}
    for name, path, spec, t_range in _STAGE_INPUTS:
        rec[name], counts[name] = _record(cfg, path, spec, t_range)
        print(f"recorded {name}: {len(rec[name])} frames, {counts[name]} pair-steps")
    inputs.write_bytes(msgpack.packb(rec))
    variants = [("base", args.base, "step"), ("new", str(REPO), "step"), ("new_step_many", str(REPO), "many")]
    if not args.base:
        variants = variants[1:]
    per: dict = {v[0]: {n: [] for n in rec} for v in variants}
    outs: dict = {}
    loads = [os.getloadavg()[0]]
    for rnd in range(args.rounds):
        for label, tree, mode in variants:
            out = tmp / f"{label}.json"
            cmd = [sys.executable, __file__, "--child", tree, str(inputs), str(args.runs), mode, str(out)]
            if args.cache_dir:
                cmd += ["--cache-dir", args.cache_dir]
            subprocess.run(cmd, check=True, cwd=str(REPO))
            got = json.loads(out.read_text())
            for name, r in got.items():
                per[label][name] += r["cpu_ms_per_pair_step"]
                outs.setdefault(label, {})[name] = r["outs"]
            loads.append(os.getloadavg()[0])
            print(
                f"round {rnd + 1} {label:>14}: "
                + ", ".join(f"{n} {statistics.median(v):.3f}" for n, v in got_medians(got).items())
                + f" ms CPU per pair-step (load {loads[-1]:.1f})"
            )
    res: dict = {
        "benchmark": "negotiation stage, CPU per pair-step, side by side",
        "base": args.base,
        "rounds": args.rounds,
        "runs_per_round": args.runs,
        "load_avg_1m": {"min": min(loads), "max": max(loads), "samples": loads},
        "inputs": {n: {"frames": len(rec[n]), "pair_steps": counts[n]} for n in rec},
        "cpu_ms_per_pair_step_median": {
            label: {n: round(statistics.median(v), 4) for n, v in d.items()} for label, d in per.items()
        },
        "cpu_ms_per_pair_step_all": per,
        "identical_to_base": {},
    }
    ref = "base" if args.base else "new"
    for label in outs:
        if label != ref:
            res["identical_to_base"][label] = {n: _compare(outs[ref][n], outs[label][n]) for n in rec}
    for label, d in res["cpu_ms_per_pair_step_median"].items():
        print(f"{label:>14}: " + ", ".join(f"{n} {v:.3f}" for n, v in d.items()) + " ms CPU per pair-step")
    for label, d in res["identical_to_base"].items():
        for n, c in d.items():
            print(
                f"{label} vs {ref} on {n}: {c['n']} pair-steps, {c['rows_with_other_fields_different']} with "
                f"kept/mass/entries/intervals/degraded different, max |belief diff| {c['max_belief_diff']:.3g}"
            )
    out = Path(args.json_stage)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(res, indent=2) + "\n")
    print(f"wrote {out}")
    return 0


def got_medians(got: dict) -> dict:
    return {n: r["cpu_ms_per_pair_step"] for n, r in got.items()}


def main() -> int:
    if len(sys.argv) > 1 and sys.argv[1] == "--child":
        cache = sys.argv[sys.argv.index("--cache-dir") + 1] if "--cache-dir" in sys.argv else None
        return _child(sys.argv[2], sys.argv[3], int(sys.argv[4]), sys.argv[5], cache, sys.argv[6])
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=5, help="repetitions of the whole input set")
    ap.add_argument("--batch", type=int, default=64, help="pairs per batched call")
    ap.add_argument("--cpu", type=int, default=None, help="core to pin to (default: the first allowed)")
    ap.add_argument("--json", default=str(REPO / "benchmarks" / "results" / "negotiation.json"))
    ap.add_argument("--stage", action="store_true", help="the stage side by side with --base (see above)")
    ap.add_argument("--base", default="", help="--stage: the other checkout (a git worktree)")
    ap.add_argument("--cache-dir", default=None, help="--stage: the demo BRT cache (~/.cache/nabrt/brt)")
    ap.add_argument("--rounds", type=int, default=3, help="--stage: alternations of base and this tree")
    ap.add_argument("--json-stage", default=str(REPO / "benchmarks" / "results" / "negotiation_fast.json"))
    args = ap.parse_args()
    if args.stage:
        if args.runs == 5:
            args.runs = 3
        return stage_main(args)

    allowed = sorted(os.sched_getaffinity(0))
    cpu = args.cpu if args.cpu is not None else allowed[0]
    os.sched_setaffinity(0, {cpu})

    import numpy as np

    from nabrt.common.config import load_config
    from nabrt.services.negotiation.logic import NegotiationModel

    cfg = load_config()
    model = NegotiationModel(cfg)
    seqs, n_items = _items(cfg, 10_000)
    print(f"{len(seqs)} pairs, {n_items} pair-steps from k733 (weights: {model.weights.source})")

    def measure(seqs, label):
        single_ms, single_cpu_ms, degraded = [], [], 0
        for run in range(args.runs + 1):
            for steps in seqs:
                pair = model.new_pair()
                for t0, human, plan, obs in steps:
                    c, t = time.process_time(), time.perf_counter()
                    out = model.step(pair, t0 + run, human, plan, obs)
                    dt, dc = (time.perf_counter() - t) * 1000.0, (time.process_time() - c) * 1000.0
                    if run:  # run 0 warms up
                        single_ms.append(dt)
                        single_cpu_ms.append(dc)
                        degraded += bool(out.degraded)
        flat = [s for steps in seqs for s in steps]
        B = min(args.batch, len(flat))
        per_batch, per_batch_cpu = [], []
        for run in range(args.runs + 1):
            pairs = [model.new_pair() for _ in range(B)]
            for start in range(0, len(flat) - B + 1, B):
                items = [
                    (pairs[i], 10_000_000 * run + start + 1, h, p, o)
                    for i, (_, h, p, o) in enumerate(flat[start : start + B])
                ]
                c, t = time.process_time(), time.perf_counter()
                model.step_batch(items)
                if run:
                    per_batch.append(time.perf_counter() - t)
                    per_batch_cpu.append(time.process_time() - c)
        r = {
            "single": {
                "median_ms": round(statistics.median(single_ms), 3),
                "p90_ms": round(float(np.percentile(single_ms, 90)), 3),
                "median_cpu_ms": round(statistics.median(single_cpu_ms), 3),
                "n": len(single_ms),
                "degraded": degraded,
            },
            "batched": {
                "batch": B,
                "median_call_ms": round(statistics.median(per_batch) * 1000, 2),
                "pair_steps_per_s_wall": round(B / statistics.median(per_batch), 1),
                "pair_steps_per_s_cpu": round(B / statistics.median(per_batch_cpu), 1),
                "cpu_ms_per_pair_step": round(statistics.median(per_batch_cpu) / B * 1000, 3),
                "n_calls": len(per_batch),
            },
        }
        print(
            f"[{label}] single pair-step: median {r['single']['median_ms']:.2f} ms wall, "
            f"{r['single']['median_cpu_ms']:.2f} ms CPU (p90 wall {r['single']['p90_ms']:.2f}) over "
            f"{len(single_ms)} ({degraded} degraded)"
        )
        print(
            f"[{label}] batched (B={B}): {r['batched']['pair_steps_per_s_cpu']:.0f} pair-steps per CPU-second "
            f"({r['batched']['cpu_ms_per_pair_step']:.2f} ms CPU each), "
            f"{r['batched']['pair_steps_per_s_wall']:.0f} per wall-second, over {len(per_batch)} calls"
        )
        return r

    real = measure(seqs, "k733")
    synth = measure(_merges(model, 64), "dense merges")

    res = {
        "benchmark": "negotiation pair-step",
        "machine": {
            "platform": platform.platform(),
            "processor": platform.processor() or platform.machine(),
            "python": platform.python_version(),
            "numpy": np.__version__,
            "pinned_cpu": cpu,
            "os_cpu_count": os.cpu_count(),
            "load_avg_1m": os.getloadavg()[0],
        },
        "config": {
            "n_controllers": cfg.negotiation.n_controllers,
            "horizon_s": cfg.negotiation.horizon_s,
            "dt_s": cfg.negotiation.dt_s,
            "weights": model.weights.source,
        },
        "inputs": {"pairs": len(seqs), "pair_steps": n_items, "source": "k733 interacting pairs"},
        "runs": args.runs,
        "k733": real,
        "dense_merges": synth,
        "targets": {"single_ms_max": 5.0, "batched_pair_steps_per_s_min": 500},
    }
    out = Path(args.json)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(res, indent=2) + "\n")
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
