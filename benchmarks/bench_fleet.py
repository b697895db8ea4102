"""Fleet-scale benchmark of the services (issue 15); prints the numbers and writes JSON.

Parts (``--parts a,b,c,d``; ``--soak MINUTES`` adds e):

a. throughput: ``nabrt up`` (one worker per service, three monitors, the demo cache), the logs replayed
   at ``--speed max`` in one run (``nabrt replay LOG ...``): verified pair-steps/s, and the in-process
   pipeline (``services/pipeline.py``) on the same logs; CPU per pair-step per stage (process CPU
   times from /proc of every worker, the router and the replay, divided by the pair-steps).
b. traffic per worker: W = 1, 2, 4 workers per service on the same logs, the messages each worker
   received (the stats queryables: ``traffic.received`` where the transport reports it, else every
   endpoint's requests), against 1/W of the W = 1 figure.
c. latency at ``--speed real``: about 10, 50, 200 concurrent pairs (copies of a k733 window under
   distinct names, replayed at once), p50/p99 from frame publish to verdict (the replay's clock).
d. fleet: every shipped log (all k729 files, k733, data/sumo-scenarios; ``--fleet-seconds S`` keeps
   each log's first S seconds) in one run with ``--workers 2``: nothing missing, the verdicts against
   the in-process pipeline's, peak RSS per process.
e. soak (``--soak MINUTES``): the fleet of d replayed in a loop into new runs; each round's wall
   time, missing steps and the processes' RSS.

Usage::

    .venv/bin/python benchmarks/bench_fleet.py --cache-dir DIR [--parts a,b,d] [--out FILE.json]

``--cache-dir`` holds (or gets) the demo-profile cache. Records the machine, ``uptime`` before and
after every part, git HEAD (and whether the tree had local changes) and each part's runs.
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import os
import platform
import resource
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

REPO = Path(__file__).resolve().parents[1]
PY = sys.executable
TAF = REPO / "data/taf-bw"
SUMO = REPO / "data/sumo-scenarios"
K733 = TAF / "recorded_trackfiles/k733_2018-05-02/vehicle_tracks_000.csv"
CLK = os.sysconf("SC_CLK_TCK")


# -- machine and processes ---------------------------------------------------------------------
def uptime() -> str:
    try:
        return subprocess.run(["uptime"], capture_output=True, text=True, timeout=10).stdout.strip()
    except OSError:
        return "load {:.2f} {:.2f} {:.2f}".format(*os.getloadavg())


def machine() -> dict[str, Any]:
    def git(*a: str) -> str:
        return subprocess.run(["git", *a], cwd=REPO, capture_output=True, text=True).stdout.strip()

    head = git("rev-parse", "HEAD")
    snap = REPO / "SNAPSHOT_HEAD"  # a copy of the tree (git archive) says which commit it is
    dirty: int | str = (
        len(git("status", "--porcelain", "--untracked-files=no").splitlines()) if head else "n/a"
    )
    if not head and snap.is_file():
        head = snap.read_text().strip()
    return {
        "host": platform.node(),
        "cpus": os.cpu_count(),
        "python": platform.python_version(),
        "platform": platform.platform(),
        "mem_gb": round(os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES") / 2**30, 1),
        "git_head": head,
        "git_dirty_files": dirty,
    }


def proc_cpu_s(pid: int) -> float | None:
    """utime + stime of a live process (seconds), None when it is gone."""
    try:
        parts = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
        return (int(parts[11]) + int(parts[12])) / CLK
    except (OSError, IndexError, ValueError):
        return None


def proc_rss_mb(pid: int) -> dict[str, float] | None:
    """Current and peak resident set (VmRSS, VmHWM) in MB."""
    try:
        out = {}
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith(("VmRSS:", "VmHWM:")):
                k, v = line.split(":", 1)
                out["rss_mb" if k == "VmRSS" else "peak_rss_mb"] = round(int(v.split()[0]) / 1024, 1)
        return out
    except OSError:
        return None


def stack_pids(state: Path) -> dict[str, int]:
    """worker (or "router") → pid from processes.json."""
    doc = json.loads((state / "processes.json").read_text())
    out = {str(w["worker"]): int(w["pid"]) for ws in doc.get("services", {}).values() for w in ws}
    if doc.get("router"):
        out["router"] = int(doc["router"])
    return out


def cpu_of(pids: dict[str, int]) -> dict[str, float]:
    return {w: c for w, p in pids.items() if (c := proc_cpu_s(p)) is not None}


def _rel(p: Path) -> str:
    return str(p.relative_to(REPO)) if p.is_relative_to(REPO) else str(p)


def service_of(worker: str) -> str:
    return worker if worker == "router" else worker.rsplit("-", 1)[0]


# -- the stack -----------------------------------------------------------------------------------
def write_config(path: Path, cache_dir: Path, endpoint: str, verdicts_dir: Path) -> Path:
    from nabrt.brt_cache.profiles import demo_overrides

    over = {
        **demo_overrides(),
        "cache.dir": str(cache_dir),
        "zenoh.connect": [endpoint],
        "zenoh.listen": [endpoint],
        "verdicts.dir": str(verdicts_dir),
    }
    sections: dict[str, dict[str, Any]] = {}
    for k, v in over.items():
        s, f = k.split(".", 1)
        sections.setdefault(s, {})[f] = v
    path.write_text(
        "".join(
            f"[{s}]\n" + "".join(f"{f} = {json.dumps(v)}\n" for f, v in vals.items())
            for s, vals in sections.items()
        )
    )
    return path


def nabrt(*args: str, timeout: float = 3600) -> subprocess.CompletedProcess[str]:
    env = {k: v for k, v in os.environ.items() if k != "NABRT_CONFIG"}
    return subprocess.run(
        [PY, "-m", "nabrt", *args], cwd=REPO, capture_output=True, text=True, timeout=timeout, env=env
    )


class Stack:
    """``nabrt up`` / ``down`` around a block, with the processes' pids."""

    def __init__(self, tmp: Path, cfg_path: Path, workers: int) -> None:
        self.state = tmp / f"state-w{workers}"
        self.cfg_path, self.workers = cfg_path, workers

    def __enter__(self) -> Stack:
        out = nabrt(
            "up",
            "--workers",
            str(self.workers),
            "--state-dir",
            str(self.state),
            "--config",
            str(self.cfg_path),
        )
        if out.returncode != 0:
            raise RuntimeError(f"nabrt up failed: {out.stderr[-2000:]}")
        self.pids = stack_pids(self.state)
        return self

    def __exit__(self, *exc: Any) -> None:
        nabrt("down", "--state-dir", str(self.state))

    def replay(self, run: str, logs: list[str], speed: str = "max", *extra: str) -> dict[str, Any]:
        """``nabrt replay ... --wait``: its summary, wall time, and the replay process's CPU seconds."""
        before = resource.getrusage(resource.RUSAGE_CHILDREN)
        t0 = time.monotonic()
        out = nabrt(
            "replay", *logs, "--run", run, "--speed", speed, "--wait",
            "--state-dir", str(self.state), "--config", str(self.cfg_path), *extra,
        )  # fmt: skip
        wall = time.monotonic() - t0
        after = resource.getrusage(resource.RUSAGE_CHILDREN)
        try:
            summary = json.loads(out.stdout[out.stdout.index("{") :])
        except ValueError:
            summary = {}
        return {
            "returncode": out.returncode,
            "wall_s": wall,
            "replay_cpu_s": (after.ru_utime + after.ru_stime) - (before.ru_utime + before.ru_stime),
            "summary": summary,
            "stderr_tail": out.stderr[-1500:] if out.returncode else "",
        }


def stats_received(cfg_path: Path, services: list[str]) -> dict[str, dict[str, Any]]:
    """service → worker → {received, source}: ``traffic.received`` where reported, else the sum of the
    stats' endpoint requests (every subscription and queryable of the worker counts its messages)."""
    from nabrt.common import keys
    from nabrt.common import zenoh_runtime as zr
    from nabrt.common.config import load_config

    cfg = load_config(cfg_path, env={})
    out: dict[str, dict[str, Any]] = {}
    with zr.open_session(cfg, "client", wait_s=10.0) as session:
        for svc in services:
            ok, _ = zr.get_all(session, keys.stats_all(svc), None, 5.0)
            for k, payload in ok:
                try:
                    doc = json.loads(payload)
                    worker = k.split("/")[3]
                except (ValueError, IndexError):
                    continue
                traffic = doc.get("traffic") if isinstance(doc, dict) else None
                if isinstance(traffic, dict) and "received" in traffic:
                    out.setdefault(svc, {})[worker] = {
                        "received": int(traffic["received"]),
                        "source": "traffic",
                    }
                else:
                    eps = doc.get("endpoints", {}) if isinstance(doc, dict) else {}
                    n = sum(int(e.get("requests", 0)) for e in eps.values())
                    out.setdefault(svc, {})[worker] = {"received": n, "source": "endpoint requests"}
    return out


# -- logs ----------------------------------------------------------------------------------------
def shipped(include_sumo: bool = True) -> list[Path]:
    from nabrt.common.logs import shipped_logs

    return shipped_logs(TAF) + (shipped_logs(SUMO) if include_sumo else [])


def truncated_dataset(paths: list[Path], seconds: float, root: Path) -> list[Path]:
    """Copies of ``paths`` keeping each log's first ``seconds`` (0: whole), in a dataset layout
    (``recorded_trackfiles/<recording>/``, meta_data.csv and ``maps/<recording>.osm`` beside)."""
    out = []
    for p in paths:
        rec = p.parent.name
        d = root / "recorded_trackfiles" / rec
        d.mkdir(parents=True, exist_ok=True)
        meta = p.parent / "meta_data.csv"
        if meta.is_file() and not (d / meta.name).exists():
            shutil.copy(meta, d / meta.name)
        osm = p.parent.parent.parent / "maps" / f"{rec}.osm"
        if osm.is_file():
            (root / "maps").mkdir(exist_ok=True)
            if not (root / "maps" / osm.name).exists():
                shutil.copy(osm, root / "maps" / osm.name)
        dst = d / p.name
        if seconds <= 0:
            shutil.copy(p, dst)
        else:
            with p.open(newline="") as fi, dst.open("w", newline="") as fo:
                r = csv.reader(fi)
                w = csv.writer(fo)
                head = next(r)
                w.writerow(head)
                ti = [h.strip().lower() for h in head].index("timestamp_ms")
                rows = list(r)
                t0 = min(int(row[ti]) for row in rows) if rows else 0
                w.writerows(row for row in rows if int(row[ti]) <= t0 + seconds * 1000)
        out.append(dst)
    return out


def inprocess(cfg_path: Path, paths: list[Path]) -> dict[str, Any]:
    """The in-process pipeline over ``paths``: pair-steps/s, CPU per pair-step, verdicts by key."""
    from nabrt.brt_cache.cache import ensure_cache
    from nabrt.brt_cache.lookup import BRTSet
    from nabrt.common.config import load_config
    from nabrt.common.logs import load_log
    from nabrt.services.pipeline import default_stages, run_inprocess

    cfg = load_config(cfg_path, env={})
    brt = BRTSet.open(ensure_cache(cfg, progress=False))
    pred, nego = default_stages(cfg)
    verdicts: dict[tuple[str, int, int, int], Any] = {}
    steps = 0
    # warm-up (first calls compile kernels and load the model's lazy parts); not timed
    run_inprocess(load_log(paths[0]), "auto", cfg, predictor=pred, negotiator=nego, brt=brt, run="warmup")
    pred, nego = default_stages(cfg)  # fresh stages: no state carried over from the warm-up
    c0, t0 = time.process_time(), time.perf_counter()
    for p in paths:
        res = run_inprocess(load_log(p), "auto", cfg, predictor=pred, negotiator=nego, brt=brt)
        steps += len(res.verdicts)
        for v in res.verdicts:
            verdicts[(v.log, v.ego, v.other, v.seq)] = v
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    return {
        "logs": len(paths),
        "pair_steps": steps,
        "wall_s": wall,
        "pair_steps_per_s": steps / wall if wall else None,
        "cpu_ms_per_pair_step": 1000 * cpu / steps if steps else None,
        "verdicts": verdicts,
    }


def store_verdicts(cfg_path: Path, run: str) -> dict[tuple[str, int, int, int], Any]:
    from nabrt.common.config import load_config
    from nabrt.services.verdicts.client import VerdictClient

    out = {}
    with VerdictClient(load_config(cfg_path, env={})) as c:
        for p in c.pairs(run):
            for v in c.history(run, p):
                out[(v.log, v.ego, v.other, v.seq)] = v
    return out


def compare(dist: dict, local: dict) -> dict[str, Any]:
    """Monitor by monitor: exact equality (value, breach, degraded, reason, entries) and equality of
    the decision (breach, degraded, entries, value within 1e-4)."""
    exact = decision = 0
    differ = []
    for k, a in local.items():
        b = dist.get(k)
        if b is None:
            continue
        ma, mb = list(a.monitors), list(b.monitors)
        ex = all(
            (x.monitor, x.value, x.breach, x.degraded, x.reason, tuple(x.entries))
            == (y.monitor, y.value, y.breach, y.degraded, y.reason, tuple(y.entries))
            for x, y in zip(ma, mb)
        )
        de = all(
            (x.monitor, x.breach, x.degraded, tuple(x.entries))
            == (y.monitor, y.breach, y.degraded, tuple(y.entries))
            and abs(x.value - y.value) <= 1e-4
            for x, y in zip(ma, mb)
        )
        exact += ex
        decision += de
        if not de and len(differ) < 5:
            differ.append(
                {"key": list(k), "inprocess": [m.reason for m in ma], "services": [m.reason for m in mb]}
            )
    return {
        "inprocess": len(local),
        "services": len(dist),
        "missing_in_services": len(set(local) - set(dist)),
        "extra_in_services": len(set(dist) - set(local)),
        "exact": exact,
        "same_decision": decision,
        "examples_differing": differ,
    }


def steps_and_cpu(st: Stack, before: dict[str, float], res: dict[str, Any]) -> dict[str, Any]:
    after = cpu_of(st.pids)
    steps = int(res["summary"].get("verified", 0) or 0)
    # the replay's own clock: first claim to last verdict (without the CLI's start-up and loading)
    replay_wall = float(res["summary"].get("wall_s") or res["wall_s"])
    per_service: dict[str, float] = {}
    for w, c in after.items():
        per_service[service_of(w)] = per_service.get(service_of(w), 0.0) + c - before.get(w, 0.0)
    per_service["replay"] = res["replay_cpu_s"]
    return {
        "pair_steps": steps,
        "wall_s": round(replay_wall, 3),
        "command_wall_s": round(res["wall_s"], 3),
        "pair_steps_per_s": round(steps / replay_wall, 1) if replay_wall else None,
        "cpu_ms_per_pair_step": {k: round(1000 * v / steps, 3) for k, v in per_service.items()}
        if steps
        else {},
        "cpu_ms_per_pair_step_total": round(1000 * sum(per_service.values()) / steps, 3) if steps else None,
        "missing": res["summary"].get("missing"),
        "degraded": res["summary"].get("degraded"),
        "returncode": res["returncode"],
        "stderr_tail": res["stderr_tail"],
    }


# -- parts ---------------------------------------------------------------------------------------
def part_a(tmp: Path, cfg_path: Path, paths: list[Path], runs: int) -> dict[str, Any]:
    out: dict[str, Any] = {
        "logs": [_rel(p) for p in paths],
        "services": [],
        "uptime": [uptime()],
    }
    with Stack(tmp, cfg_path, 1) as st:
        for i in range(runs):
            before = cpu_of(st.pids)
            res = st.replay(f"bench-a{i}", [str(p) for p in paths])
            out["services"].append(steps_and_cpu(st, before, res))
            out["uptime"].append(uptime())
            print(f"a. services run {i}: {out['services'][-1]['pair_steps_per_s']} pair-steps/s", flush=True)
    ip = inprocess(cfg_path, paths)
    ip.pop("verdicts")
    out["inprocess"] = ip
    out["uptime"].append(uptime())
    print(f"a. in process: {ip['pair_steps_per_s']:.1f} pair-steps/s", flush=True)
    return out


def part_b(tmp: Path, cfg_path: Path, paths: list[Path], ws: list[int]) -> dict[str, Any]:
    services = ["reachability", "verdicts", "predictor", "negotiation", "arbiter"]
    out: dict[str, Any] = {"logs": [_rel(p) for p in paths], "by_workers": {}}
    for w in ws:
        with Stack(tmp, cfg_path, w) as st:
            base = stats_received(cfg_path, services)
            before = cpu_of(st.pids)
            res = st.replay(f"bench-b{w}", [str(p) for p in paths])
            after = stats_received(cfg_path, services)
            run = steps_and_cpu(st, before, res)
        per = {
            svc: {
                wk: after[svc][wk]["received"] - base.get(svc, {}).get(wk, {"received": 0})["received"]
                for wk in after.get(svc, {})
            }
            for svc in services
        }
        src = sorted({d["source"] for s in after.values() for d in s.values()})
        out["by_workers"][str(w)] = {"received": per, "source": src, "run": run, "uptime": uptime()}
        print(f"b. W={w}: " + ", ".join(f"{s} {sorted(v.values())}" for s, v in per.items()), flush=True)
    one = out["by_workers"].get("1")
    if one:
        ratios: dict[str, dict[str, float]] = {}
        for w, doc in out["by_workers"].items():
            for svc, per in doc["received"].items():
                ref = sum(one["received"].get(svc, {}).values())
                if ref and per:
                    ratios.setdefault(svc, {})[w] = round(max(per.values()) / (ref / int(w)), 3)
        out["max_worker_over_ideal"] = ratios  # 1.0 = exactly 1/W of the W = 1 figure
    return out


def part_c(tmp: Path, cfg_path: Path, levels: list[int], seconds: float) -> dict[str, Any]:
    from nabrt.common.config import load_config
    from nabrt.common.identity import pair_steps_of_frame
    from nabrt.common.logs import load_log
    from nabrt.services.replay.logic import frames_of, load_pairs

    cfg = load_config(cfg_path, env={})
    src = truncated_dataset([K733], seconds, tmp / "c-window")[0]
    log = load_log(src)
    pl = load_pairs(log, "auto", cfg)
    fr = frames_of(log, "x")
    per_frame = np.mean([len(pair_steps_of_frame([a.track_id for a in f.agents], pl)) for f in fr])
    out: dict[str, Any] = {
        "window_s": seconds,
        "pair_steps_per_frame_one_copy": float(per_frame),
        "levels": [],
    }
    with Stack(tmp, cfg_path, 1) as st:
        for n in levels:
            copies = max(1, math.ceil(n / per_frame))
            files = []
            for i in range(copies):
                d = tmp / f"c{n}" / "recorded_trackfiles" / f"k733c{i}"
                d.mkdir(parents=True, exist_ok=True)
                shutil.copy(src, d / src.name)
                files.append(str(d / src.name))
            res = st.replay(f"bench-c{n}", files, "real")
            lat = res["summary"].get("frame_to_verdict_ms", {})
            out["levels"].append(
                {
                    "target_pairs": n,
                    "copies": copies,
                    "concurrent_pairs": round(copies * per_frame, 1),
                    "p50_ms": lat.get("p50"),
                    "p99_ms": lat.get("p99"),
                    "n": lat.get("n"),
                    "missing": res["summary"].get("missing"),
                    "degraded": res["summary"].get("degraded"),
                    "returncode": res["returncode"],
                    "uptime": uptime(),
                }
            )
            print(f"c. {n} pairs: {out['levels'][-1]}", flush=True)
    return out


def part_d(
    tmp: Path, cfg_path: Path, seconds: float, compare_inprocess: bool, checkpoint: Any = None
) -> dict[str, Any]:
    paths = truncated_dataset(shipped(), seconds, tmp / "d-fleet")
    out: dict[str, Any] = {"logs": len(paths), "seconds_per_log": seconds or "all", "uptime": [uptime()]}
    with Stack(tmp, cfg_path, 2) as st:
        before = cpu_of(st.pids)
        res = st.replay("bench-d", [str(tmp / "d-fleet")])
        out["run"] = steps_and_cpu(st, before, res)
        out["summary_steps"] = res["summary"].get("steps")
        out["peak_rss_mb"] = {w: proc_rss_mb(p) for w, p in st.pids.items()}
        dist = store_verdicts(cfg_path, "bench-d") if compare_inprocess else {}
    out["uptime"].append(uptime())
    print(f"d. fleet: {out['run']['pair_steps']} pair-steps, missing {out['run']['missing']}", flush=True)
    if checkpoint is not None:
        checkpoint(out)  # the services' figures are kept even if the in-process comparison is cut short
    if compare_inprocess:
        ip = inprocess(cfg_path, paths)
        out["against_inprocess"] = compare(dist, ip.pop("verdicts"))
        out["inprocess"] = ip
        print(f"d. against in-process: {out['against_inprocess']}", flush=True)
    return out


def part_e(tmp: Path, cfg_path: Path, seconds: float, minutes: float) -> dict[str, Any]:
    paths = truncated_dataset(shipped(), seconds, tmp / "e-fleet")
    rounds = []
    end = time.monotonic() + 60 * minutes
    with Stack(tmp, cfg_path, 2) as st:
        i = 0
        while time.monotonic() < end:
            res = st.replay(f"bench-soak{i}", [str(tmp / "e-fleet")])
            rounds.append(
                {
                    "round": i,
                    "wall_s": round(res["wall_s"], 2),
                    "steps": res["summary"].get("steps"),
                    "missing": res["summary"].get("missing"),
                    "returncode": res["returncode"],
                    "rss_mb": {w: proc_rss_mb(p) for w, p in st.pids.items()},
                    "uptime": uptime(),
                }
            )
            print(f"e. round {i}: {rounds[-1]['wall_s']} s, missing {rounds[-1]['missing']}", flush=True)
            i += 1
    return {"logs": len(paths), "minutes": minutes, "rounds": rounds}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument(
        "--cache-dir", required=True, help="where the demo-profile BRT cache is (built if missing)"
    )
    ap.add_argument("--parts", default="a,b,c,d", help="comma-separated subset of a,b,c,d (default all)")
    ap.add_argument("--runs", type=int, default=1, help="repetitions of part a through the services")
    ap.add_argument(
        "--logs",
        default="k729",
        help="logs of parts a and b: k729 (every k729 file), taf (k729 + k733) or a comma-separated list of files",
    )
    ap.add_argument("--workers", default="1,2,4", help="part b's workers per service")
    ap.add_argument("--pairs", default="10,50,200", help="part c's concurrent pairs")
    ap.add_argument("--latency-seconds", type=float, default=20.0, help="part c's window of k733 (s)")
    ap.add_argument(
        "--fleet-seconds", type=float, default=0.0, help="parts d/e: first S s of each log (0: all)"
    )
    ap.add_argument("--no-compare", action="store_true", help="part d without the in-process comparison")
    ap.add_argument("--soak", type=float, default=0.0, metavar="MINUTES", help="part e: looped fleet replay")
    ap.add_argument("--out", default=str(REPO / "benchmarks/results/bench_fleet.json"))
    args = ap.parse_args(argv)
    parts = [p.strip() for p in args.parts.split(",") if p.strip()]
    bad = [p for p in parts if p not in "abcd" or len(p) != 1]
    if bad:
        ap.error(f"--parts: unknown part(s) {bad}")
    if args.logs == "k729":
        logs = [p for p in shipped(False) if p.parent.name.startswith("k729")]
    elif args.logs == "taf":
        logs = shipped(False)
    else:
        logs = [Path(p).resolve() for p in args.logs.split(",")]
    from nabrt.common.zenoh_runtime import free_endpoint

    doc: dict[str, Any] = {"machine": machine(), "args": vars(args), "uptime_start": uptime(), "parts": {}}
    print(json.dumps(doc["machine"]), "|", doc["uptime_start"], flush=True)

    def save() -> None:
        doc["uptime_end"] = uptime()
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        Path(args.out).write_text(json.dumps(doc, indent=1, default=str))

    def checkpoint_d(partial: dict[str, Any]) -> None:
        doc["parts"]["d"] = partial
        save()

    with tempfile.TemporaryDirectory(prefix="bench_fleet_") as t:
        tmp = Path(t)
        cfg_path = write_config(tmp / "c.toml", Path(args.cache_dir), free_endpoint(), tmp / "verdicts")
        from nabrt.brt_cache.cache import ensure_cache
        from nabrt.common.config import load_config

        ensure_cache(load_config(cfg_path, env={}), progress=True)
        if "a" in parts:
            doc["parts"]["a"] = part_a(tmp, cfg_path, logs, args.runs)
        if "b" in parts:
            doc["parts"]["b"] = part_b(tmp, cfg_path, logs, [int(w) for w in args.workers.split(",")])
        if "c" in parts:
            doc["parts"]["c"] = part_c(
                tmp, cfg_path, [int(n) for n in args.pairs.split(",")], args.latency_seconds
            )
        if "d" in parts:
            doc["parts"]["d"] = part_d(tmp, cfg_path, args.fleet_seconds, not args.no_compare, checkpoint_d)
        if args.soak > 0:
            doc["parts"]["e"] = part_e(tmp, cfg_path, args.fleet_seconds, args.soak)
    save()
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
