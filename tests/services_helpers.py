"""Helpers of the services/stack integration tests: a real stack of processes on loopback.

A :class:`Stack` starts the embedded router and service workers as separate processes (``python -m
services.cli serve ...``) on free loopback ports with a TOML configuration that points at a tiny
BRT cache (``tests/brt_helpers.TINY``, built once per session), and always cleans up.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any, Iterable, Sequence

import pytest

REPO = Path(__file__).resolve().parents[1]
LOG_007 = REPO / "data/taf-bw/recorded_trackfiles/k729_2022-03-16/vehicle_tracks_007.csv"
LOG_001 = REPO / "data/taf-bw/recorded_trackfiles/k729_2022-03-16/vehicle_tracks_001.csv"

STAGES_AVAILABLE = {}
for _name, _mod in (("predictor", "nabrt.services.predictor.service"), ("negotiation", "nabrt.services.negotiation.service")):
    try:
        __import__(_mod)
        STAGES_AVAILABLE[_name] = True
    except Exception:
        STAGES_AVAILABLE[_name] = False


def free_endpoint() -> str:
    from nabrt.common.zenoh_runtime import free_endpoint as fe

    return fe()


def tiny_overrides() -> dict[str, Any]:
    from brt_helpers import TINY

    return dict(TINY)


@pytest.fixture(scope="session")
def services_brt(tmp_path_factory):
    """The directory holding the tiny BRT cache the services tests use (built once)."""
    from nabrt.brt_cache.cache import ensure_cache
    from nabrt.common.config import load_config

    root = tmp_path_factory.mktemp("services_brt")
    cfg = load_config(env={}, overrides={**tiny_overrides(), "cache.dir": str(root)})
    ensure_cache(cfg, progress=False)
    return root


def write_config(path: Path, cache_dir: Path, connect: Sequence[str], listen: Sequence[str] | None = None,
                 **extra: Any) -> Path:
    """A TOML configuration for the stack's processes."""
    over = {**tiny_overrides(), "cache.dir": str(cache_dir), "zenoh.connect": list(connect),
            "zenoh.listen": list(listen or connect), "timeouts.prediction_ms": 8000,
            "timeouts.negotiation_ms": 8000, "timeouts.lookup_ms": 3000, "zenoh.retry_period_ms": 50,
            "zenoh.lease_ms": 1000, "service.n_shards": 16}
    over.update(extra)
    sections: dict[str, dict[str, Any]] = {}
    for k, v in over.items():
        s, f = k.split(".", 1)
        sections.setdefault(s, {})[f] = v
    lines = []
    for s, vals in sections.items():
        lines.append(f"[{s}]")
        for f, v in vals.items():
            lines.append(f"{f} = {json.dumps(v)}")
    path.write_text("\n".join(lines) + "\n")
    return path


def load_cfg(path: Path):
    from nabrt.common.config import load_config

    return load_config(path, env={})


class Stack:
    """Router(s) and workers as real processes; ``close()`` stops them all."""

    def __init__(self, tmp: Path, cache_dir: Path) -> None:
        self.tmp = Path(tmp)
        self.cache_dir = cache_dir
        self.procs: dict[str, subprocess.Popen] = {}
        self.logs: dict[str, Path] = {}
        self.configs: dict[str, Path] = {}

    def config(self, name: str, connect: Sequence[str], listen: Sequence[str] | None = None, **extra: Any) -> Path:
        p = write_config(self.tmp / f"{name}.toml", self.cache_dir, connect, listen, **extra)
        self.configs[name] = p
        return p

    def _spawn(self, name: str, argv: list[str]) -> subprocess.Popen:
        log = self.tmp / f"{name}.log"
        fh = open(log, "ab")
        env = dict(os.environ)
        env.pop("NABRT_CONFIG", None)
        env["PYTHONUNBUFFERED"] = "1"
        p = subprocess.Popen([sys.executable, "-m", "nabrt", "--log-level", "WARNING", *argv],
                             stdout=fh, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL, cwd=str(REPO),
                             start_new_session=True, env=env)
        fh.close()
        self.procs[name] = p
        self.logs[name] = log
        return p

    def router(self, name: str, config: Path, listen: str, connect: Iterable[str] = ()) -> subprocess.Popen:
        argv = ["serve", "router", "--config", str(config), "--listen", listen]
        for c in connect:
            argv += ["--connect", c]
        return self._spawn(name, argv)

    def worker(self, service: str, worker: str, config: Path) -> subprocess.Popen:
        return self._spawn(worker, ["serve", service, "--worker", worker, "--config", str(config)])

    def kill(self, name: str, sig: int = signal.SIGKILL) -> None:
        p = self.procs[name]
        try:
            os.killpg(p.pid, sig)
        except ProcessLookupError:
            pass
        p.wait(timeout=10)

    def log_text(self, name: str) -> str:
        try:
            return self.logs[name].read_text(errors="replace")
        except OSError:
            return ""

    def check_running(self) -> None:
        dead = {n: p.returncode for n, p in self.procs.items() if p.poll() is not None}
        assert not dead, f"processes exited: {dead}\n" + "\n".join(
            f"--- {n}\n{self.log_text(n)[-2000:]}" for n in dead)

    def close(self) -> None:
        for name, p in list(self.procs.items()):
            if p.poll() is None:
                try:
                    os.killpg(p.pid, signal.SIGTERM)
                except ProcessLookupError:
                    pass
        deadline = time.monotonic() + 8
        for p in self.procs.values():
            try:
                p.wait(timeout=max(0.1, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                try:
                    os.killpg(p.pid, signal.SIGKILL)
                except ProcessLookupError:
                    pass
                p.wait(timeout=5)


def client_session(cfg):
    import zenoh

    from nabrt.common import zenoh_runtime as zr

    return zenoh.open(zr.zenoh_config(cfg, "client", wait_s=15.0))


def wait_workers(session, expected: dict[str, set[str]], timeout_s: float = 60.0, stack: Stack | None = None) -> None:
    """Block until every named worker's liveliness token is visible."""
    from nabrt.common.zenoh_runtime import LivenessTracker

    trackers = {svc: LivenessTracker(session, svc) for svc in expected}
    try:
        deadline = time.monotonic() + timeout_s
        for svc, want in expected.items():
            left = max(0.1, deadline - time.monotonic())
            ok = trackers[svc].wait_for(lambda ws, want=want: want <= ws, left)
            if not ok:
                if stack is not None:
                    stack.check_running()
                raise AssertionError(f"workers of {svc} not alive after {timeout_s} s: "
                                     f"{sorted(trackers[svc].workers())} vs {sorted(want)}")
    finally:
        for t in trackers.values():
            t.close()


def stats_of(session, service: str, timeout_s: float = 3.0) -> dict[str, dict]:
    from nabrt.common import keys
    from nabrt.common import zenoh_runtime as zr

    ok, _ = zr.get_all(session, keys.stats_all(service), None, timeout_s)
    return {k.split("/")[3]: json.loads(p) for k, p in ok}


def replay_inprocess(session, cfg, log_path: Path, run: str, pairs: str | list = "auto", speed: float = float("inf"),
                     wait_timeout_s: float = 90.0, progress=None, **kw):
    """Run a Replayer in this process (returns its ReplayResult)."""
    from nabrt.common.logs import load_log
    from nabrt.services.replay.logic import load_pairs
    from nabrt.services.replay.service import Replayer

    log = load_log(log_path)
    pl = load_pairs(log, pairs, cfg) if isinstance(pairs, str) else pairs
    rep = Replayer(session, cfg, log, run, pl, speed=speed, progress=progress, **kw)
    return rep.run_replay(wait=True, wait_timeout_s=wait_timeout_s)
