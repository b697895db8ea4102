"""Process management for ``nabrt up`` / ``nabrt down``: one process per worker, each with its own log.

``up`` starts the embedded router (unless an endpoint is given) and ``workers`` processes of every
service, each ``python -m services.cli serve <service> --worker <service>-<i>``, started with a
fresh interpreter (never forked from a process holding a Zenoh session: NOTES.md), in its own
process group, stdout and stderr to ``DIR/logs/<service>-<i>.log``. It writes
``DIR/processes.json``::

    {"router": pid | null, "router_endpoint": "tcp/...",
     "services": {name: [{"worker": id, "pid": pid, "log": path}]}}

``down`` sends SIGTERM to every process listed there (services first, then the router), waits, and
SIGKILLs what is left; a pid whose command line is not ours (reused pid) is left alone.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any, Sequence

__all__ = ["SERVICES", "start_stack", "stop_stack", "read_state", "spawn_worker", "spawn_router",
           "stop_pids", "default_state_dir", "worker_env"]

#: every service ``nabrt up`` starts, in start order (the lookup first: the arbiter needs it)
SERVICES: tuple[str, ...] = ("reachability", "verdicts", "predictor", "negotiation", "arbiter")

_MARK = "nabrt"


def default_state_dir(cfg: Any) -> Path:
    """``<cache root>/../stack`` (``$NABRT_HOME/stack`` or ``~/.cache/nabrt/stack``)."""
    return cfg.cache_root().parent / "stack"


def _python() -> str:
    return sys.executable


_ONE_THREAD = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")


def worker_env(env: dict[str, str] | None = None) -> dict[str, str]:
    """The environment of a service process: ``env`` (default: ours) with BLAS/OpenMP at one thread
    unless set. Every worker is one process per core's share; BLAS threads of a dozen processes on
    a few cores only contend (the negotiation stage is mostly small matrix products)."""
    out = dict(os.environ if env is None else env)
    for var in _ONE_THREAD:
        out.setdefault(var, "1")
    return out


def _spawn(argv: list[str], log_path: Path, env: dict[str, str] | None = None) -> subprocess.Popen:
    env = worker_env(env)
    log_path.parent.mkdir(parents=True, exist_ok=True)
    fh = open(log_path, "ab", buffering=0)
    try:
        return subprocess.Popen(argv, stdout=fh, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                                start_new_session=True, env=env, close_fds=True)
    finally:
        fh.close()


def spawn_router(endpoint: str, log_path: Path, extra_args: Sequence[str] = (),
                 connect: Sequence[str] = (), env: dict[str, str] | None = None) -> subprocess.Popen:
    """The embedded router listening on ``endpoint`` (optionally connected to other routers)."""
    argv = [_python(), "-m", _MARK, "serve", "router", "--listen", endpoint, *extra_args]
    for c in connect:
        argv += ["--connect", c]
    return _spawn(argv, log_path, env)


def spawn_worker(service: str, worker: str, connect: Sequence[str], log_path: Path,
                 extra_args: Sequence[str] = (), env: dict[str, str] | None = None) -> subprocess.Popen:
    """One worker process of ``service`` that connects to ``connect``."""
    argv = [_python(), "-m", _MARK, "serve", service, "--worker", worker, "--mode", "client", *extra_args]
    for c in connect:
        argv += ["--connect", c]
    return _spawn(argv, log_path, env)


def start_stack(state_dir: Path, workers: int, router: str | None, listen: str,
                extra_args: Sequence[str] = (), services: Sequence[str] = SERVICES,
                env: dict[str, str] | None = None) -> dict[str, Any]:
    """Start the router (unless ``router`` is given) and every service; write processes.json."""
    state_dir = Path(state_dir)
    state_dir.mkdir(parents=True, exist_ok=True)
    path = state_dir / "processes.json"
    if path.exists():
        old = read_state(state_dir)
        alive = [p for p in _all_pids(old) if _is_ours(p)]
        if alive:
            raise RuntimeError(f"{path} lists running processes {alive}: run `nabrt down --state-dir {state_dir}` first")
    logs = state_dir / "logs"
    state: dict[str, Any] = {"router": None, "router_endpoint": router or listen, "services": {},
                             "started_unix_s": time.time()}
    if router is None:
        proc = spawn_router(listen, logs / "router.log", extra_args, env=env)
        state["router"] = proc.pid
    endpoint = router or listen
    for service in services:
        state["services"][service] = []
        for i in range(workers):
            wid = f"{service}-{i}"
            log = logs / f"{wid}.log"
            proc = spawn_worker(service, wid, [endpoint], log, extra_args, env=env)
            state["services"][service].append({"worker": wid, "pid": proc.pid, "log": str(log)})
    tmp = path.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(state, indent=2))
    os.replace(tmp, path)
    return state


def read_state(state_dir: Path) -> dict[str, Any]:
    path = Path(state_dir) / "processes.json"
    try:
        data = json.loads(path.read_text())
    except FileNotFoundError:
        raise FileNotFoundError(f"{path} does not exist: no stack was started with this --state-dir") from None
    except json.JSONDecodeError as exc:
        raise ValueError(f"{path}: not valid JSON ({exc})") from None
    if not isinstance(data, dict) or not isinstance(data.get("services", {}), dict):
        raise ValueError(f"{path}: not a processes.json written by nabrt up")
    return data


def _all_pids(state: dict[str, Any]) -> list[int]:
    pids = [int(w["pid"]) for ws in state.get("services", {}).values() for w in ws if "pid" in w]
    if state.get("router"):
        pids.append(int(state["router"]))
    return pids


def _is_ours(pid: int) -> bool:
    """The pid runs and its command line is a nabrt process (guards against reused pids)."""
    try:
        cmd = Path(f"/proc/{pid}/cmdline").read_bytes()
    except OSError:
        try:
            os.kill(pid, 0)
        except OSError:
            return False
        return True  # no /proc: trust the pid
    return _MARK.encode() in cmd or b"nabrt" in cmd


def stop_pids(pids: Sequence[int], timeout_s: float = 10.0) -> dict[int, str]:
    """SIGTERM each (its process group), wait up to ``timeout_s``, SIGKILL what is left."""
    result: dict[int, str] = {}
    live = []
    for pid in pids:
        if not _is_ours(pid):
            result[pid] = "not running"
            continue
        try:
            os.kill(pid, signal.SIGTERM)
            live.append(pid)
        except ProcessLookupError:
            result[pid] = "not running"
    deadline = time.monotonic() + timeout_s
    while live and time.monotonic() < deadline:
        for pid in list(live):
            if not _alive(pid):
                live.remove(pid)
                result[pid] = "stopped"
        time.sleep(0.05)
    for pid in live:
        try:
            os.kill(pid, signal.SIGKILL)
            result[pid] = "killed"
        except ProcessLookupError:
            result[pid] = "stopped"
    return result


def _alive(pid: int) -> bool:
    try:
        done, _ = os.waitpid(pid, os.WNOHANG)  # our own child: reap it
        if done == pid:
            return False
    except ChildProcessError:
        pass
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
        if stat.split(")")[-1].split()[0] == "Z":
            return False
    except OSError:
        pass
    return True


def stop_stack(state_dir: Path, timeout_s: float = 10.0) -> dict[str, Any]:
    """Stop every process of processes.json (services, then the router); remove the file."""
    state = read_state(state_dir)
    services = [int(w["pid"]) for ws in state.get("services", {}).values() for w in ws]
    out = {"services": stop_pids(services, timeout_s)}
    if state.get("router"):
        out["router"] = stop_pids([int(state["router"])], timeout_s)
    (Path(state_dir) / "processes.json").unlink(missing_ok=True)
    return out
