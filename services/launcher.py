"""The stack's processes: one manager for ``nabrt up``/``down``, ``nabrt demo``/``eval --mode
services`` and the tests.

A :class:`Stack` starts the embedded router and service workers, each ``python -m nabrt serve
<service> --worker <id>`` in a fresh interpreter (never forked from a process holding a Zenoh
session: NOTES.md), in its own process group, stdout and stderr to ``<log dir>/<name>.log``. It
waits until the workers' liveliness tokens are visible (:meth:`Stack.wait_alive`), says which
process exited with the end of its log when one did not come up, and stops every process it
started (SIGTERM to the process group, then SIGKILL) when its ``with`` block ends.

``nabrt up`` (:func:`start_stack`) starts a stack that outlives it and writes
``DIR/processes.json``::

    {"router": pid | null, "router_endpoint": "tcp/...",
     "services": {name: [{"worker": id, "pid": pid, "log": path}]}}

``nabrt down`` (:func:`stop_stack`) sends SIGTERM to every process listed there (services first,
then the router), waits, and SIGKILLs what is left; a pid whose command line is not ours (reused
pid) is left alone.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from collections.abc import Callable, Collection, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, Self

if TYPE_CHECKING:
    import zenoh

    from nabrt.common.config import Config

__all__ = ["SERVICES", "Stack", "StackError", "default_state_dir", "pid_alive", "read_state", "start_stack",
           "stop_pids", "stop_stack", "worker_env"]

#: every service ``nabrt up`` starts, in start order (the lookup first: the arbiter needs it)
SERVICES: tuple[str, ...] = ("reachability", "verdicts", "predictor", "negotiation", "arbiter")

_MARK = "nabrt"


class StackError(RuntimeError):
    """A process of the stack did not come up or exited, or a replay through it did not complete."""


def default_state_dir(cfg: Config) -> Path:
    """``<cache root>/../stack`` (``$NABRT_HOME/stack`` or ``~/.cache/nabrt/stack``)."""
    return cfg.cache_root().parent / "stack"


_ONE_THREAD = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")


def worker_env(env: Mapping[str, str] | None = None) -> dict[str, str]:
    """The environment of a service process: ``env`` (default: ours) with BLAS/OpenMP at one thread
    unless set. Every worker is one process per core's share; BLAS threads of a dozen processes on
    a few cores only contend (the negotiation stage is mostly small matrix products)."""
    out = dict(os.environ if env is None else env)
    for var in _ONE_THREAD:
        out.setdefault(var, "1")
    return out


def pid_alive(pid: int) -> bool:
    """Whether process ``pid`` runs. A zombie does not; an exited child of ours is reaped on the way.

    For pids read back from ``processes.json``; a :class:`Stack` asks its own ``Popen`` objects."""
    pid = int(pid)
    try:
        done, _ = os.waitpid(pid, os.WNOHANG)
        if done == pid:
            return False
    except ChildProcessError:  # not our child
        pass
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # runs, as another user
        return True
    try:
        if Path(f"/proc/{pid}/stat").read_text().split(")")[-1].split()[0] == "Z":
            return False
    except (OSError, IndexError):
        pass
    return True


def _tail_of(path: Path, n: int) -> str:
    try:
        return "\n".join(path.read_text(errors="replace").splitlines()[-n:])
    except OSError:
        return "(no log)"


def _signal_group(pid: int, sig: int) -> None:
    """``sig`` to the process group of ``pid`` (it leads its own session), or to ``pid`` alone."""
    try:
        if os.getpgid(pid) == pid:
            os.killpg(pid, sig)
            return
    except ProcessLookupError:
        return
    except PermissionError:
        pass
    try:
        os.kill(pid, sig)
    except ProcessLookupError:
        pass


@dataclass
class _Proc:
    name: str
    service: str  # "router" for a router
    popen: subprocess.Popen[bytes]
    log: Path


class Stack:
    """Router(s) and service workers as processes, each with its own log; a context manager.

    ``global_args`` go before the subcommand (e.g. ``--log-level WARNING``), ``env`` is the
    processes' environment (default: ours; BLAS at one thread unless set, see :func:`worker_env`),
    ``cwd`` their working directory. A name started again (after it was killed) appends to its log.
    """

    def __init__(self, log_dir: Path, *, global_args: Sequence[str] = (),
                 env: Mapping[str, str] | None = None, cwd: Path | None = None) -> None:
        self.log_dir = Path(log_dir)
        self.global_args = list(global_args)
        self.env = worker_env(env)
        self.cwd = cwd
        self._procs: dict[str, _Proc] = {}

    # -- starting ------------------------------------------------------------------------------

    def _spawn(self, name: str, service: str, argv: list[str]) -> subprocess.Popen[bytes]:
        old = self._procs.get(name)
        if old is not None and old.popen.poll() is None:
            raise StackError(f"{name} is still running (pid {old.popen.pid}); kill it before starting it "
                             "again")
        log = self.log_dir / f"{name}.log"
        log.parent.mkdir(parents=True, exist_ok=True)
        with open(log, "ab", buffering=0) as fh:
            popen = subprocess.Popen([sys.executable, "-m", _MARK, *self.global_args, *argv],
                                     stdout=fh, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                                     start_new_session=True, env=self.env, cwd=self.cwd, close_fds=True)
        self._procs[name] = _Proc(name, service, popen, log)
        return popen

    def router(self, listen: str, connect: Sequence[str] = (), extra_args: Sequence[str] = (),
               name: str = "router") -> subprocess.Popen[bytes]:
        """The embedded router listening on ``listen`` (optionally connected to other routers)."""
        argv = ["serve", "router", "--listen", listen, *extra_args]
        for c in connect:
            argv += ["--connect", c]
        return self._spawn(name, "router", argv)

    def worker(self, service: str, worker: str, connect: Sequence[str] = (),
               extra_args: Sequence[str] = ()) -> subprocess.Popen[bytes]:
        """One client-mode worker ``worker`` of ``service``; it connects to ``connect`` (default: the
        configuration's ``zenoh.connect``, which ``extra_args`` may set)."""
        argv = ["serve", service, "--worker", worker, "--mode", "client", *extra_args]
        for c in connect:
            argv += ["--connect", c]
        return self._spawn(worker, service, argv)

    def start_services(self, endpoint: str, workers: int, extra_args: Sequence[str] = (),
                       services: Sequence[str] = SERVICES) -> dict[str, set[str]]:
        """``workers`` workers ``<service>-<i>`` of every service, connected to ``endpoint``; returns the
        worker ids per service (what :meth:`wait_alive` expects)."""
        out: dict[str, set[str]] = {}
        for service in services:
            out[service] = set()
            for i in range(workers):
                wid = f"{service}-{i}"
                self.worker(service, wid, [endpoint], extra_args)
                out[service].add(wid)
        return out

    # -- looking ----------------------------------------------------------------------------------

    @property
    def procs(self) -> dict[str, subprocess.Popen[bytes]]:
        """Every process started, by name (the latest of a name started again)."""
        return {n: p.popen for n, p in self._procs.items()}

    @property
    def logs(self) -> dict[str, Path]:
        return {n: p.log for n, p in self._procs.items()}

    def workers_of(self, service: str) -> list[str]:
        return [n for n, p in self._procs.items() if p.service == service]

    def running(self, name: str) -> bool:
        return self._procs[name].popen.poll() is None

    def exited(self) -> dict[str, int]:
        """The processes that have exited, with their exit codes."""
        return {n: rc for n, p in self._procs.items() if (rc := p.popen.poll()) is not None}

    def log_text(self, name: str) -> str:
        try:
            return self._procs[name].log.read_text(errors="replace")
        except OSError:
            return ""

    def tail(self, name: str, n: int = 8) -> str:
        """The last ``n`` lines of ``name``'s log."""
        return _tail_of(self._procs[name].log, n)

    def check_running(self, lines: int = 40) -> None:
        """Raise :class:`StackError` (with the end of their logs) if any process has exited."""
        dead = self.exited()
        if dead:
            raise StackError(f"processes exited: {dead}\n" + "\n".join(
                f"--- {n} ({self._procs[n].log})\n{self.tail(n, lines)}" for n in dead))

    def wait_alive(self, session: zenoh.Session, expected: Mapping[str, Collection[str]], timeout_s: float,
                   *, optional: Collection[str] = (),
                   on_up: Callable[[str, float], None] | None = None) -> list[str]:
        """Block until every worker id in ``expected[service]`` shows its liveliness token.

        One deadline ``timeout_s`` for all; a service whose workers (those this stack started) have all
        exited stops being waited for at once. A service in ``optional`` that does not come up is
        returned; any other raises :class:`StackError` with the end of its workers' logs. ``on_up(service,
        seconds)`` is called as each service comes up."""
        from nabrt.common.zenoh_runtime import LivenessTracker

        t0 = time.monotonic()
        deadline = t0 + timeout_s
        trackers = {s: LivenessTracker(session, s) for s in expected}
        missing: list[str] = []
        try:
            for service, names in expected.items():
                want = frozenset(names)
                mine = [p for p in self._procs.values() if p.service == service and p.name in want]
                up = all_exited = False
                while True:
                    left = deadline - time.monotonic()
                    if trackers[service].wait_for(lambda ws, want=want: want <= ws, max(0.0, min(0.5, left))):
                        up = True
                        break
                    all_exited = bool(mine) and all(p.popen.poll() is not None for p in mine)
                    if all_exited or left <= 0:
                        break
                if up:
                    if on_up is not None:
                        on_up(service, time.monotonic() - t0)
                    continue
                if service in optional:
                    missing.append(service)
                    continue
                why = "every worker exited" if all_exited else f"not within {timeout_s:.0f} s"
                seen = sorted(trackers[service].workers())
                ends = "\n".join(f"--- {p.name} (exit code {p.popen.poll()}, {p.log}) ends:\n"
                                  f"{_tail_of(p.log, 12)}" for p in mine)
                raise StackError(f"service {service!r} did not come up ({why}): live {seen}, expected "
                                 f"{sorted(want)}\n{ends}")
        finally:
            for tr in trackers.values():
                tr.close()
        return missing

    # -- stopping ---------------------------------------------------------------------------------

    def kill(self, name: str, sig: int = signal.SIGKILL, timeout_s: float = 10.0) -> int:
        """Signal ``name``'s process group and wait for it to exit; returns its exit code."""
        p = self._procs[name].popen
        _signal_group(p.pid, sig)
        return p.wait(timeout=timeout_s)

    def stop(self, timeout_s: float = 8.0, names: Sequence[str] | None = None) -> dict[str, str]:
        """SIGTERM every process (workers before routers), wait up to ``timeout_s`` for all, SIGKILL what
        is left. Returns ``{name: "stopped" | "killed" | "not running"}``."""
        order = sorted((self._procs[n] for n in (names if names is not None else list(self._procs))),
                       key=lambda p: p.service == "router")
        result: dict[str, str] = {}
        live = []
        for p in order:
            if p.popen.poll() is not None:
                result[p.name] = "not running"
                _signal_group(p.popen.pid, signal.SIGKILL)  # stray children of the group, if any
                continue
            _signal_group(p.popen.pid, signal.SIGTERM)
            live.append(p)
        deadline = time.monotonic() + timeout_s
        for p in live:
            try:
                p.popen.wait(timeout=max(0.05, deadline - time.monotonic()))
                result[p.name] = "stopped"
            except subprocess.TimeoutExpired:
                _signal_group(p.popen.pid, signal.SIGKILL)
                p.popen.wait(timeout=10)
                result[p.name] = "killed"
        return result

    close = stop

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def state(self, router_endpoint: str) -> dict[str, Any]:
        """The ``processes.json`` document of this stack."""
        routers = [p for p in self._procs.values() if p.service == "router"]
        services: dict[str, list[dict[str, Any]]] = {}
        for p in self._procs.values():
            if p.service != "router":
                entry = {"worker": p.name, "pid": p.popen.pid, "log": str(p.log)}
                services.setdefault(p.service, []).append(entry)
        return {"router": routers[0].popen.pid if routers else None, "router_endpoint": router_endpoint,
                "services": services, "started_unix_s": time.time()}


def start_stack(state_dir: Path, workers: int, router: str | None, listen: str,
                extra_args: Sequence[str] = (), services: Sequence[str] = SERVICES,
                env: Mapping[str, str] | None = None) -> dict[str, Any]:
    """Start the router (unless ``router`` is given) and every service; write processes.json.

    The processes outlive this call (``nabrt down`` stops them); if starting one fails, those already
    started are stopped."""
    state_dir = Path(state_dir)
    state_dir.mkdir(parents=True, exist_ok=True)
    path = state_dir / "processes.json"
    if path.exists():
        old = read_state(state_dir)
        alive = [p for p in _all_pids(old) if _is_ours(p)]
        if alive:
            raise RuntimeError(f"{path} lists running processes {alive}: run `nabrt down --state-dir "
                               f"{state_dir}` first")
    stack = Stack(state_dir / "logs", env=env)
    endpoint = router or listen
    try:
        if router is None:
            stack.router(listen, extra_args=extra_args)
        stack.start_services(endpoint, workers, extra_args, services)
        state = stack.state(endpoint)
        tmp = path.with_suffix(".json.tmp")
        tmp.write_text(json.dumps(state, indent=2))
        os.replace(tmp, path)
    except BaseException:
        stack.stop()
        raise
    return state


def read_state(state_dir: Path) -> dict[str, Any]:
    path = Path(state_dir) / "processes.json"
    try:
        data = json.loads(path.read_text())
    except FileNotFoundError:
        raise FileNotFoundError(f"{path} does not exist: no stack was started with this --state-dir") \
            from None
    except json.JSONDecodeError as exc:
        raise ValueError(f"{path}: not valid JSON ({exc})") from None
    if not isinstance(data, dict) or not isinstance(data.get("services", {}), dict):
        raise ValueError(f"{path}: not a processes.json written by nabrt up")  # noqa: TRY004 (bad file content)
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
        return pid_alive(pid)  # no /proc: trust the pid
    return _MARK.encode() in cmd


def stop_pids(pids: Sequence[int], timeout_s: float = 10.0) -> dict[int, str]:
    """SIGTERM each (its process group), wait up to ``timeout_s``, SIGKILL what is left."""
    result: dict[int, str] = {}
    live = []
    for pid in pids:
        if not _is_ours(pid) or not pid_alive(pid):
            result[pid] = "not running"
            continue
        _signal_group(pid, signal.SIGTERM)
        live.append(pid)
    deadline = time.monotonic() + timeout_s
    while live and time.monotonic() < deadline:
        for pid in list(live):
            if not pid_alive(pid):
                live.remove(pid)
                result[pid] = "stopped"
        time.sleep(0.05)
    for pid in live:
        if pid_alive(pid):
            _signal_group(pid, signal.SIGKILL)
            result[pid] = "killed"
        else:
            result[pid] = "stopped"
    return result


def stop_stack(state_dir: Path, timeout_s: float = 10.0) -> dict[str, Any]:
    """Stop every process of processes.json (services, then the router); remove the file."""
    state = read_state(state_dir)
    services = [int(w["pid"]) for ws in state.get("services", {}).values() for w in ws]
    out: dict[str, Any] = {"services": stop_pids(services, timeout_s)}
    if state.get("router"):
        out["router"] = stop_pids([int(state["router"])], timeout_s)
    (Path(state_dir) / "processes.json").unlink(missing_ok=True)
    return out
