"""``nabrt up``/``replay``/``status``/``verdicts`` as a user runs them (issue 16): real processes on
loopback. Run claims, ``--timeout`` naming a dead service, durable verdicts across down/up, worker
restarts with ``--restart``, a secured stack, JSON logs, a busy port."""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
from pathlib import Path

import pytest
from wait_helpers import wait_until

from services_helpers import CLI_ENV, LOG_001, LOG_007, REPO, free_endpoint, run_nabrt, write_config

pytestmark = [pytest.mark.integration, pytest.mark.slow]


def nabrt(*args: str, timeout: float = 300) -> subprocess.CompletedProcess[str]:
    return run_nabrt(*args, timeout=timeout)


def arbiter_pid(state: Path) -> int:
    return int(json.loads((state / "processes.json").read_text())["services"]["arbiter"][0]["pid"])


def summary_of(out: subprocess.CompletedProcess[str]) -> dict:
    return json.loads(out.stdout[out.stdout.index("{") :])


@pytest.fixture
def stack_cfg(tmp_path, services_brt):
    ep = free_endpoint()
    # short stage deadlines: the replay resends unverified frames after 3 x their sum (15 s)
    return write_config(
        tmp_path / "c.toml",
        services_brt,
        [ep],
        [ep],
        **{"timeouts.prediction_ms": 1500, "timeouts.negotiation_ms": 1500, "timeouts.lookup_ms": 2000},
    )


def test_claims_timeout_status_and_verdicts_that_survive_down_up(tmp_path, stack_cfg):
    state, c = tmp_path / "state", str(stack_cfg)
    up = nabrt("--log-json", "up", "--state-dir", str(state), "--config", c)
    assert up.returncode == 0, up.stderr
    try:
        log_lines = (state / "logs" / "verdicts-0.log").read_text().splitlines()
        docs = [json.loads(ln) for ln in log_lines if ln.startswith("{")]
        assert docs and {"time", "level", "logger", "message"} <= set(docs[0]), log_lines[:5]

        first = nabrt(
            "replay",
            str(LOG_007),
            "--run",
            "r1",
            "--speed",
            "max",
            "--wait",
            "--state-dir",
            str(state),
            "--config",
            c,
        )
        assert first.returncode == 0, first.stderr[-3000:]
        steps = summary_of(first)["steps"]
        assert steps > 50 and summary_of(first)["missing"] == 0
        again = nabrt(
            "replay",
            str(LOG_007),
            "--run",
            "r1",
            "--speed",
            "max",
            "--wait",
            "--state-dir",
            str(state),
            "--config",
            c,
        )
        assert again.returncode == 1
        err = [ln for ln in again.stderr.splitlines() if ln.startswith("nabrt:")]
        assert len(err) == 1 and "'r1'" in err[0] and "--overwrite" in err[0] and "--append" in err[0], (
            again.stderr
        )
        more = nabrt(
            "replay",
            str(LOG_001),
            "--run",
            "r1",
            "--speed",
            "max",
            "--wait",
            "--append",
            "--state-dir",
            str(state),
            "--config",
            c,
        )
        assert more.returncode == 0, more.stderr[-3000:]
        both = summary_of(more)
        assert len(both["logs"]) == 2 and both["missing"] == 0 and both["steps"] > steps, both

        status = nabrt("status", "--json", "--state-dir", str(state), "--config", c)
        assert status.returncode == 0, status.stderr
        doc = json.loads(status.stdout)
        assert doc["router"]["reachable"] and doc["cache"]["complete"]
        assert doc["services"]["arbiter"]["workers"]["arbiter-0"]["alive"]
        assert doc["services"]["arbiter"]["workers"]["arbiter-0"]["owned_shards"] == 16
        assert [r["run"] for r in doc["runs"]] == ["r1"]
    finally:
        down = nabrt("down", "--state-dir", str(state))
    assert down.returncode == 0, down.stderr

    up = nabrt("up", "--state-dir", str(state), "--config", c)
    assert up.returncode == 0, up.stderr
    try:
        kept = nabrt("verdicts", "--run", "r1", "--summary", "--state-dir", str(state), "--config", c)
        assert kept.returncode == 0, kept.stderr
        assert json.loads(kept.stdout)["verified"] == both["verified"]

        # no lookup worker: every verdict arrives, degraded (lookup failed): still a failure, named
        reach = json.loads((state / "processes.json").read_text())["services"]["reachability"][0]["pid"]
        os.kill(int(reach), signal.SIGKILL)
        nolookup = nabrt(
            "replay",
            str(LOG_007),
            "--run",
            "r2",
            "--speed",
            "max",
            "--wait",
            "--timeout",
            "60",
            "--state-dir",
            str(state),
            "--config",
            c,
        )
        assert nolookup.returncode == 1, (nolookup.returncode, nolookup.stderr[-3000:])
        head = [ln for ln in nolookup.stderr.splitlines() if "FAILED" in ln]
        assert len(head) == 1 and "degraded" in head[0] and "no live worker of: reachability" in head[0], (
            nolookup.stderr[-3000:]
        )
        assert summary_of(nolookup)["missing"] == 0

        os.kill(arbiter_pid(state), signal.SIGKILL)
        dead = nabrt(
            "replay",
            str(LOG_007),
            "--run",
            "r3",
            "--speed",
            "max",
            "--wait",
            "--timeout",
            "30",
            "--state-dir",
            str(state),
            "--config",
            c,
        )
        assert dead.returncode == 1, (dead.returncode, dead.stderr[-3000:])
        head = [ln for ln in dead.stderr.splitlines() if "FAILED" in ln]
        assert len(head) == 1 and "no live worker of: reachability, arbiter" in head[0], dead.stderr[-3000:]
    finally:
        down = nabrt("down", "--state-dir", str(state))
    assert down.returncode == 0, down.stderr


def test_restart_brings_a_killed_arbiter_back_and_the_replay_completes(tmp_path, stack_cfg):
    state, c = tmp_path / "state", str(stack_cfg)
    up = nabrt("up", "--restart", "--state-dir", str(state), "--config", c)
    assert up.returncode == 0, up.stderr
    try:
        doc = json.loads((state / "processes.json").read_text())
        assert doc["supervisor"]
        replay = subprocess.Popen(
            [
                sys.executable,
                "-m",
                "nabrt",
                "replay",
                str(LOG_007),
                "--run",
                "k1",
                "--speed",
                "1",
                "--wait",
                "--timeout",
                "120",
                "--state-dir",
                str(state),
                "--config",
                c,
            ],
            cwd=REPO,
            env=CLI_ENV,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        try:
            from nabrt.common import zenoh_runtime as zr
            from nabrt.common.config import load_config
            from nabrt.services.verdicts.client import VerdictClient

            cfg = load_config(stack_cfg, env={})

            def some_verdicts() -> bool:
                with VerdictClient(cfg) as client:
                    try:
                        return client.summary("k1").get("verified", 0) > 10
                    except zr.QueryError:
                        return False

            wait_until(some_verdicts, 120, "the replay's first verdicts")  # mid-replay
            os.kill(arbiter_pid(state), signal.SIGKILL)
            out, err = replay.communicate(timeout=300)
        finally:
            if replay.poll() is None:
                replay.kill()
        assert replay.returncode == 0, err[-3000:]
        s = json.loads(out[out.index("{") :])
        assert s["missing"] == 0 and s["verified"] == s["steps"] > 50, s
        status = json.loads(nabrt("status", "--json", "--state-dir", str(state), "--config", c).stdout)
        assert status["services"]["arbiter"]["workers"]["arbiter-0"]["restarts"] >= 1, status
        assert status["services"]["arbiter"]["workers"]["arbiter-0"]["alive"]
    finally:
        down = nabrt("down", "--state-dir", str(state))
    assert down.returncode == 0, down.stderr
    assert "supervisor" in down.stdout
    from nabrt.services.launcher import pid_alive

    wait_until(lambda: not pid_alive(doc["supervisor"]), 60, "the supervisor to exit")


def test_secure_stack_replays_and_the_reader_reads(tmp_path, stack_cfg):
    state, c = tmp_path / "state", str(stack_cfg)
    up = nabrt("up", "--secure", "--state-dir", str(state), "--config", c)
    assert up.returncode == 0, up.stderr
    try:
        endpoint = json.loads((state / "processes.json").read_text())["router_endpoint"]
        assert endpoint.startswith("tls/127.0.0.1:")
        assert (state / "ca.pem").exists() and (state / "identities" / "arbiter-0.pem").exists()
        rep = nabrt(
            "replay",
            str(LOG_007),
            "--run",
            "s1",
            "--speed",
            "max",
            "--wait",
            "--timeout",
            "120",
            "--state-dir",
            str(state),
            "--config",
            c,
        )
        assert rep.returncode == 0, rep.stderr[-3000:]
        steps = summary_of(rep)["steps"]
        read = nabrt("verdicts", "--run", "s1", "--summary", "--state-dir", str(state), "--config", c)
        assert read.returncode == 0, read.stderr
        assert json.loads(read.stdout)["verified"] == steps and json.loads(read.stdout)["missing"] == 0
        # the same router without a certificate: refused, in one line
        plain = nabrt("verdicts", "--run", "s1", "--summary", "--config", c, "--connect", endpoint)
        assert plain.returncode == 1 and ".rs:" not in plain.stderr
        assert len(plain.stderr.strip().splitlines()) == 1, plain.stderr
    finally:
        down = nabrt("down", "--state-dir", str(state))
    assert down.returncode == 0, down.stderr


def test_up_refuses_a_busy_router_port(tmp_path, services_brt):
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        sock.listen()
        ep = f"tcp/127.0.0.1:{sock.getsockname()[1]}"
        cfg = write_config(tmp_path / "c.toml", services_brt, [ep], [ep])
        out = nabrt("up", "--state-dir", str(tmp_path / "state"), "--config", str(cfg), timeout=120)
    assert out.returncode == 1
    assert len(out.stderr.strip().splitlines()) == 1 and "in use" in out.stderr, out.stderr
    assert not (tmp_path / "state" / "processes.json").exists()
