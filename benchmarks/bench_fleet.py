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
   time, steps, missing steps, exit code, monitors' counts and the processes' RSS, and a pass/fail
   line (every round complete with round 0's counts; RSS after round 2 within a bound:
   ``soak_verdict``).

Usage::

    .venv/bin/python benchmarks/bench_fleet.py --cache-dir DIR [--parts a,b,d] [--out FILE.json]
    .venv/bin/python benchmarks/bench_fleet.py --cache-dir DIR --quick      # a, b, c in ~6 minutes

a also runs the in-process FLEET pipeline (``run_fleet_inprocess``: every log in lockstep) where it
exists, beside the per-log loop, and compares their verdicts; ``--runs N`` repeats a's services and
in-process runs and reports medians. b gives, per service, each worker's received count over 1/W of
the W = 1 total and passes a service when every worker of every W is within 20% (the routed inputs
alone beside it). c adds a per-hop breakdown (:class:`HopRecorder`: frame, prediction, negotiation
and verdict batches as an observer process sees them, the arbiter's own ``latency_ms``, degraded
reasons) and the cores each process kept busy.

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
K729 = TAF / "recorded_trackfiles/k729_2022-03-16"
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
        # why frames were resent (the replay's warnings: a change of the stages' workers, a stall, a
        # router outage), kept even when the replay succeeds
        resends = [ln.strip()[-300:] for ln in out.stderr.splitlines() if "resent" in ln or "router" in ln]
        return {
            "returncode": out.returncode,
            "wall_s": wall,
            "replay_cpu_s": (after.ru_utime + after.ru_stime) - (before.ru_utime + before.ru_stime),
            "summary": summary,
            "stderr_tail": out.stderr[-1500:] if out.returncode else "",
            "resend_warnings": resends[:20],
            "n_resend_warnings": len(resends),
        }


def stats_docs(cfg_path: Path, services: list[str]) -> list[tuple[str, str, dict[str, Any]]]:
    """(service, worker, stats document) of every worker of ``services`` that answers its stats
    queryable (documents that are not JSON objects are left out)."""
    from nabrt.common import keys
    from nabrt.common import zenoh_runtime as zr
    from nabrt.common.config import load_config

    cfg = load_config(cfg_path, env={})
    docs: list[tuple[str, str, dict[str, Any]]] = []
    with zr.open_session(cfg, "client", wait_s=10.0) as session:
        for svc in services:
            ok, _ = zr.get_all(session, keys.stats_all(svc), None, 5.0)
            for k, payload in ok:
                try:
                    doc = json.loads(payload)
                    worker = k.split("/")[3]
                except (ValueError, IndexError):
                    continue
                if isinstance(doc, dict):
                    docs.append((svc, worker, doc))
    return docs


def stats_received(cfg_path: Path, services: list[str]) -> dict[str, dict[str, Any]]:
    """service → worker → {received, source}: ``traffic.received`` where reported, else the sum of the
    stats' endpoint requests (every subscription and queryable of the worker counts its messages)."""
    out: dict[str, dict[str, Any]] = {}
    for svc, worker, doc in stats_docs(cfg_path, services):
        traffic = doc.get("traffic")
        if isinstance(traffic, dict) and "received" in traffic:
            out.setdefault(svc, {})[worker] = {
                "received": int(traffic["received"]),
                "by_input": {str(k): int(v) for k, v in (traffic.get("by_input") or {}).items()},
                "source": "traffic",
            }
        else:
            n = sum(int(e.get("requests", 0)) for e in doc.get("endpoints", {}).values())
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


def _median(xs: list[float]) -> float | None:
    xs = [x for x in xs if x is not None]
    return round(float(np.median(xs)), 3) if xs else None


def inprocess(cfg_path: Path, paths: list[Path], fleet: bool = False) -> dict[str, Any]:
    """The in-process pipeline over ``paths``: pair-steps/s, CPU per pair-step, verdicts by key.

    ``fleet``: every log in one ``run_fleet_inprocess`` call (frame i of every log in one batch;
    services/pipeline.py, where it exists), else ``run_inprocess`` per log, one after the other."""
    from nabrt.brt_cache.cache import ensure_cache
    from nabrt.brt_cache.lookup import BRTSet
    from nabrt.common.config import load_config
    from nabrt.common.logs import load_log
    from nabrt.services import pipeline
    from nabrt.services.pipeline import default_stages, run_inprocess

    cfg = load_config(cfg_path, env={})
    brt = BRTSet.open(ensure_cache(cfg, progress=False))
    pred, nego = default_stages(cfg)
    verdicts: dict[tuple[str, int, int, int], Any] = {}
    steps = 0
    # warm-up (first calls compile kernels and load the model's lazy parts); not timed
    run_inprocess(load_log(paths[0]), "auto", cfg, predictor=pred, negotiator=nego, brt=brt, run="warmup")
    pred, nego = default_stages(cfg)  # fresh stages: no state carried over from the warm-up
    logs = [load_log(p) for p in paths]
    c0, t0 = time.process_time(), time.perf_counter()
    if fleet:
        results = pipeline.run_fleet_inprocess(logs, "auto", cfg, predictor=pred, negotiator=nego, brt=brt)
    else:
        results = [run_inprocess(lg, "auto", cfg, predictor=pred, negotiator=nego, brt=brt) for lg in logs]
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    for res in results:
        steps += len(res.verdicts)
        for v in res.verdicts:
            verdicts[(v.log, v.ego, v.other, v.seq)] = v
    return {
        "mode": "run_fleet_inprocess (all logs in lockstep)" if fleet else "run_inprocess per log",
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
        "resent_frames": res["summary"].get("resent_frames"),
        "resend_warnings": res.get("resend_warnings", []),
        "n_resend_warnings": res.get("n_resend_warnings", 0),
        "returncode": res["returncode"],
        "stderr_tail": res["stderr_tail"],
    }


# -- parts ---------------------------------------------------------------------------------------
def part_header() -> dict[str, Any]:
    """What each part records of where it ran: git HEAD (and local changes), the load before it."""
    m = machine()
    return {"git_head": m["git_head"], "git_dirty_files": m["git_dirty_files"], "uptime": [uptime()]}


def part_a(tmp: Path, cfg_path: Path, paths: list[Path], runs: int) -> dict[str, Any]:
    from nabrt.services import pipeline

    out: dict[str, Any] = {
        **part_header(),
        "logs": [_rel(p) for p in paths],
        "runs": runs,
        "services": [],
    }
    with Stack(tmp, cfg_path, 1) as st:
        for i in range(runs):
            before = cpu_of(st.pids)
            res = st.replay(f"bench-a{i}", [str(p) for p in paths])
            out["services"].append(steps_and_cpu(st, before, res))
            out["uptime"].append(uptime())
            print(
                f"a. services run {i}: {out['services'][-1]['pair_steps_per_s']} pair-steps/s"
                f" ({out['services'][-1]['cpu_ms_per_pair_step_total']} ms CPU per pair-step) | {uptime()}",
                flush=True,
            )
    sv = out["services"]
    stages = sorted({k for r in sv for k in r["cpu_ms_per_pair_step"]})
    out["services_median"] = {
        "pair_steps_per_s": _median([r["pair_steps_per_s"] for r in sv]),
        "cpu_ms_per_pair_step_total": _median([r["cpu_ms_per_pair_step_total"] for r in sv]),
        "cpu_ms_per_pair_step": {k: _median([r["cpu_ms_per_pair_step"].get(k) for r in sv]) for k in stages},
    }
    modes = [False] + ([True] if hasattr(pipeline, "run_fleet_inprocess") else [])
    per_mode: dict[bool, list[dict[str, Any]]] = {m: [] for m in modes}
    ref: dict[Any, Any] | None = None
    for i in range(runs):
        for fleet in modes:
            ip = inprocess(cfg_path, paths, fleet=fleet)
            got = ip.pop("verdicts")
            if not fleet and ref is None:
                ref = got
            elif fleet and ref is not None:  # the fleet's verdicts against the per-log loop's
                c = compare(got, ref)
                ip["against_per_log"] = {
                    "per_log": c["inprocess"],
                    "fleet": c["services"],
                    "missing_in_fleet": c["missing_in_services"],
                    "extra_in_fleet": c["extra_in_services"],
                    "exact": c["exact"],
                    "same_decision": c["same_decision"],
                    "examples_differing": c["examples_differing"],
                }
            per_mode[fleet].append(ip)
            out["uptime"].append(uptime())
            print(
                f"a. in process ({ip['mode']}) run {i}: {ip['pair_steps_per_s']:.1f} pair-steps/s,"
                f" {ip['cpu_ms_per_pair_step']:.3f} ms CPU per pair-step | {uptime()}",
                flush=True,
            )

    def summarise(rs: list[dict[str, Any]]) -> dict[str, Any]:
        doc = dict(rs[0])  # the first run's figures (old key layout), medians over the runs beside
        doc["runs"] = rs
        doc["median_pair_steps_per_s"] = _median([r["pair_steps_per_s"] for r in rs])
        doc["median_cpu_ms_per_pair_step"] = _median([r["cpu_ms_per_pair_step"] for r in rs])
        return doc

    out["inprocess"] = summarise(per_mode[False])
    if True in per_mode:
        out["inprocess_fleet"] = summarise(per_mode[True])
    else:
        out["inprocess_fleet"] = {"absent": "services.pipeline.run_fleet_inprocess does not exist here"}
    # issue 15's bars: >= 1,000 pair-steps/s through the services, >= 2,000 in process (the better mode)
    best_ip = max(
        (d.get("median_pair_steps_per_s") or 0.0)
        for d in (out["inprocess"], out["inprocess_fleet"])
        if isinstance(d, dict)
    )
    sv_rate = out["services_median"]["pair_steps_per_s"] or 0.0
    out["targets"] = {
        "services_pair_steps_per_s": {"median": sv_rate, "limit": 1000, "pass": sv_rate >= 1000},
        "inprocess_pair_steps_per_s": {"median": best_ip, "limit": 2000, "pass": best_ip >= 2000},
    }
    print(f"a. targets: {out['targets']}", flush=True)
    return out


UNROUTED_INPUTS = ("frames", "control")
"""Inputs every worker of a stage takes by design (not routed by shard): left out of the routed figure."""


def part_b(tmp: Path, cfg_path: Path, paths: list[Path], ws: list[int]) -> dict[str, Any]:
    """Per worker, the messages received during one replay (traffic.received of the stats, less the
    count before), for W = ``ws`` workers per service; each worker against 1/W of the W = 1 total:
    within 20% (0.8 to 1.2) for every worker and every W passes. The routed inputs alone (by_input
    without frames and control markers) are reported beside."""
    services = ["reachability", "verdicts", "predictor", "negotiation", "arbiter"]
    out: dict[str, Any] = {**part_header(), "logs": [_rel(p) for p in paths], "by_workers": {}}
    for w in ws:
        with Stack(tmp, cfg_path, w) as st:
            base = stats_received(cfg_path, services)
            before = cpu_of(st.pids)
            res = st.replay(f"bench-b{w}", [str(p) for p in paths])
            time.sleep(0.5)  # the last inputs are counted
            after = stats_received(cfg_path, services)
            run = steps_and_cpu(st, before, res)

        def delta(svc: str, wk: str, field: str | None = None, after: dict = after, base: dict = base) -> int:
            a, b = after[svc][wk], base.get(svc, {}).get(wk, {})
            if field is None:
                return int(a["received"]) - int(b.get("received", 0))
            return int(a.get("by_input", {}).get(field, 0)) - int(b.get("by_input", {}).get(field, 0))

        per = {svc: {wk: delta(svc, wk) for wk in after.get(svc, {})} for svc in services}
        by_input = {
            svc: {
                wk: {f: delta(svc, wk, f) for f in after[svc][wk].get("by_input", {})}
                for wk in after.get(svc, {})
            }
            for svc in services
        }
        routed = {
            svc: {wk: sum(n for f, n in ins.items() if f not in UNROUTED_INPUTS) for wk, ins in d.items()}
            for svc, d in by_input.items()
        }
        src = sorted({d["source"] for s in after.values() for d in s.values()})
        out["by_workers"][str(w)] = {
            "received": per,
            "routed_received": routed,
            "by_input": by_input,
            "source": src,
            "run": run,
            "uptime": uptime(),
        }
        print(
            f"b. W={w}: {run['pair_steps']} pair-steps, {run['pair_steps_per_s']}/s; received per worker: "
            + ", ".join(f"{s} {sorted(v.values())}" for s, v in per.items())
            + f" | {uptime()}",
            flush=True,
        )
    one = out["by_workers"].get("1")
    if one:
        max_ratio: dict[str, dict[str, float]] = {}
        spread: dict[str, dict[str, dict[str, Any]]] = {}
        passed: dict[str, bool] = {}
        for field, name in (("received", ""), ("routed_received", "routed_")):
            for w, doc in out["by_workers"].items():
                for svc, pw in doc[field].items():
                    ref = sum(one[field].get(svc, {}).values())
                    if not ref or not pw:
                        continue
                    ideal = ref / int(w)
                    ratios = [n / ideal for n in pw.values()]
                    ok = len(pw) == int(w) and all(0.8 <= r <= 1.2 for r in ratios)
                    spread.setdefault(svc, {})[f"{name}W{w}"] = {
                        "workers": len(pw),
                        "ideal": round(ideal, 1),
                        "min_over_ideal": round(min(ratios), 3),
                        "max_over_ideal": round(max(ratios), 3),
                        "within_20pct": ok,
                    }
                    if not name:
                        max_ratio.setdefault(svc, {})[w] = round(max(ratios), 3)
                        passed[svc] = passed.get(svc, True) and ok
        out["max_worker_over_ideal"] = max_ratio  # 1.0 = exactly 1/W of the W = 1 figure
        out["per_worker_over_ideal"] = spread
        out["pass_within_20pct"] = passed
        for svc in services:
            if svc in spread:
                print(
                    f"b. {svc:12s} pass={passed.get(svc)} "
                    + " ".join(
                        f"{k}:{d['min_over_ideal']}-{d['max_over_ideal']}" for k, d in spread[svc].items()
                    ),
                    flush=True,
                )
    return out


class HopRecorder:
    """Notes, in the benchmark's own process, when each message of a run arrives: the frames, the plan,
    prediction, negotiation and verdict batches (one per (log, frame, shard)). Times are
    ``time.monotonic()`` (CLOCK_MONOTONIC, one clock for every process of the machine). The callbacks
    run on Zenoh's thread and only append; decoding waits until :meth:`breakdown`."""

    KINDS = ("plan", "pred", "nego", "verdict")

    def __init__(self, cfg_path: Path, run: str) -> None:
        import zenoh

        from nabrt.common import keys
        from nabrt.common.config import load_config
        from nabrt.common.zenoh_runtime import zenoh_config

        self.run = run
        self.session = zenoh.open(zenoh_config(load_config(cfg_path, env={}), "client", wait_s=10.0))
        self.frames: list[tuple[float, str, bytes]] = []
        self.batches: dict[str, list[tuple[float, str, bytes | None]]] = {k: [] for k in self.KINDS}
        self._subs = []

        def on_frame(sample: Any) -> None:
            self.frames.append((time.monotonic(), str(sample.key_expr), sample.payload.to_bytes()))

        self._subs.append(
            self.session.declare_subscriber(
                keys.frames_all(run), zenoh.handlers.Callback(on_frame, indirect=False)
            )
        )
        for kind in self.KINDS:
            box = self.batches[kind]
            keep = kind == "verdict"  # the verdicts carry the arbiter's own latency figures

            def on_batch(sample: Any, box: list = box, keep: bool = keep) -> None:
                box.append(
                    (time.monotonic(), str(sample.key_expr), sample.payload.to_bytes() if keep else None)
                )

            self._subs.append(
                self.session.declare_subscriber(
                    f"nabrt/{run}/{kind}/**", zenoh.handlers.Callback(on_batch, indirect=False)
                )
            )
        time.sleep(0.3)  # the declarations reach the router before the replay starts

    def close(self) -> None:
        for s in self._subs:
            try:
                s.undeclare()
            except Exception:
                pass
        self.session.close()

    def __enter__(self) -> HopRecorder:
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()

    def breakdown(self) -> dict[str, Any]:
        """Per verified pair-step (each verdict of a batch on (log, seq, shard)): the time from the
        frame's first message (its plan batches go out just before the frame) to its shard's prediction
        batch, from there to the negotiation batch, from there to the verdict batch (the last two only
        where the batches came in that order), and frame to verdict, as this observer saw them; the
        frame's lag behind the log's schedule (a replay held back by its window) and schedule to
        verdict; how many verdicts came before their prediction or negotiation batch (decided at the
        deadline); the arbiter's own figures from ``Verdict.latency_ms`` (lookup round trip, decide,
        wait, total from the frame's arrival at the arbiter); the reasons of degraded monitors, counted."""
        from nabrt.common.messages import Frame, MessageError, verdicts_of

        first: dict[tuple[str, int], float] = {}
        ts_of: dict[tuple[str, int], int] = {}
        for t, _key, payload in self.frames:
            try:
                f = Frame.from_wire(payload)
            except MessageError:
                continue
            k = (f.log, f.seq)
            first[k] = min(first.get(k, t), t)
            ts_of[k] = f.timestamp_ms
        frame_t = dict(first)
        # the log's schedule at --speed real: frame k due at anchor + timestamp; the anchor is the
        # log's least-lagged frame, so a replay held back by its window shows as schedule lag
        anchor: dict[str, float] = {}
        for (lg, seq), t in frame_t.items():
            a = t - ts_of[(lg, seq)] / 1000.0
            anchor[lg] = min(anchor.get(lg, a), a)
        due = {k: anchor[k[0]] + ts / 1000.0 for k, ts in ts_of.items()}
        at: dict[str, dict[tuple[str, int, int], float]] = {k: {} for k in self.KINDS}
        for kind, box in self.batches.items():
            for t, key, _ in box:
                parts = key.split("/")  # nabrt/<run>/<kind>/<shard>/<log>/<seq>
                try:
                    k3 = (parts[4], int(parts[5]), int(parts[3]))
                except (IndexError, ValueError):
                    continue
                at[kind][k3] = min(at[kind].get(k3, t), t)
                if kind == "plan":
                    first[k3[:2]] = min(first.get(k3[:2], t), t)
        hops: dict[str, list[float]] = {
            k: [] for k in ("publish_to_frame", "to_prediction", "prediction_to_negotiation",
                            "negotiation_to_verdict", "frame_to_verdict", "schedule_lag",
                            "schedule_to_verdict")
        }  # fmt: skip
        arb: dict[str, list[float]] = {}
        reasons: dict[str, int] = {}
        late = dict.fromkeys(
            ("prediction_after_verdict", "negotiation_after_verdict", "no_prediction_batch",
             "no_negotiation_batch"), 0,
        )  # fmt: skip
        n_verdicts = n_degraded = 0
        for t, key, payload in self.batches["verdict"]:
            parts = key.split("/")
            try:
                shard = int(parts[3])
                vs = verdicts_of(payload)
            except (IndexError, ValueError, MessageError):
                continue
            for v in vs:
                n_verdicts += 1
                k2, k3 = (v.log, v.seq), (v.log, v.seq, shard)
                t0 = first.get(k2)
                tp, tn = at["pred"].get(k3), at["nego"].get(k3)
                if k2 in due:
                    hops["schedule_lag"].append(1000 * (frame_t[k2] - due[k2]))
                    hops["schedule_to_verdict"].append(1000 * (t - due[k2]))
                if t0 is not None:
                    hops["frame_to_verdict"].append(1000 * (t - t0))
                    if k2 in frame_t:
                        hops["publish_to_frame"].append(1000 * (frame_t[k2] - t0))
                    if tp is not None:
                        hops["to_prediction"].append(1000 * (tp - t0))
                # a batch that came after the verdict: the arbiter decided without it (its deadline)
                late["prediction_after_verdict"] += tp is not None and tp > t
                late["negotiation_after_verdict"] += tn is not None and tn > t
                late["no_prediction_batch"] += tp is None
                late["no_negotiation_batch"] += tn is None
                if tp is not None and tn is not None and tp <= tn <= t:
                    hops["prediction_to_negotiation"].append(1000 * (tn - tp))
                if tn is not None and tn <= t:
                    hops["negotiation_to_verdict"].append(1000 * (t - tn))
                for name, ms in v.latency_ms.items():
                    arb.setdefault(name, []).append(float(ms))
                bad = [m for m in v.monitors if m.degraded]
                n_degraded += bool(bad)
                for m in bad:
                    r = " ".join(str(m.reason).split())[:90]
                    reasons[f"{m.monitor}: {r}"] = reasons.get(f"{m.monitor}: {r}", 0) + 1

        def pct(xs: list[float]) -> dict[str, Any]:
            if not xs:
                return {"n": 0}
            a = np.asarray(xs)
            return {
                "n": int(a.size),
                "p50": round(float(np.percentile(a, 50)), 2),
                "p99": round(float(np.percentile(a, 99)), 2),
                "max": round(float(a.max()), 2),
            }

        return {
            "observer_ms": {k: pct(v) for k, v in hops.items()},
            "arbiter_ms": {k: pct(v) for k, v in sorted(arb.items())},
            "messages": {"frames": len(self.frames), **{k: len(v) for k, v in self.batches.items()}},
            "verdicts": n_verdicts,
            "decided_without": late,
            "degraded": n_degraded,
            "degraded_reasons": dict(sorted(reasons.items(), key=lambda kv: -kv[1])[:8]),
        }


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
        **part_header(),
        "window_s": seconds,
        "pair_steps_per_frame_one_copy": float(per_frame),
        "levels": [],
    }
    with Stack(tmp, cfg_path, 1) as st:
        # warm-up, not measured: the workers' first calls compile kernels, load the model's lazy parts
        # and fault the cache's pages in (else the first level pays for it)
        t_w = time.monotonic()
        warm = st.replay("bench-c-warmup", [str(src)], "max")
        out["warmup"] = {"returncode": warm["returncode"], "wall_s": round(time.monotonic() - t_w, 2)}
        for n in levels:
            copies = max(1, math.ceil(n / per_frame))
            files = []
            for i in range(copies):
                d = tmp / f"c{n}" / "recorded_trackfiles" / f"k733c{i}"
                d.mkdir(parents=True, exist_ok=True)
                shutil.copy(src, d / src.name)
                files.append(str(d / src.name))
            run = f"bench-c{n}"
            before = cpu_of(st.pids)
            with HopRecorder(cfg_path, run) as rec:
                res = st.replay(run, files, "real")
                time.sleep(0.2)  # the last verdict batches reach the observer too
            hops = rec.breakdown()
            cpu = steps_and_cpu(st, before, res)
            lat = res["summary"].get("frame_to_verdict_ms", {})
            out["levels"].append(
                {
                    "target_pairs": n,
                    "copies": copies,
                    "concurrent_pairs": round(float(copies * per_frame), 1),
                    "p50_ms": lat.get("p50"),
                    "p99_ms": lat.get("p99"),
                    "n": lat.get("n"),
                    "missing": res["summary"].get("missing"),
                    "degraded": res["summary"].get("degraded"),
                    "returncode": res["returncode"],
                    "stderr_tail": res["stderr_tail"],
                    "hops": hops,
                    "cpu_ms_per_pair_step": cpu["cpu_ms_per_pair_step"],
                    "cpu_cores_busy": {
                        k: round(v * cpu["pair_steps"] / 1000 / cpu["wall_s"], 3)
                        for k, v in cpu["cpu_ms_per_pair_step"].items()
                    }
                    if cpu["wall_s"]
                    else {},
                    "uptime": uptime(),
                }
            )
            lv = out["levels"][-1]
            print(
                f"c. {n} pairs ({lv['concurrent_pairs']} concurrent): p50 {lv['p50_ms']} p99 {lv['p99_ms']} ms,"
                f" n {lv['n']}, missing {lv['missing']}, degraded {lv['degraded']} | {lv['uptime']}",
                flush=True,
            )
            for name, d in hops["observer_ms"].items():
                print(f"     {name:28s} {d}", flush=True)
            for name, d in hops["arbiter_ms"].items():
                print(f"     arbiter {name:20s} {d}", flush=True)
            print(f"     decided without (batch late or absent) {hops['decided_without']}", flush=True)
            print(f"     degraded reasons {hops['degraded_reasons']}", flush=True)
            print(f"     cores busy {lv['cpu_cores_busy']}", flush=True)
    # issue 15's bar: 50 concurrent pairs, p99 frame publish -> verdict <= 50 ms (the level nearest 50)
    near = [lv for lv in out["levels"] if lv["p99_ms"] is not None and abs(lv["concurrent_pairs"] - 50) <= 15]
    if not near:
        out["target"] = {"absent": "no measured level within 35-65 concurrent pairs"}
    else:
        lv = min(near, key=lambda x: abs(x["concurrent_pairs"] - 50))
        out["target"] = {
            "concurrent_pairs": lv["concurrent_pairs"],
            "p99_ms": lv["p99_ms"],
            "limit_ms": 50,
            "pass": lv["p99_ms"] <= 50 and not lv["missing"],
        }
        print(f"c. target (p99 <= 50 ms at ~50 pairs): {out['target']}", flush=True)
    return out


def part_d(
    tmp: Path, cfg_path: Path, seconds: float, compare_inprocess: bool, checkpoint: Any = None
) -> dict[str, Any]:
    paths = truncated_dataset(shipped(), seconds, tmp / "d-fleet")
    out: dict[str, Any] = {**part_header(), "logs": len(paths), "seconds_per_log": seconds or "all"}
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


#: part e's memory bound: from round 2 on (warm-up, caches filled) no process may grow by more
#: than this many MB, or this fraction of its round-2 RSS if larger, by the last round
SOAK_RSS_BOUND_MB = 64.0
SOAK_RSS_BOUND_FRAC = 0.15
#: ... and no process's RSS may rise faster than this over the rounds from 2 on (least squares): a
#: short soak within the bound but growing steadily still fails
SOAK_RSS_SLOPE_MB = 3.0


def worker_stats(cfg_path: Path, services: list[str], fields: tuple[str, ...]) -> dict[str, dict[str, Any]]:
    """worker -> the ``fields`` of its stats document (counters or extra stats) that it reports."""
    out: dict[str, dict[str, Any]] = {}
    for _svc, worker, doc in stats_docs(cfg_path, services):
        flat = {**doc.get("counters", {}), **doc.get("gauges", {}), **doc}
        got = {}
        for f in fields:
            v = flat.get(f)
            if isinstance(v, list):
                v = len(v)
            if isinstance(v, (int, float)):
                got[f] = v
        out[worker] = got
    return out


def proc_threads(pid: int) -> int | None:
    """The number of threads of a live process (None when it is gone)."""
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("Threads:"):
                return int(line.split()[1])
    except (OSError, ValueError):
        pass
    return None


def soak_verdict(rounds: list[dict[str, Any]]) -> dict[str, Any]:
    """Part e's pass/fail: every round complete (exit 0, missing 0, the steps and the monitors'
    counts of round 0), and no process's RSS grown after round 2 by more than the bound."""
    bad_rounds = []
    if rounds:
        ref = rounds[0]
        for r in rounds:
            ok = (
                r["returncode"] == 0
                and r["missing"] == 0
                and r["steps"] is not None
                and r["steps"] == ref["steps"]
                and r.get("monitors") == ref.get("monitors")
            )
            if not ok:
                bad_rounds.append(r["round"])
    growth: dict[str, dict[str, float]] = {}
    rss_ok = len(rounds) >= 4
    if len(rounds) >= 4:
        base, last = rounds[2]["rss_mb"], rounds[-1]["rss_mb"]
        for w, b in base.items():
            lv = last.get(w)
            if not b or not lv:
                rss_ok = False
                continue
            bound = max(SOAK_RSS_BOUND_MB, SOAK_RSS_BOUND_FRAC * b["rss_mb"])
            g = lv["rss_mb"] - b["rss_mb"]
            xs = [r["round"] for r in rounds[2:] if r["rss_mb"].get(w)]
            ys = [r["rss_mb"][w]["rss_mb"] for r in rounds[2:] if r["rss_mb"].get(w)]
            mx = sum(xs) / len(xs)
            slope = sum((x - mx) * (y - sum(ys) / len(ys)) for x, y in zip(xs, ys, strict=True)) / max(
                1e-9, sum((x - mx) ** 2 for x in xs)
            )
            growth[w] = {
                "round2_mb": b["rss_mb"],
                "last_mb": lv["rss_mb"],
                "growth_mb": round(g, 1),
                "bound_mb": round(bound, 1),
                "slope_mb_per_round": round(slope, 2),
            }
            if g > bound or slope > SOAK_RSS_SLOPE_MB:
                rss_ok = False
    passed = bool(rounds) and not bad_rounds and rss_ok
    bound_doc = (
        f"RSS of every process at the last round <= its round-2 RSS + max({SOAK_RSS_BOUND_MB:.0f} MB, "
        f"{SOAK_RSS_BOUND_FRAC:.0%} of it), and rising <= {SOAK_RSS_SLOPE_MB:.0f} MB a round from round 2 on; "
        "needs >= 4 rounds"
    )
    line = (
        f"soak {'PASS' if passed else 'FAIL'}: {len(rounds)} rounds, incomplete rounds {bad_rounds or 'none'}, "
        f"memory {'bounded' if rss_ok else 'NOT bounded'} ({bound_doc})"
    )
    return {
        "pass": passed,
        "line": line,
        "incomplete_rounds": bad_rounds,
        "rss_bounded": rss_ok,
        "rss_bound": bound_doc,
        "rss_growth_after_round2": growth,
    }


def part_e(tmp: Path, cfg_path: Path, seconds: float, minutes: float) -> dict[str, Any]:
    """The fleet of d replayed in a loop into new runs bench-soak<i> for ``minutes``: per round the
    wall time, steps, missing, exit code, the monitors' counts, the RSS of every process, and the
    stateful workers' run counts; then :func:`soak_verdict`'s pass/fail line."""
    paths = truncated_dataset(shipped(), seconds, tmp / "e-fleet")
    rounds: list[dict[str, Any]] = []
    end = time.monotonic() + 60 * minutes
    out: dict[str, Any] = {**part_header(), "logs": len(paths), "minutes": minutes, "rounds": rounds}
    with Stack(tmp, cfg_path, 2) as st:
        i = 0
        while time.monotonic() < end:
            res = st.replay(f"bench-soak{i}", [str(tmp / "e-fleet")])
            sm = res["summary"]
            try:
                runs_held = worker_stats(
                    cfg_path,
                    ["verdicts", "arbiter", "predictor"],
                    (
                        "runs_in_memory",
                        "runs_evicted",
                        "runs_forgotten",
                        "runs",
                        "takeover_verdicts_read",
                        "py_blocks",
                        "published_batches",
                    ),
                )
            except Exception as exc:  # the figures of the round are kept without them
                runs_held = {"error": f"{type(exc).__name__}: {exc}"}
            rounds.append(
                {
                    "round": i,
                    "wall_s": round(res["wall_s"], 2),
                    "steps": sm.get("steps"),
                    "missing": sm.get("missing"),
                    "returncode": res["returncode"],
                    "monitors": {
                        m: {k: c.get(k) for k in ("verdicts", "breaches", "degraded")}
                        for m, c in (sm.get("monitors") or {}).items()
                        if isinstance(c, dict)
                    },
                    "rss_mb": {w: proc_rss_mb(p) for w, p in st.pids.items()},
                    "threads": {w: proc_threads(p) for w, p in st.pids.items()},
                    "workers": runs_held,
                    "n_resend_warnings": res["n_resend_warnings"],
                    "stderr_tail": res["stderr_tail"][-600:],
                    "uptime": uptime(),
                }
            )
            r = rounds[-1]
            rss = " ".join(f"{w}={v['rss_mb']:.0f}" for w, v in r["rss_mb"].items() if v)
            print(
                f"e. round {i}: {r['wall_s']} s, steps {r['steps']}, missing {r['missing']}, rc {r['returncode']}, "
                f"RSS MB {rss}",
                flush=True,
            )
            i += 1
    out["uptime"].append(uptime())
    out["verdict"] = soak_verdict(rounds)
    print(f"e. {out['verdict']['line']}", flush=True)
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument(
        "--cache-dir", required=True, help="where the demo-profile BRT cache is (built if missing)"
    )
    ap.add_argument(
        "--parts", default=None, help="comma-separated subset of a,b,c,d (default all; --quick: a,b,c)"
    )
    ap.add_argument(
        "--runs", type=int, default=1, help="repetitions of part a (services and in process); medians"
    )
    ap.add_argument(
        "--logs",
        default=None,
        help="logs of parts a and b: k729 (every k729 file; the default), k729x4 (k729 files 001, 004, "
        "007, 010), taf (k729 + k733) or a comma-separated list of files",
    )
    ap.add_argument(
        "--logs-b",
        default=None,
        help="part b's logs when not --logs (same forms; --quick: k729 file 004, whose 15 egos are too few "
        "shards for the 20%% band at W = 4: judge the band on every k729 file, the default)",
    )
    ap.add_argument("--workers", default="1,2,4", help="part b's workers per service")
    ap.add_argument("--pairs", default="10,50,200", help="part c's concurrent pairs")
    ap.add_argument(
        "--latency-seconds", type=float, default=None, help="part c's window of k733 (s; 20, --quick 5)"
    )
    ap.add_argument(
        "--quick",
        action="store_true",
        help="a short version of a, b, c for a rerun in about 6 minutes: a on k729x4, b on k729 file 004, "
        "c on a 5 s window (options given explicitly still win)",
    )
    ap.add_argument(
        "--fleet-seconds", type=float, default=0.0, help="parts d/e: first S s of each log (0: all)"
    )
    ap.add_argument("--no-compare", action="store_true", help="part d without the in-process comparison")
    ap.add_argument("--soak", type=float, default=0.0, metavar="MINUTES", help="part e: looped fleet replay")
    ap.add_argument("--out", default=str(REPO / "benchmarks/results/bench_fleet.json"))
    args = ap.parse_args(argv)
    if args.parts is None:
        args.parts = "a,b,c" if args.quick else "a,b,c,d"
    if args.logs is None:
        args.logs = "k729x4" if args.quick else "k729"
    if args.logs_b is None and args.quick:
        args.logs_b = str(K729 / "vehicle_tracks_004.csv")
    if args.latency_seconds is None:
        args.latency_seconds = 5.0 if args.quick else 20.0
    parts = [p.strip() for p in args.parts.split(",") if p.strip()]
    bad = [p for p in parts if p not in "abcd" or len(p) != 1]
    if bad:
        ap.error(f"--parts: unknown part(s) {bad}")

    def log_set(spec: str) -> list[Path]:
        if spec == "k729":
            return [p for p in shipped(False) if p.parent.name.startswith("k729")]
        if spec == "k729x4":
            return [K729 / f"vehicle_tracks_{i:03d}.csv" for i in (1, 4, 7, 10)]
        if spec == "taf":
            return shipped(False)
        return [Path(p).resolve() for p in spec.split(",")]

    logs = log_set(args.logs)
    logs_b = log_set(args.logs_b) if args.logs_b else logs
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
        t_all = time.monotonic()

        def run_part(name: str, fn: Any, *a: Any) -> None:
            """One part; a part that fails is recorded (its error) and the others still run."""
            t0 = time.monotonic()
            try:
                doc["parts"][name] = fn(*a)
            except Exception as exc:
                import traceback

                doc["parts"][name] = {
                    "error": f"{type(exc).__name__}: {exc}",
                    "traceback": traceback.format_exc()[-3000:],
                    "uptime": [uptime()],
                }
                print(f"{name}. FAILED: {type(exc).__name__}: {exc}", flush=True)
            if isinstance(doc["parts"][name], dict):
                doc["parts"][name]["part_wall_s"] = round(time.monotonic() - t0, 1)
            save()  # each part's figures are kept even if a later part is cut short

        if "a" in parts:
            run_part("a", part_a, tmp, cfg_path, logs, args.runs)
        if "b" in parts:
            run_part("b", part_b, tmp, cfg_path, logs_b, [int(w) for w in args.workers.split(",")])
        if "c" in parts:
            run_part(
                "c", part_c, tmp, cfg_path, [int(n) for n in args.pairs.split(",")], args.latency_seconds
            )
        if "d" in parts:
            doc["parts"]["d"] = part_d(tmp, cfg_path, args.fleet_seconds, not args.no_compare, checkpoint_d)
        if args.soak > 0:
            doc["parts"]["e"] = part_e(tmp, cfg_path, args.fleet_seconds, args.soak)
    doc["wall_s"] = round(time.monotonic() - t_all, 1)
    save()
    print(f"wrote {args.out} ({doc['wall_s']} s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
