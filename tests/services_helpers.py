"""Helpers of the services/stack integration tests: a real stack of processes on loopback.

A :class:`Stack` starts the embedded router and service workers as separate processes (``python -m
nabrt serve ...``, through ``services.launcher.Stack``) on free loopback ports with a TOML
configuration that points at a tiny BRT cache (``tests/brt_helpers.TINY``, built once per session),
and always cleans up.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parents[1]
LOG_007 = REPO / "data/taf-bw/recorded_trackfiles/k729_2022-03-16/vehicle_tracks_007.csv"
LOG_001 = REPO / "data/taf-bw/recorded_trackfiles/k729_2022-03-16/vehicle_tracks_001.csv"

#: the environment of a ``nabrt`` command run by a test: the caller's, less NABRT_CONFIG (each
#: test names its own ``--config``)
CLI_ENV = {k: v for k, v in os.environ.items() if k != "NABRT_CONFIG"}


def run_nabrt(*args: str, timeout: float = 600) -> subprocess.CompletedProcess[str]:
    """``python -m nabrt ARGS`` from the repository root, output captured as text (never raises on
    a non-zero exit: the test reads ``returncode``)."""
    return subprocess.run(
        [sys.executable, "-m", "nabrt", *args],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=timeout,
        env=CLI_ENV,
    )


STAGES_AVAILABLE = {}
for _name, _mod in (
    ("predictor", "nabrt.services.predictor.service"),
    ("negotiation", "nabrt.services.negotiation.service"),
):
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


def write_config(
    path: Path, cache_dir: Path, connect: Sequence[str], listen: Sequence[str] | None = None, **extra: Any
) -> Path:
    """A TOML configuration for the stack's processes."""
    over = {
        **tiny_overrides(),
        "cache.dir": str(cache_dir),
        "zenoh.connect": list(connect),
        "zenoh.listen": list(listen or connect),
        "timeouts.prediction_ms": 8000,
        "timeouts.negotiation_ms": 8000,
        "timeouts.lookup_ms": 3000,
        "zenoh.retry_period_ms": 50,
        "zenoh.lease_ms": 1000,
        "service.n_shards": 16,
    }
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
    """Router(s) and workers as real processes (``services.launcher.Stack``), each started with its own
    TOML configuration; ``close()`` stops them all."""

    def __init__(self, tmp: Path, cache_dir: Path) -> None:
        from nabrt.services.launcher import Stack as Processes

        self.tmp = Path(tmp)
        self.cache_dir = cache_dir
        self.configs: dict[str, Path] = {}
        env = {k: v for k, v in os.environ.items() if k != "NABRT_CONFIG"}
        env["PYTHONUNBUFFERED"] = "1"
        self.processes = Processes(self.tmp, global_args=["--log-level", "WARNING"], env=env, cwd=REPO)

    @property
    def procs(self) -> dict[str, subprocess.Popen]:
        return self.processes.procs

    @property
    def logs(self) -> dict[str, Path]:
        return self.processes.logs

    def config(
        self, name: str, connect: Sequence[str], listen: Sequence[str] | None = None, **extra: Any
    ) -> Path:
        p = write_config(self.tmp / f"{name}.toml", self.cache_dir, connect, listen, **extra)
        self.configs[name] = p
        return p

    def router(self, name: str, config: Path, listen: str, connect: Iterable[str] = ()) -> subprocess.Popen:
        return self.processes.router(listen, list(connect), ["--config", str(config)], name=name)

    def worker(self, service: str, worker: str, config: Path) -> subprocess.Popen:
        return self.processes.worker(service, worker, (), ["--config", str(config)])

    def workers(self, config: Path, counts: dict[str, int]) -> dict[str, set[str]]:
        """``counts[svc]`` workers ``<svc>-0``, ``<svc>-1``, ... of each service; returns the worker
        names by service (for :func:`wait_workers`)."""
        names = {svc: {f"{svc}-{i}" for i in range(n)} for svc, n in counts.items() if n}
        for svc, n in counts.items():
            for i in range(n):
                self.worker(svc, f"{svc}-{i}", config)
        return names

    def kill(self, name: str, sig: int = signal.SIGKILL) -> None:
        self.processes.kill(name, sig)

    def log_text(self, name: str) -> str:
        return self.processes.log_text(name)

    def check_running(self) -> None:
        self.processes.check_running()

    def close(self) -> None:
        self.processes.stop()


def client_session(cfg):
    import zenoh

    from nabrt.common import zenoh_runtime as zr

    return zenoh.open(zr.zenoh_config(cfg, "client", wait_s=15.0))


def wait_workers(
    session, expected: dict[str, set[str]], timeout_s: float = 60.0, stack: Stack | None = None
) -> None:
    """Block until every named worker's liveliness token is visible (``launcher.Stack.wait_alive``: fails
    at once, with the end of its log, when every worker of a service this stack started has exited)."""
    from nabrt.services.launcher import Stack as Processes

    processes = stack.processes if stack is not None else Processes(Path("."))  # no processes: tokens only
    processes.wait_alive(session, expected, timeout_s)


def start_stack(
    st: Stack, counts: dict[str, int], timeout_s: float = 60.0, **extra: Any
) -> tuple[Path, Any, Any, str]:
    """A router and ``counts`` workers of each service on a fresh loopback endpoint, configured by
    ``main.toml`` (``extra``: its overrides), and a client session that sees them all:
    ``(config path, config, session, endpoint)``. The caller closes the session, then ``st``."""
    ep = free_endpoint()
    cfg_path = st.config("main", [ep], [ep], **extra)
    st.router("router", cfg_path, ep)
    expected = st.workers(cfg_path, counts)
    cfg = load_cfg(cfg_path)
    session = client_session(cfg)
    try:
        wait_workers(session, expected, timeout_s, st)
    except BaseException:
        session.close()
        raise
    return cfg_path, cfg, session, ep


def stats_of(session, service: str, timeout_s: float = 3.0) -> dict[str, dict]:
    from nabrt.common import keys
    from nabrt.common import zenoh_runtime as zr

    ok, _ = zr.get_all(session, keys.stats_all(service), None, timeout_s)
    return {k.split("/")[3]: json.loads(p) for k, p in ok}


def replay_inprocess(
    session,
    cfg,
    log_path: Path,
    run: str,
    pairs: str | list = "auto",
    speed: float = float("inf"),
    wait_timeout_s: float = 300.0,
    progress=None,
    **kw,
):
    """Run a Replayer in this process (returns its ReplayResult)."""
    from nabrt.common.logs import load_log
    from nabrt.services.replay.logic import load_pairs
    from nabrt.services.replay.service import Replayer

    log = load_log(log_path)
    pl = load_pairs(log, pairs, cfg) if isinstance(pairs, str) else pairs
    rep = Replayer(session, cfg, log, run, pl, speed=speed, progress=progress, **kw)
    return rep.run_replay(wait=True, wait_timeout_s=wait_timeout_s)
