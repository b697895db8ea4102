"""Offline replay is deterministic: ``--speed max`` gives the same verdicts with and without a CPU hog.

The stack (``nabrt up``, one worker per service) runs with stage deadlines of 30 ms, far below what a
pair-step takes beside two busy loops on this machine: under real-time pacing those deadlines would
fire and turn the steps into fail-safe verdicts ("not received within 30 ms"). At ``--speed max``
(offline pacing, ``RunControl.pacing``) the arbiter waits for every live stage instead, so the two
runs must agree verdict for verdict, monitor for monitor, and none may say a stage was late.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from services_helpers import LOG_007, free_endpoint, run_nabrt, write_config

pytestmark = [pytest.mark.integration, pytest.mark.slow]

DEADLINE_MS = 30


def nabrt(*args: str, timeout: float = 600) -> subprocess.CompletedProcess[str]:
    return run_nabrt(*args, timeout=timeout)


def verdicts_of(cfg, run: str) -> dict[tuple[str, int, int, int], tuple]:
    """Every stored verdict of ``run``: (log, ego, other, seq) → each monitor's result (no latencies)."""
    from nabrt.services.verdicts.client import VerdictClient

    out = {}
    with VerdictClient(cfg) as c:
        for p in c.pairs(run):
            for v in c.history(run, p):
                out[(v.log, v.ego, v.other, v.seq)] = tuple(
                    (m.monitor, m.value, m.breach, m.degraded, m.reason, tuple(m.entries)) for m in v.monitors
                )
    return out


def start_hogs(n: int) -> list[subprocess.Popen[bytes]]:
    return [subprocess.Popen([sys.executable, "-c", "while True: pass"]) for _ in range(n)]


def test_speed_max_gives_the_same_verdicts_beside_a_cpu_hog(tmp_path: Path, services_brt: Path) -> None:
    from nabrt.common.config import load_config

    ep = free_endpoint()
    cfg_path = write_config(
        tmp_path / "c.toml",
        services_brt,
        [ep],
        [ep],
        **{"timeouts.prediction_ms": DEADLINE_MS, "timeouts.negotiation_ms": DEADLINE_MS},
    )
    cfg = load_config(cfg_path, env={})
    state, c = tmp_path / "state", str(cfg_path)
    up = nabrt("up", "--state-dir", str(state), "--config", c)
    assert up.returncode == 0, up.stderr
    summaries = {}
    try:
        for run, hogs in (("quiet", 0), ("hogged", 2)):
            procs = start_hogs(hogs)
            try:
                out = nabrt(
                    "replay", str(LOG_007), "--run", run, "--speed", "max", "--wait",
                    "--state-dir", str(state), "--config", c,
                )  # fmt: skip
            finally:
                for p in procs:
                    p.kill()
                    p.wait()
            assert out.returncode == 0, out.stderr[-3000:]
            summaries[run] = json.loads(out.stdout[out.stdout.index("{") :])
            assert summaries[run]["missing"] == 0 and summaries[run]["steps"] > 50, summaries[run]
        quiet, hogged = verdicts_of(cfg, "quiet"), verdicts_of(cfg, "hogged")
    finally:
        down = nabrt("down", "--state-dir", str(state))
    assert down.returncode == 0, down.stderr
    # the deadlines would have fired: steps took longer than them from frame to verdict
    assert summaries["hogged"]["frame_to_verdict_ms"]["p50"] > DEADLINE_MS, summaries["hogged"]
    assert len(quiet) == summaries["quiet"]["steps"] and quiet.keys() == hogged.keys()
    late = [k for k, mons in hogged.items() if any("not received within" in m[4] for m in mons)]
    assert not late, late[:5]
    differ = [k for k in quiet if quiet[k] != hogged[k]]
    assert not differ, [(k, quiet[k], hogged[k]) for k in differ[:3]]
