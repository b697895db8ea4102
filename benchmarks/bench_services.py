"""Benchmark of the distributed stack through real processes on loopback; prints and writes JSON.

Measures
1. throughput: verified pair-steps per second at ``--speed max`` with 1 and 2 workers per service
   (replay of one log, all its ``auto`` pairs, ``--wait``);
2. latency: at real speed, frame-to-verdict p50/p99 (replay publish → verdict received) with at
   least ``--concurrent`` pairs in flight per frame time: ``--copies`` copies of a time window of the
   k733 log are replayed at once under distinct log names, every ordered pair of vehicles verified;
3. where the time goes: per-stage latencies the arbiters put into the verdicts (prediction and
   negotiation arrival after the frame, lookup round trip, decision, total).

Usage::

    .venv/bin/python benchmarks/bench_services.py --profile small --cache-dir /path/to/cache \
        [--out benchmarks/results/bench_services.json]

The BRT cache of the profile must exist or is built first (small: minutes on 2 cores). Stages that
are not installed (predictor, negotiation) are left out, and the verdicts degrade as the fail-safe
rules say; the JSON says which stages ran.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

K733 = REPO / "data/taf-bw/recorded_trackfiles/k733_2018-05-02/vehicle_tracks_000.csv"
K729_004 = REPO / "data/taf-bw/recorded_trackfiles/k729_2022-03-16/vehicle_tracks_004.csv"


def profile_overrides(name: str) -> dict:
    if name == "small":
        from nabrt.brt_cache.profiles import small_overrides

        return dict(small_overrides())
    if name == "tiny":
        return {
            "grid.shape": [9, 9, 8, 5, 5],
            "cache.a_lattice_step_mps2": 4.0,
            "solver.accuracy": "low",
            "solver.compile": "off",
        }
    return {}


def write_toml(path: Path, over: dict) -> None:
    sections: dict = {}
    for k, v in over.items():
        s, f = k.split(".", 1)
        sections.setdefault(s, {})[f] = v
    path.write_text(
        "".join(
            f"[{s}]\n" + "".join(f"{f} = {json.dumps(v)}\n" for f, v in vals.items())
            for s, vals in sections.items()
        )
    )


def stages_available() -> list[str]:
    out = []
    for name in ("predictor", "negotiation"):
        try:
            __import__(f"services.{name}.service")
            out.append(name)
        except Exception:
            pass
    return out


def start(state: Path, workers: int, cfg_path: Path, services: list[str]):
    from nabrt.common.config import load_config
    from nabrt.services.launcher import start_stack

    cfg = load_config(cfg_path, env={})
    st = start_stack(
        state, workers, None, cfg.zenoh.listen[0], ["--config", str(cfg_path)], services=services
    )
    return cfg, st


def wait_ready(session, services: list[str], workers: int, timeout_s: float = 300.0) -> None:
    from nabrt.common.zenoh_runtime import LivenessTracker

    for svc in services:
        t = LivenessTracker(session, svc)
        ok = t.wait_for(lambda ws: len(ws) >= workers, timeout_s)
        t.close()
        if not ok:
            raise RuntimeError(f"{svc}: {workers} workers not alive after {timeout_s} s")


def replay_many(session_factory, cfg, log, pairs, copies: int, speed: float, t_range_ms, run: str):
    """Replay ``copies`` copies of ``log`` at once; returns (results, wall_s)."""
    from nabrt.services.replay.service import Replayer

    results = [None] * copies
    sessions = [session_factory() for _ in range(copies)]

    def one(i: int) -> None:
        name = f"{log.name[:100]}_c{i}"
        rep = Replayer(
            sessions[i],
            cfg,
            log,
            run,
            pairs,
            speed=speed,
            log_name=name,
            t_range_ms=t_range_ms,
            window=4096,
            stall_s=60.0,
        )
        results[i] = rep.run_replay(wait=True, wait_timeout_s=900)

    t0 = time.monotonic()
    threads = [threading.Thread(target=one, args=(i,)) for i in range(copies)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    wall = time.monotonic() - t0
    for s in sessions:
        s.close()
    return results, wall


def stage_latencies(session, cfg, run: str, steps: int, wait_s: float = 30.0) -> dict:
    """The verdict store's summary of the run (its own view: what it received), once it has caught
    up with the replay's ``steps`` (queued inputs) or after ``wait_s``."""
    from nabrt.services.verdicts.client import VerdictClient

    deadline = time.monotonic() + wait_s
    with VerdictClient(cfg, session=session) as c:
        while True:
            s = c.summary(run)
            if (s["steps"] >= steps and s["missing"] == 0) or time.monotonic() > deadline:
                break
            time.sleep(0.5)
    return {
        "store_steps": s["steps"],
        "store_missing": s["missing"],
        "degraded_steps": s["degraded"],
        "monitors": s["monitors"],
        "stage_latency_ms": s["latency_ms"],
    }


def service_counters(session, services: list[str]) -> dict:
    """Per service, the workers' counters summed (re-shards, handovers, errors) from the stats queryables."""
    from nabrt.common import keys
    from nabrt.common.zenoh_runtime import get_all

    out: dict = {}
    for svc in services:
        ok, _ = get_all(session, keys.stats_all(svc), None, 5.0)
        tot: dict = {"workers": 0, "errors": 0}
        for _, payload in ok:
            doc = json.loads(payload)
            tot["workers"] += 1
            tot["errors"] += int(doc.get("errors", 0))
            for k, v in doc.get("counters", {}).items():
                if isinstance(v, (int, float)) and k not in (
                    "owned_shards",
                    "live_workers",
                    "arbiter_workers",
                ):
                    tot[k] = tot.get(k, 0) + v
        out[svc] = tot
    return out


def pcts(xs) -> dict:
    a = np.asarray(xs, dtype=float)
    if not a.size:
        return {}
    return {
        "p50": float(np.percentile(a, 50)),
        "p99": float(np.percentile(a, 99)),
        "max": float(a.max()),
        "n": int(a.size),
    }


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--profile", default="small", choices=("small", "tiny", "default"))
    ap.add_argument("--cache-dir", default=None, help="cache.dir (default: a temporary directory)")
    ap.add_argument(
        "--cfg",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="extra configuration override on top of the profile (JSON values; repeatable)",
    )
    ap.add_argument("--workers", default="1,2", help="workers per service for the throughput runs")
    ap.add_argument("--throughput-log", default=str(K729_004))
    ap.add_argument(
        "--core-too",
        action="store_true",
        help="also measure throughput without the predictor and negotiation stages (degraded)",
    )
    ap.add_argument("--copies", type=int, default=8, help="concurrent copies of the k733 window (latency)")
    ap.add_argument(
        "--window-s", type=float, default=20.0, help="length of the k733 window replayed (latency)"
    )
    ap.add_argument("--latency-workers", type=int, default=2)
    ap.add_argument("--out", default=str(REPO / "benchmarks/results/bench_services.json"))
    ap.add_argument("--skip-latency", action="store_true")
    ap.add_argument("--skip-throughput", action="store_true")
    ap.add_argument(
        "--latency-core",
        action="store_true",
        help="latency run without the predictor and negotiation stages (degraded verdicts)",
    )
    ap.add_argument(
        "--lease-ms",
        type=int,
        default=10000,
        help="zenoh.lease_ms: an overloaded 2-core machine misses short leases and re-shards",
    )
    args = ap.parse_args()

    import zenoh

    from nabrt.common import zenoh_runtime as zr
    from nabrt.common.config import load_config
    from nabrt.common.logs import load_log
    from nabrt.services.launcher import stop_stack
    from nabrt.services.replay.logic import load_pairs

    tmp = Path(tempfile.mkdtemp(prefix="nabrt_bench_"))
    cache_dir = Path(args.cache_dir) if args.cache_dir else tmp / "brt"
    over = profile_overrides(args.profile)
    for item in args.cfg:
        key, _, text = item.partition("=")
        try:
            over[key] = json.loads(text)
        except json.JSONDecodeError:
            over[key] = text
    over["cache.dir"] = str(cache_dir)
    from nabrt.brt_cache.cache import ensure_cache

    t0 = time.monotonic()
    ensure_cache(load_config(env={}, overrides=over), progress=True)
    build_s = time.monotonic() - t0
    stages = stages_available()
    services = ["reachability", "verdicts", *stages, "arbiter"]
    result: dict = {
        "machine": {
            "platform": platform.platform(),
            "cpus": os.cpu_count(),
            "python": platform.python_version(),
            "loadavg_start": os.getloadavg(),
        },
        "profile": args.profile,
        "cfg": args.cfg,
        "cache_dir": str(cache_dir),
        "cache_ready_s": build_s,
        "stages_running": stages,
        "throughput": [],
        "latency": None,
    }

    def run_stack(workers: int, name: str, services=services):
        ep = zr.free_endpoint()
        cfg_path = tmp / f"{name}.toml"
        write_toml(
            cfg_path,
            {
                **over,
                "zenoh.connect": [ep],
                "zenoh.listen": [ep],
                "timeouts.prediction_ms": 5000,
                "timeouts.negotiation_ms": 5000,
                "timeouts.lookup_ms": 5000,
                "zenoh.lease_ms": args.lease_ms,
            },
        )
        cfg, _ = start(tmp / name, workers, cfg_path, list(services))
        session = zenoh.open(zr.zenoh_config(cfg, "client", wait_s=30))
        wait_ready(session, services, workers)
        return cfg, session

    variants = [] if args.skip_throughput else [(int(x), True) for x in args.workers.split(",") if x]
    if args.core_too and not args.skip_throughput:
        variants += [(int(x), False) for x in args.workers.split(",") if x]
    for w, with_stages in variants:
        name = f"tp{w}{'' if with_stages else 'core'}"
        svc = services if with_stages else ["reachability", "verdicts", "arbiter"]
        cfg, session = run_stack(w, name, svc)
        try:
            log = load_log(args.throughput_log)
            pairs = load_pairs(log, "auto", cfg)
            res, wall = replay_many(
                lambda cfg=cfg: zenoh.open(zr.zenoh_config(cfg, "client", wait_s=30)),
                cfg,
                log,
                pairs,
                1,
                math.inf,
                None,
                name,
            )
            r = res[0]
            verified = r.summary["verified"]
            entry = {
                "workers_per_service": w,
                "services": svc,
                "log": Path(args.throughput_log).name,
                "pairs": len(pairs),
                "pair_steps": r.summary["steps"],
                "verified": verified,
                "missing": len(r.missing),
                "wall_s": wall,
                "pair_steps_per_s": verified / wall if wall > 0 else None,
                "frame_to_verdict_ms": pcts(r.frame_to_verdict_ms),
            }
            entry.update(stage_latencies(session, cfg, name, r.summary["steps"]))
            entry["counters"] = service_counters(session, svc)
            result["throughput"].append(entry)
            print(json.dumps({"throughput": entry}), flush=True)
        finally:
            session.close()
            stop_stack(tmp / name)

    if not args.skip_latency:
        name = "lat"
        lat_services = ["reachability", "verdicts", "arbiter"] if args.latency_core else services
        cfg, session = run_stack(args.latency_workers, name, lat_services)
        try:
            log = load_log(K733)
            t_first = int(log.timestamps_ms[0]) + 60_000
            t_range = (t_first, t_first + int(args.window_s * 1000))
            vehicles = [t.track_id for t in log.vehicles()]
            present = {
                t.track_id for t in log.vehicles() if t.t_start_ms <= t_range[1] and t.t_end_ms >= t_range[0]
            }
            pairs = [(a, b) for a in vehicles for b in vehicles if a != b and a in present and b in present]
            res, wall = replay_many(
                lambda: zenoh.open(zr.zenoh_config(cfg, "client", wait_s=30)),
                cfg,
                log,
                pairs,
                args.copies,
                1.0,
                t_range,
                name,
            )
            lat = [x for r in res for x in r.frame_to_verdict_ms]
            steps = sum(r.summary["steps"] for r in res)
            n_frames = len(res[0].frame_to_verdict_ms) and max(1, int(args.window_s * 10))
            entry = {
                "workers_per_service": args.latency_workers,
                "services": lat_services,
                "copies": args.copies,
                "window_s": args.window_s,
                "pairs_per_copy": len(pairs),
                "pair_steps": steps,
                "concurrent_pairs_per_frame_mean": steps / max(1, n_frames),
                "missing": sum(len(r.missing) for r in res),
                "wall_s": wall,
                "per_copy": [
                    {
                        "complete": r.complete,
                        "missing": len(r.missing),
                        "resent_frames": r.resent_frames,
                        "reason": r.reason,
                        "wall_s": r.wall_s,
                    }
                    for r in res
                ],
                "frame_to_verdict_ms": pcts(lat),
            }
            entry.update(stage_latencies(session, cfg, name, steps))
            entry["counters"] = service_counters(session, lat_services)
            result["latency"] = entry
            print(json.dumps({"latency": entry}), flush=True)
        finally:
            session.close()
            stop_stack(tmp / name)

    result["machine"]["loadavg_end"] = os.getloadavg()
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    result["args"] = vars(args)
    out.write_text(json.dumps(result, indent=2))
    print(json.dumps(result, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
