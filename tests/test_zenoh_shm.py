"""Zenoh's shared-memory transport stays off (``zenoh.shared_memory``): with it, each session that sent
payloads over 3 KB and closed left its 16 MiB pool mapped in the router and in every receiver (the
soak's 19.5 MB per ``nabrt replay``, issue 15; benchmarks/zenoh_shm_leak.py reproduces it with Zenoh
alone)."""

from __future__ import annotations

import json
import os
import time
from pathlib import Path

import zenoh

from nabrt.common.config import load_config
from nabrt.common.zenoh_runtime import free_endpoint, zenoh_config

from zenoh_helpers import start_router


def _rss_mb(pid: int) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024.0
    raise AssertionError(f"no VmRSS for pid {pid}")


def test_shared_memory_is_off_unless_asked_for() -> None:
    on = zenoh_config(load_config(env={}, overrides={"zenoh.shared_memory": True}), "client")
    for mode in ("client", "peer", "router"):
        conf = zenoh_config(load_config(env={}), mode)
        assert json.loads(conf.get_json("transport/shared_memory/enabled")) is False, mode
    assert json.loads(on.get_json("transport/shared_memory/enabled")) is True


def test_closed_sessions_with_large_payloads_leave_the_router_flat() -> None:
    """Four short-lived senders (a replay each) publish 300 payloads of 60 KB to a long-lived
    subscriber through ``nabrt router``, each closing before the next: the router's RSS from the
    first to the last round grows by well under one pool (with shared memory on: ~19 MB a round)."""
    endpoint = free_endpoint()
    cfg = load_config(env={}, overrides={"zenoh.connect": [endpoint], "zenoh.listen": [endpoint]})
    router = start_router(endpoint)
    try:
        received = [0]
        with zenoh.open(zenoh_config(cfg, "client", wait_s=15.0)) as worker:
            sub = worker.declare_subscriber(
                "shm-test/**", lambda _s: received.__setitem__(0, received[0] + 1)
            )
            payload = os.urandom(60_000)
            rss = []
            for r in range(4):
                with zenoh.open(zenoh_config(cfg, "client", wait_s=15.0)) as sender:
                    time.sleep(0.2)  # the worker's subscriber reaches the sender's write filter
                    for i in range(300):
                        sender.put(
                            f"shm-test/r{r}/{i}", payload, congestion_control=zenoh.CongestionControl.BLOCK
                        )
                    deadline = time.monotonic() + 30.0
                    while received[0] < 300 * (r + 1) and time.monotonic() < deadline:
                        time.sleep(0.02)
                assert received[0] == 300 * (r + 1), (r, received[0])
                time.sleep(0.3)
                rss.append(_rss_mb(router.popen.pid))
            sub.undeclare()
        assert rss[-1] - rss[0] < 10.0, rss
    finally:
        router.stop()
