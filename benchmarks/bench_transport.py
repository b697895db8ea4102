"""Transport benchmark (issue 15): pair-steps/s, CPU per pair-step and messages received per worker
through real service processes on loopback, with W workers per service.

For each W: a router process and W processes of every service (``python -m nabrt serve``), one
warm-up replay (the first seconds of the log), then the measured replay of the whole log at
``--speed max`` with its ``auto`` pairs. CPU is read from ``/proc/<pid>/stat`` (user + system) of every
process before and after the measured replay, the replay's own from ``time.process_time``; messages
received per worker from the stats queryables (``traffic.received`` where the service reports it,
else the sum of its subscriber endpoints' requests, which is what it handled). Runs from whatever
tree ``nabrt`` imports from, so a before/after comparison runs it once from each checkout.

Usage::

    .venv/bin/python benchmarks/bench_transport.py --cache-dir DIR --workers 1,2 --out FILE.json
    .venv/bin/python benchmarks/bench_transport.py --hops --out FILE.json   # put/get latency per QoS
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))  # the checkout this script is in (before/after comparisons)
LOG = REPO / "data/taf-bw/recorded_trackfiles/k729_2022-03-16/vehicle_tracks_004.csv"
SERVICES = ("reachability", "verdicts", "predictor", "negotiation", "arbiter")
SUBSCRIBER_ENDPOINTS = (
    "control",
    "frames",
    "predictions",
    "plans",
    "negotiations",
    "verdicts_seen",
    "verdicts",
)
TICK = os.sysconf("SC_CLK_TCK")


def cpu_s(pid: int) -> float:
    """User + system CPU seconds of a process (0 when it is gone)."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except OSError:
        return 0.0
    return (int(fields[11]) + int(fields[12])) / TICK


def profile(name: str) -> dict[str, Any]:
    """The cache profile's overrides: ``demo`` (brt_cache.profiles) or ``tiny`` (the tests' grid)."""
    if name == "tiny":
        sys.path.insert(0, str(REPO / "tests"))
        from brt_helpers import TINY

        return dict(TINY)
    from nabrt.brt_cache.profiles import demo_overrides

    return dict(demo_overrides())


def overrides(args: argparse.Namespace, ep: str) -> dict[str, Any]:
    return {
        **profile(args.profile),
        "cache.dir": args.cache_dir,
        "zenoh.connect": [ep],
        "zenoh.listen": [ep],
        "zenoh.retry_period_ms": 50,
        "verdicts.durable": False,
    }


def cli_cfg(over: dict[str, Any]) -> list[str]:
    out = []
    for k, v in over.items():
        if k in ("zenoh.connect", "zenoh.listen"):
            continue
        out += ["--cfg", f"{k}={json.dumps(v) if not isinstance(v, str) else v}"]
    return out


def received(doc: dict[str, Any]) -> int:
    t = doc.get("traffic")
    if isinstance(t, dict) and "received" in t:
        return int(t["received"])
    eps = doc.get("endpoints", {})
    return int(sum(e.get("requests", 0) for n, e in eps.items() if n in SUBSCRIBER_ENDPOINTS))


def run_w(args: argparse.Namespace, w: int) -> dict[str, Any]:
    from nabrt.common import keys
    from nabrt.common import zenoh_runtime as zr
    from nabrt.common.config import load_config
    from nabrt.common.logs import load_log
    from nabrt.services.replay.logic import load_pairs
    from nabrt.services.replay.service import Replayer

    ep = zr.free_endpoint()
    over = overrides(args, ep)
    cfg = load_config(env={}, overrides=over)
    env = {**os.environ, "NABRT_CONFIG": ""}
    procs: dict[str, subprocess.Popen[bytes]] = {}
    logdir = Path(args.logs) / f"w{w}"
    logdir.mkdir(parents=True, exist_ok=True)

    def spawn(name: str, argv: list[str]) -> None:
        fh = open(logdir / f"{name}.log", "wb")
        procs[name] = subprocess.Popen(
            [sys.executable, "-m", "nabrt", *argv],
            stdout=fh,
            stderr=subprocess.STDOUT,
            env=env,
            cwd=os.getcwd(),
        )

    spawn("router", ["router", "--listen", ep, *cli_cfg(over)])
    for svc in SERVICES:
        for i in range(w):
            spawn(f"{svc}-{i}", ["serve", svc, "--worker", f"{svc}-{i}", "--connect", ep, *cli_cfg(over)])
    try:
        with zr.open_session(cfg, "client", wait_s=60.0) as session:
            for svc in SERVICES:
                tr = zr.LivenessTracker(session, svc)
                if not tr.wait_for(lambda ws: len(ws) >= w, 600):
                    raise RuntimeError(f"{svc}: {len(tr.workers())} of {w} workers came up")
                tr.close()
            log = load_log(args.log)
            pairs = load_pairs(log, "auto", cfg)
            t_first = int(log.timestamps_ms[0])
            warm = Replayer(
                session, cfg, log, f"warm{w}", pairs, t_range_ms=(t_first, t_first + args.warmup_ms)
            )
            warm.run_replay(wait=True, wait_timeout_s=600)

            def stats() -> dict[str, dict[str, Any]]:
                out: dict[str, dict[str, Any]] = {}
                for svc in SERVICES:
                    ok, _ = zr.get_all(session, keys.stats_all(svc), None, 5.0)
                    out[svc] = {k.split("/")[3]: json.loads(p) for k, p in ok}
                return out

            # the stack's idle CPU (polling loops, Zenoh's threads) over a quiet window: a fixed cost
            # per process and second, apart from what the messages cost
            i0 = {n: cpu_s(p.pid) for n, p in procs.items()}
            time.sleep(args.idle_s)
            idle_rate = {n: (cpu_s(p.pid) - i0[n]) / args.idle_s for n, p in procs.items()}
            s0 = stats()
            c0 = {n: cpu_s(p.pid) for n, p in procs.items()}
            me0 = time.process_time()
            t0 = time.perf_counter()
            rep = Replayer(session, cfg, log, f"bench{w}", pairs)
            res = rep.run_replay(wait=True, wait_timeout_s=1800)
            wall = time.perf_counter() - t0
            me = time.process_time() - me0
            c1 = {n: cpu_s(p.pid) for n, p in procs.items()}
            s1 = stats()
    finally:
        for p in procs.values():
            p.terminate()
        for p in procs.values():
            try:
                p.wait(20)
            except subprocess.TimeoutExpired:
                p.kill()
    steps = int(res.summary.get("verified", 0))
    cpu = {n: c1[n] - c0[n] for n in procs}
    per_service = {svc: sum(v for n, v in cpu.items() if n.startswith(svc + "-")) for svc in SERVICES}
    per_service["router"] = cpu["router"]
    idle = sum(idle_rate.values()) * wall  # what the processes would have used idle meanwhile
    per_service["replay"] = me
    total = sum(per_service.values())
    recv = {
        svc: {wk: received(d) - received(s0[svc].get(wk, {})) for wk, d in s1[svc].items()}
        for svc in SERVICES
    }

    def handled(doc: dict[str, Any], name: str) -> int:
        return int(doc.get("endpoints", {}).get(name, {}).get("requests", 0))

    by_input = {
        svc: {
            wk: {
                n: handled(d, n) - handled(s0[svc].get(wk, {}), n)
                for n in d.get("endpoints", {})
                if n in SUBSCRIBER_ENDPOINTS
            }
            for wk, d in s1[svc].items()
        }
        for svc in SERVICES
    }
    return {
        "workers": w,
        "complete": res.complete,
        "steps": int(res.summary.get("steps", 0)),
        "verified": steps,
        "missing": int(res.summary.get("missing", 0)),
        "wall_s": round(wall, 2),
        "pair_steps_per_s": round(steps / wall, 1) if wall else None,
        "cpu_ms_per_pair_step": {k: round(1000 * v / max(1, steps), 3) for k, v in per_service.items()},
        "cpu_ms_per_pair_step_total": round(1000 * total / max(1, steps), 3),
        "idle_cpu_cores": round(sum(idle_rate.values()), 3),
        "cpu_ms_per_pair_step_net_of_idle": round(1000 * (total - idle) / max(1, steps), 3),
        "received_per_worker": recv,
        "received_per_input": by_input,
        "degraded": {
            m: res.summary.get("monitors", {}).get(m, {}).get("degraded")
            for m in ("prediction", "negotiation")
        },
    }


# -- hop latency: one put or one get through the router, per QoS, at a real-time rate ---------------
HOP_VARIANTS = {
    # name: (priority, express) with congestion control BLOCK, as the presets of zenoh_runtime.qos
    "data": ("DATA", False),
    "data_high": ("DATA_HIGH", False),
    "data_high_express": ("DATA_HIGH", True),
    "interactive_high": ("INTERACTIVE_HIGH", False),
    "interactive_high_express": ("INTERACTIVE_HIGH", True),
}


def _hop_cfg(ep: str, zenoh_file: str) -> Any:
    from nabrt.common.config import load_config

    over: dict[str, Any] = {"zenoh.connect": [ep], "zenoh.listen": [ep]}
    if zenoh_file:
        over["zenoh.config_file"] = zenoh_file
    return load_config(env={}, overrides=over)


def _hop_router(ep: str, stop: Any, zenoh_file: str = "") -> None:
    from nabrt.common import zenoh_runtime as zr

    cfg = _hop_cfg(ep, zenoh_file)
    with zr.EmbeddedRouter(cfg):
        stop.wait()


def _hop_peer(ep: str, ready: Any, stop: Any, zenoh_file: str = "") -> None:
    """The far side: notes each ping's one-way delay (CLOCK_MONOTONIC, stamped by the sender) and
    answers gets with their payload; ``bench/hop/results`` gives the delays as JSON."""
    import struct

    import zenoh

    from nabrt.common import zenoh_runtime as zr

    cfg = _hop_cfg(ep, zenoh_file)
    got: dict[str, list[float]] = {}
    with zr.open_session(cfg, "client", wait_s=20) as s:

        def on_ping(sample: Any, tag: str = "") -> None:
            (t,) = struct.unpack_from("d", sample.payload.to_bytes())
            got.setdefault(str(sample.key_expr).rsplit("/", 1)[1] + tag, []).append(time.monotonic() - t)

        def on_ping_threaded(sample: Any) -> None:  # a plain function: a Python thread runs it
            on_ping(sample, "-threaded")

        def on_query(q: Any) -> None:
            with q:
                q.reply(q.key_expr, q.payload.to_bytes() if q.payload is not None else b"")

        def on_results(q: Any) -> None:
            with q:
                q.reply(q.key_expr, json.dumps(got))

        subs = [
            s.declare_subscriber("bench/hop/ping/*", zenoh.handlers.Callback(on_ping, indirect=False)),
            s.declare_subscriber("bench/hop/ping/*", on_ping_threaded),
            s.declare_queryable("bench/hop/echo", on_query),  # a Python thread runs it (the default)
            # on Zenoh's own thread (no hand-over to a Python thread)
            s.declare_queryable("bench/hop/echo_direct", zenoh.handlers.Callback(on_query, indirect=False)),
            s.declare_queryable("bench/hop/results", on_results),
        ]
        ready.set()
        stop.wait()
        del subs


def run_hops(args: argparse.Namespace) -> dict[str, Any]:
    """One-way put delay (sender → router → subscriber process) and get round trip (client → router →
    queryable process → back), per QoS variant and payload size, at ``--hop-rate`` Hz (a real-time
    replay's regime: few messages, latency matters) and in bursts of ``--hop-burst`` back-to-back puts
    (one frame's batches). Each variant in its own block, the blocks interleaved over ``--hop-rounds``."""
    import struct

    import numpy as np
    import zenoh

    from nabrt.common import zenoh_runtime as zr

    ctx = zr.mp_context()
    ep = zr.free_endpoint()
    stop, ready = ctx.Event(), ctx.Event()
    zf = ""
    if args.hop_zenoh:  # zenoh keys for every process of the test (router, peer, this one)
        zf = str(Path(args.logs) / "hops_zenoh.json5")
        Path(zf).parent.mkdir(parents=True, exist_ok=True)
        Path(zf).write_text(args.hop_zenoh)
    router = ctx.Process(target=_hop_router, args=(ep, stop, zf), daemon=True)
    router.start()
    peer = ctx.Process(target=_hop_peer, args=(ep, ready, stop, zf), daemon=True)
    peer.start()
    cfg = _hop_cfg(ep, zf)
    out: dict[str, Any] = {
        "zenoh_extra": args.hop_zenoh,
        "rate_hz": args.hop_rate,
        "burst": args.hop_burst,
        "rounds": args.hop_rounds,
    }
    gets: dict[str, list[float]] = {}
    try:
        with zr.open_session(cfg, "client", wait_s=20) as s:
            if not ready.wait(60):
                raise RuntimeError("the hop peer did not start")
            time.sleep(0.5)
            sizes = [int(x) for x in args.hop_sizes.split(",")]
            pubs = {}
            for name, (prio, express) in HOP_VARIANTS.items():
                for size in sizes:
                    pubs[(name, size)] = s.declare_publisher(
                        f"bench/hop/ping/{name}-{size}",
                        congestion_control=zenoh.CongestionControl.BLOCK,
                        priority=getattr(zenoh.Priority, prio),
                        express=express,
                    )
            time.sleep(0.5)
            period = 1.0 / args.hop_rate
            for _ in range(args.hop_rounds):
                for (name, size), pub in pubs.items():
                    pad = b"\0" * max(0, size - 8)
                    for i in range(args.hop_n):
                        if i % 2:  # every other tick a burst (one frame's batches), else one put
                            for _ in range(args.hop_burst):
                                pub.put(struct.pack("d", time.monotonic()) + pad)
                        else:
                            pub.put(struct.pack("d", time.monotonic()) + pad)
                        prio, express = HOP_VARIANTS[name]
                        t0 = time.monotonic()
                        for echo in ("echo", "echo_direct"):
                            t0 = time.monotonic()
                            for r in s.get(
                                f"bench/hop/{echo}",
                                payload=pad or b"x",
                                timeout=5.0,
                                congestion_control=zenoh.CongestionControl.BLOCK,
                                priority=getattr(zenoh.Priority, prio),
                                express=express,
                            ):
                                if r.ok is None:
                                    raise RuntimeError("echo get failed")
                            tag = "" if echo == "echo" else "-direct"
                            gets.setdefault(f"{name}-{size}{tag}", []).append(time.monotonic() - t0)
                        time.sleep(max(0.0, period - (time.monotonic() - t0)))
            time.sleep(0.5)
            (res,) = [r.ok.payload.to_bytes() for r in s.get("bench/hop/results", timeout=5.0)]
            puts = json.loads(res)
    finally:
        stop.set()
        peer.join(10)
        router.join(10)

    def pct(xs: list[float]) -> dict[str, Any]:
        a = 1000 * np.asarray(xs)
        return {
            "n": int(a.size),
            "p50_ms": round(float(np.percentile(a, 50)), 3),
            "p99_ms": round(float(np.percentile(a, 99)), 3),
            "max_ms": round(float(a.max()), 3),
        }

    out["put_one_way"] = {k: pct(v) for k, v in sorted(puts.items())}
    out["get_round_trip"] = {k: pct(v) for k, v in sorted(gets.items())}
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--cache-dir", default=None, help="the BRT cache (the service runs; not --hops)")
    ap.add_argument(
        "--hops",
        action="store_true",
        help="only the hop latencies: one put / one get through a router per QoS variant and size",
    )
    ap.add_argument("--hop-rate", type=float, default=50.0, help="--hops: ticks per second")
    ap.add_argument("--hop-n", type=int, default=40, help="--hops: ticks per variant and round")
    ap.add_argument("--hop-burst", type=int, default=20, help="--hops: puts in a burst tick")
    ap.add_argument("--hop-rounds", type=int, default=3, help="--hops: interleaved rounds")
    ap.add_argument("--hop-sizes", default="200,4000", help="--hops: payload bytes")
    ap.add_argument(
        "--hop-zenoh",
        default="",
        help="--hops: zenoh's own config (JSON5 text) under every process of the test, e.g. "
        "'{transport: {shared_memory: {enabled: false}}}'",
    )
    ap.add_argument("--profile", default="demo", choices=("demo", "tiny"))
    ap.add_argument("--workers", default="1,2")
    ap.add_argument("--log", default=str(LOG))
    ap.add_argument("--warmup-ms", type=int, default=3000, help="log time of the warm-up replay")
    ap.add_argument("--logs", default="/tmp/bench_transport_logs", help="folder for the processes' logs")
    ap.add_argument("--label", default="")
    ap.add_argument("--idle-s", type=float, default=5.0, help="quiet window measuring the idle CPU")
    ap.add_argument("--out", default=None)
    args = ap.parse_args()
    import nabrt

    doc: dict[str, Any] = {
        "label": args.label,
        "profile": args.profile,
        "tree": str(Path(nabrt.__file__).resolve().parents[1]),
        "machine": {"cpus": os.cpu_count(), "python": platform.python_version()},
        "uptime_before": Path("/proc/loadavg").read_text().strip(),
        "runs": [],
    }
    if args.hops:
        doc["hops"] = run_hops(args)
        for kind in ("put_one_way", "get_round_trip"):
            for k, v in doc["hops"][kind].items():
                print(f"{kind:15s} {k:32s} {v}", flush=True)
        doc["uptime_after"] = Path("/proc/loadavg").read_text().strip()
        print("load", doc["uptime_before"], "->", doc["uptime_after"])
        if args.out:
            Path(args.out).write_text(json.dumps(doc, indent=2))
        return 0
    if not args.cache_dir:
        ap.error("--cache-dir is required (except with --hops)")
    for w in [int(x) for x in args.workers.split(",")]:
        r = run_w(args, w)
        print(json.dumps(r), flush=True)
        doc["runs"].append(r)
    doc["uptime_after"] = Path("/proc/loadavg").read_text().strip()
    if args.out:
        Path(args.out).write_text(json.dumps(doc, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
