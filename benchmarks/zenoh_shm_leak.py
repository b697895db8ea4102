"""The soak's per-round memory growth, reproduced with Zenoh alone: shared memory left mapped.

Issue 15's 30-minute soak grew every process that carried run traffic, the router included, about
19.5 MB per ``nabrt replay`` process (``benchmarks/soak_sessions.py``: a new session per round grows,
one session for every round does not). The cause is zenoh's shared-memory transport optimisation
(on by default in zenoh 1.x): a session copies each payload above a threshold (3 KB) into a shared
memory pool of its own (16 MiB), every process on the host that receives those samples maps the
pool, and with zenoh 1.10.2 the mapping stays after the sending session has closed.

This script has no nabrt code in the data path: a router (child process), a long-lived *worker*
session that subscribes to ``bench/*/in/**`` and answers each sample with a small put, and each
round a new *sender* session in a child process (a ``nabrt replay``) that subscribes to the answers,
publishes ``--messages`` payloads of ``--payload`` bytes on keys of its own, waits for every
answer and closes. After each round it prints the router's and the worker's RSS, for each setting of
``transport/shared_memory/enabled``, and the least-squares slope (MB a round) from round 1 on; and
writes them as JSON. nabrt sets the key from ``zenoh.shared_memory`` (default false).

    .venv/bin/python benchmarks/zenoh_shm_leak.py [--rounds 8] [--payload 60000] [--json OUT]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import zenoh

REPO = Path(__file__).resolve().parents[1]


def _config(mode: str, shm: bool, listen: str | None = None, connect: str | None = None) -> zenoh.Config:
    c = zenoh.Config()
    c.insert_json5("mode", json.dumps(mode))
    if listen:
        c.insert_json5("listen/endpoints", json.dumps([listen]))
    if connect:
        c.insert_json5("connect/endpoints", json.dumps([connect]))
    c.insert_json5("scouting/multicast/enabled", "false")
    c.insert_json5("transport/shared_memory/enabled", json.dumps(bool(shm)))
    return c


def rss_mb(pid: int) -> float:
    """Resident set size of ``pid`` (Linux /proc)."""
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024.0
    raise RuntimeError(f"no VmRSS for pid {pid}")


def _router(endpoint: str, shm: bool) -> None:
    with zenoh.open(_config("router", shm, listen=endpoint)):
        print("up", flush=True)
        sys.stdin.read()  # until the parent closes the pipe


def _sender(endpoint: str, shm: bool, tag: str, messages: int, payload: int) -> None:
    block = {"congestion_control": zenoh.CongestionControl.BLOCK}
    with zenoh.open(_config("client", shm, connect=endpoint)) as s:
        got = [0]
        sub = s.declare_subscriber(f"bench/{tag}/out/**", lambda _smp: got.__setitem__(0, got[0] + 1))
        time.sleep(0.2)  # the subscriber's declaration reaches the worker's writer-side filter
        data = os.urandom(payload)
        for i in range(messages):
            s.put(f"bench/{tag}/in/{i % 64}/{i}", data, **block)
        deadline = time.monotonic() + 30.0
        while got[0] < messages and time.monotonic() < deadline:
            time.sleep(0.02)
        sub.undeclare()
        print(json.dumps({"sent": messages, "answered": got[0]}), flush=True)


def one_setting(shm: bool, rounds: int, messages: int, payload: int) -> dict[str, Any]:
    """Rounds of a new sender process against one router and one worker, RSS after each."""
    from nabrt.common.zenoh_runtime import free_endpoint

    endpoint = free_endpoint()
    me = [sys.executable, str(Path(__file__).resolve())]
    router = subprocess.Popen(
        [*me, "--role", "router", "--endpoint", endpoint, "--shm", str(int(shm))],
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        text=True,
    )
    out: dict[str, Any] = {"shared_memory": shm, "rounds": []}
    try:
        assert router.stdout is not None and router.stdout.readline().strip() == "up"
        with zenoh.open(_config("client", shm, connect=endpoint)) as worker:

            def answer(smp: zenoh.Sample) -> None:
                parts = str(smp.key_expr).split("/")
                worker.put("/".join([parts[0], parts[1], "out", *parts[3:]]), b"ok")

            sub = worker.declare_subscriber("bench/*/in/**", answer)
            time.sleep(0.3)
            for r in range(rounds):
                t0 = time.monotonic()
                done = subprocess.run(
                    [
                        *me,
                        "--role",
                        "sender",
                        "--endpoint",
                        endpoint,
                        "--shm",
                        str(int(shm)),
                        "--tag",
                        f"r{r}",
                        "--messages",
                        str(messages),
                        "--payload",
                        str(payload),
                    ],
                    capture_output=True,
                    text=True,
                    timeout=120,
                    check=True,
                )
                time.sleep(0.5)
                row = {"round": r, "wall_s": round(time.monotonic() - t0, 2)}
                row |= json.loads(done.stdout.strip().splitlines()[-1])
                row |= {
                    "router_rss_mb": round(rss_mb(router.pid), 1),
                    "worker_rss_mb": round(rss_mb(os.getpid()), 1),
                }
                out["rounds"].append(row)
                print(f"shared_memory={shm} {row}", flush=True)
            sub.undeclare()
    finally:
        router.kill()
        router.wait()
    later = out["rounds"][1:]
    x = np.arange(len(later), dtype=float)
    for who in ("router", "worker"):
        y = np.array([r[f"{who}_rss_mb"] for r in later])
        out[f"{who}_mb_per_round"] = round(float(np.polyfit(x, y, 1)[0]), 2) if len(later) >= 2 else None
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--rounds", type=int, default=8)
    ap.add_argument("--messages", type=int, default=740, help="payloads a sender publishes")
    ap.add_argument("--payload", type=int, default=60000, help="bytes per payload (the threshold is 3 KB)")
    ap.add_argument("--json", default=None, help="output (default benchmarks/results/zenoh_shm_leak.json)")
    ap.add_argument("--role", choices=("main", "router", "sender"), default="main", help=argparse.SUPPRESS)
    ap.add_argument("--endpoint", help=argparse.SUPPRESS)
    ap.add_argument("--shm", type=int, default=0, help=argparse.SUPPRESS)
    ap.add_argument("--tag", default="r0", help=argparse.SUPPRESS)
    a = ap.parse_args(argv)
    if a.role == "router":
        _router(a.endpoint, bool(a.shm))
        return 0
    if a.role == "sender":
        _sender(a.endpoint, bool(a.shm), a.tag, a.messages, a.payload)
        return 0
    doc: dict[str, Any] = {
        "zenoh": zenoh.__version__ if hasattr(zenoh, "__version__") else "",
        "args": {"rounds": a.rounds, "messages": a.messages, "payload": a.payload},
        "uptime": Path("/proc/loadavg").read_text().strip(),
        "settings": [one_setting(shm, a.rounds, a.messages, a.payload) for shm in (True, False)],
    }
    for s in doc["settings"]:
        print(
            f"shared_memory={s['shared_memory']}: router {s['router_mb_per_round']} MB a round, "
            f"worker {s['worker_mb_per_round']} MB a round (from round 1 on)"
        )
    path = Path(a.json) if a.json else REPO / "benchmarks" / "results" / "zenoh_shm_leak.json"
    path.write_text(json.dumps(doc, indent=1) + "\n")
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
