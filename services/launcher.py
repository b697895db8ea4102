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

What ``nabrt up`` starts is described by a :class:`StackSpec` (written to ``DIR/stack.json``).
With ``--restart`` the ``nabrt up`` process does not start the stack itself: it starts ``nabrt
supervise --state-dir DIR`` detached (its own session, log ``DIR/logs/supervisor.log``), which
starts the stack (:func:`start_stack`) and runs a :class:`Supervisor`: a worker that exits is
started again after a back-off (1 s, doubling to 30 s; back to 1 s once it has run 60 s), and
``processes.json`` is rewritten with the new pid, ``"supervisor": pid`` and ``"restarts": {worker:
n}`` (``nabrt status`` reports them). ``nabrt down`` stops the supervisor first (SIGTERM: it stops
restarting and stops its processes), then whatever is still listed.

With ``--secure`` (:attr:`StackSpec.secure`) the state dir also holds a CA and one certificate
per process (``common.security.init_state``: ``router``, ``replay``, ``reader`` and every worker
id); the router listens on ``tls/`` with client certificates required and access control, and
every worker connects with its own identity's configuration (``-c DIR/zenoh/<id>.json5``).
"""

from __future__ import annotations

import json
import logging
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Collection, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, Self

if TYPE_CHECKING:
    import zenoh

    from nabrt.common.config import Config

__all__ = [
    "SERVICES",
    "Stack",
    "StackError",
    "StackSpec",
    "Supervisor",
    "default_state_dir",
    "endpoint_in_use",
    "pid_alive",
    "read_spec",
    "refused_endpoints",
    "read_state",
    "services_without_workers",
    "start_stack",
    "start_supervised_stack",
    "stop_pids",
    "stop_stack",
    "worker_env",
    "write_state",
]

#: every service ``nabrt up`` starts, in start order (the lookup first: the arbiter needs it)
SERVICES: tuple[str, ...] = ("reachability", "verdicts", "predictor", "negotiation", "arbiter")

_MARK = "nabrt"

_log = logging.getLogger("nabrt.launcher")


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
    argv: list[str] = field(default_factory=list)


class Stack:
    """Router(s) and service workers as processes, each with its own log; a context manager.

    ``global_args`` go before the subcommand (e.g. ``--log-level WARNING``), ``env`` is the
    processes' environment (default: ours; BLAS at one thread unless set, see :func:`worker_env`),
    ``cwd`` their working directory. A name started again (after it was killed) appends to its log.
    """

    def __init__(
        self,
        log_dir: Path,
        *,
        global_args: Sequence[str] = (),
        env: Mapping[str, str] | None = None,
        cwd: Path | None = None,
    ) -> None:
        self.log_dir = Path(log_dir)
        self.global_args = list(global_args)
        self.env = worker_env(env)
        self.cwd = cwd
        self._procs: dict[str, _Proc] = {}

    # -- starting ------------------------------------------------------------------------------

    def _spawn(self, name: str, service: str, argv: list[str]) -> subprocess.Popen[bytes]:
        old = self._procs.get(name)
        if old is not None and old.popen.poll() is None:
            raise StackError(
                f"{name} is still running (pid {old.popen.pid}); kill it before starting it again"
            )
        log = self.log_dir / f"{name}.log"
        log.parent.mkdir(parents=True, exist_ok=True)
        with open(log, "ab", buffering=0) as fh:
            popen = subprocess.Popen(
                [sys.executable, "-m", _MARK, *self.global_args, *argv],
                stdout=fh,
                stderr=subprocess.STDOUT,
                stdin=subprocess.DEVNULL,
                start_new_session=True,
                env=self.env,
                cwd=self.cwd,
                close_fds=True,
            )
        self._procs[name] = _Proc(name, service, popen, log, list(argv))
        return popen

    def restart(self, name: str) -> subprocess.Popen[bytes]:
        """Start ``name`` again with the arguments it was started with (it must have exited)."""
        p = self._procs[name]
        return self._spawn(name, p.service, p.argv)

    def router(
        self, listen: str, connect: Sequence[str] = (), extra_args: Sequence[str] = (), name: str = "router"
    ) -> subprocess.Popen[bytes]:
        """The embedded router listening on ``listen`` (optionally connected to other routers)."""
        argv = ["serve", "router", "--listen", listen, *extra_args]
        for c in connect:
            argv += ["--connect", c]
        return self._spawn(name, "router", argv)

    def worker(
        self, service: str, worker: str, connect: Sequence[str] = (), extra_args: Sequence[str] = ()
    ) -> subprocess.Popen[bytes]:
        """One client-mode worker ``worker`` of ``service``; it connects to ``connect`` (default: the
        configuration's ``zenoh.connect``, which ``extra_args`` may set)."""
        argv = ["serve", service, "--worker", worker, "--mode", "client", *extra_args]
        for c in connect:
            argv += ["--connect", c]
        return self._spawn(worker, service, argv)

    def start_services(
        self, endpoint: str, workers: int, extra_args: Sequence[str] = (), services: Sequence[str] = SERVICES
    ) -> dict[str, set[str]]:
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
            raise StackError(
                f"processes exited: {dead}\n"
                + "\n".join(f"--- {n} ({self._procs[n].log})\n{self.tail(n, lines)}" for n in dead)
            )

    def wait_alive(
        self,
        session: zenoh.Session,
        expected: Mapping[str, Collection[str]],
        timeout_s: float,
        *,
        optional: Collection[str] = (),
        on_up: Callable[[str, float], None] | None = None,
    ) -> list[str]:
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
                    if trackers[service].wait_for(want.issubset, max(0.0, min(0.5, left))):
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
                ends = "\n".join(
                    f"--- {p.name} (exit code {p.popen.poll()}, {p.log}) ends:\n{_tail_of(p.log, 12)}"
                    for p in mine
                )
                raise StackError(
                    f"service {service!r} did not come up ({why}): live {seen}, expected "
                    f"{sorted(want)}\n{ends}"
                )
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
        order = sorted(
            (self._procs[n] for n in (names if names is not None else list(self._procs))),
            key=lambda p: p.service == "router",
        )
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
        return {
            "router": routers[0].popen.pid if routers else None,
            "router_endpoint": router_endpoint,
            "services": services,
            "started_unix_s": time.time(),
        }


def endpoint_in_use(endpoint: str) -> str | None:
    """Why ``endpoint`` (``tcp/``, ``tls/`` or ``udp/HOST:PORT``) cannot be listened on now, or None.

    A bind test (SO_REUSEADDR, as a router's listener: a port in TIME_WAIT is free, one another
    process listens on is not). Other protocols are not checked (None)."""
    proto, sep, rest = str(endpoint).partition("/")
    if not sep or proto not in ("tcp", "tls", "udp", "quic"):
        return None
    host, _, port_s = rest.rpartition(":")
    host = host.strip("[]")
    try:
        port = int(port_s.split("#")[0])
    except ValueError:
        return f"{endpoint}: no port number"
    kind = socket.SOCK_DGRAM if proto in ("udp", "quic") else socket.SOCK_STREAM
    try:
        infos = socket.getaddrinfo(host or None, port, type=kind)
    except socket.gaierror as exc:
        return f"{endpoint}: cannot resolve {host!r} ({exc})"
    family, _, _, _, addr = infos[0]
    with socket.socket(family, kind) as sock:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            sock.bind(addr)
        except OSError as exc:
            return f"{endpoint} is in use or cannot be bound ({exc.strerror or exc})"
    return None


def refused_endpoints(endpoints: Sequence[str], timeout_s: float = 1.0) -> list[str]:
    """The ``tcp/``/``tls/`` endpoints of ``endpoints`` that refuse a TCP connection now (nothing listens):
    a quick check before a command waits seconds for zenoh's own connect timeout. An endpoint that
    cannot be checked (another protocol, no answer within ``timeout_s``) is not listed."""
    out = []
    for ep in endpoints:
        proto, sep, rest = str(ep).partition("/")
        host, _, port_s = rest.rpartition(":")
        if not sep or proto not in ("tcp", "tls"):
            continue
        try:
            port = int(port_s.split("#")[0])
        except ValueError:
            continue
        try:
            with socket.create_connection((host.strip("[]"), port), timeout=timeout_s):
                pass
        except ConnectionRefusedError:
            out.append(str(ep))
        except OSError:
            continue
    return out


def services_without_workers(
    session: zenoh.Session, services: Sequence[str] = SERVICES, wait_s: float = 1.0
) -> list[str]:
    """The services in ``services`` that show no liveliness token (no live worker) within ``wait_s``."""
    from nabrt.common.zenoh_runtime import LivenessTracker

    trackers = {s: LivenessTracker(session, s) for s in services}
    try:
        deadline = time.monotonic() + wait_s
        for tr in trackers.values():
            tr.wait_for(bool, max(0.0, deadline - time.monotonic()))
        return [s for s, tr in trackers.items() if not tr.workers()]
    finally:
        for tr in trackers.values():
            tr.close()


@dataclass
class StackSpec:
    """What ``nabrt up`` starts (``DIR/stack.json``): ``workers`` per service, the router to listen on
    (``listen``) unless ``router`` names one to join, ``extra_args`` of every process (``--config``,
    ``--cfg``), ``global_args`` before their subcommand (``--log-level``, ``--log-json``)."""

    state_dir: Path
    workers: int = 1
    router: str | None = None
    listen: str = "tcp/127.0.0.1:7447"
    extra_args: list[str] = field(default_factory=list)
    global_args: list[str] = field(default_factory=list)
    services: tuple[str, ...] = SERVICES
    secure: bool = False
    restart: bool = False

    @property
    def endpoint(self) -> str:
        """The endpoint the workers connect to (``tls/`` when secure)."""
        from nabrt.common.security import tls_endpoint

        ep = self.router or self.listen
        return tls_endpoint(ep) if self.secure else ep

    def worker_ids(self) -> dict[str, list[str]]:
        return {s: [f"{s}-{i}" for i in range(self.workers)] for s in self.services}

    def identities(self) -> list[str]:
        """Every certificate a secured stack needs (the router's only when it starts one)."""
        out = [] if self.router else ["router"]
        out += ["replay", "reader"]
        for ids in self.worker_ids().values():
            out += ids
        return out

    def to_json(self) -> dict[str, Any]:
        return {
            "state_dir": str(self.state_dir),
            "workers": self.workers,
            "router": self.router,
            "listen": self.listen,
            "extra_args": list(self.extra_args),
            "global_args": list(self.global_args),
            "services": list(self.services),
            "secure": self.secure,
            "restart": self.restart,
        }

    @classmethod
    def from_json(cls, doc: Mapping[str, Any]) -> StackSpec:
        try:
            return cls(
                state_dir=Path(doc["state_dir"]),
                workers=int(doc["workers"]),
                router=doc.get("router"),
                listen=str(doc["listen"]),
                extra_args=[str(a) for a in doc.get("extra_args", [])],
                global_args=[str(a) for a in doc.get("global_args", [])],
                services=tuple(str(x) for x in doc.get("services", SERVICES)),
                secure=bool(doc.get("secure", False)),
                restart=bool(doc.get("restart", False)),
            )
        except (KeyError, TypeError, ValueError) as exc:
            raise ValueError(f"not a stack.json written by nabrt up ({exc})") from None


def read_spec(state_dir: Path) -> StackSpec:
    path = Path(state_dir) / "stack.json"
    try:
        return StackSpec.from_json(json.loads(path.read_text()))
    except FileNotFoundError:
        raise FileNotFoundError(
            f"{path} does not exist: no stack was started with this --state-dir"
        ) from None
    except json.JSONDecodeError as exc:
        raise ValueError(f"{path}: not valid JSON ({exc})") from None


def _refuse_running(state_dir: Path) -> None:
    path = state_dir / "processes.json"
    if path.exists():
        old = read_state(state_dir)
        alive = [p for p in _all_pids(old) if _is_ours(p)]
        if alive:
            raise RuntimeError(
                f"{path} lists running processes {alive}: run `nabrt down --state-dir {state_dir}` first"
            )


def write_state(state_dir: Path, state: Mapping[str, Any]) -> None:
    """``processes.json``, atomically (a reader never sees half a file)."""
    path = Path(state_dir) / "processes.json"
    tmp = path.with_suffix(f".json.tmp{os.getpid()}")
    tmp.write_text(json.dumps(state, indent=2))
    os.replace(tmp, path)


def _launch(spec: StackSpec, env: Mapping[str, str] | None) -> Stack:
    """Start the processes of ``spec`` (a Stack; on failure those started are stopped)."""
    state_dir = Path(spec.state_dir)
    stack = Stack(state_dir / "logs", global_args=spec.global_args, env=env)
    endpoint = spec.endpoint
    try:
        if spec.secure:
            from nabrt.common.security import init_state, write_zenoh_config

            init_state(state_dir, spec.identities())
            if spec.router is None:
                path = write_zenoh_config(state_dir, "router")
                stack.router(endpoint, extra_args=[*spec.extra_args, "-c", str(path)])
            for service, ids in spec.worker_ids().items():
                for wid in ids:
                    path = write_zenoh_config(state_dir, wid)
                    stack.worker(service, wid, [endpoint], [*spec.extra_args, "-c", str(path)])
        else:
            if spec.router is None:
                stack.router(spec.listen, extra_args=spec.extra_args)
            stack.start_services(endpoint, spec.workers, spec.extra_args, spec.services)
    except BaseException:
        stack.stop()
        raise
    return stack


def _prepare_state_dir(spec: StackSpec) -> Path:
    """Create the state dir, refuse one whose stack still runs or a router port in use, and write
    stack.json; the checks every start makes before anything is spawned."""
    state_dir = Path(spec.state_dir)
    state_dir.mkdir(parents=True, exist_ok=True)
    _refuse_running(state_dir)
    if spec.router is None and (why := endpoint_in_use(spec.listen)) is not None:
        raise RuntimeError(
            f"cannot start the router: {why}; another stack or router may be running "
            f"(give another --listen, or --router to join it)"
        )
    (state_dir / "stack.json").write_text(json.dumps(spec.to_json(), indent=2))
    return state_dir


def start_stack(
    spec: StackSpec | Path,
    workers: int = 1,
    router: str | None = None,
    listen: str = "tcp/127.0.0.1:7447",
    extra_args: Sequence[str] = (),
    services: Sequence[str] = SERVICES,
    env: Mapping[str, str] | None = None,
) -> dict[str, Any]:
    """Start the router (unless ``spec.router`` is given) and every service; write stack.json and
    processes.json. ``spec`` may also be a state dir, with the rest as arguments.

    The processes outlive this call (``nabrt down`` stops them); if starting one fails, those already
    started are stopped. A listen endpoint that is in use is refused before anything starts."""
    if not isinstance(spec, StackSpec):
        spec = StackSpec(Path(spec), workers, router, listen, list(extra_args), services=tuple(services))
    state_dir = _prepare_state_dir(spec)
    stack = _launch(spec, env)
    try:
        state = stack.state(spec.endpoint)
        write_state(state_dir, state)
    except BaseException:
        stack.stop()
        raise
    return state


def start_supervised_stack(spec: StackSpec) -> dict[str, Any]:
    """Start ``nabrt supervise`` detached for ``spec`` (``nabrt up --restart``): it starts the stack and
    restarts workers that exit; returns processes.json once the supervisor wrote it."""
    state_dir = _prepare_state_dir(spec)
    (state_dir / "processes.json").unlink(missing_ok=True)
    log = state_dir / "logs" / "supervisor.log"
    log.parent.mkdir(parents=True, exist_ok=True)
    with open(log, "ab", buffering=0) as fh:
        proc = subprocess.Popen(
            [sys.executable, "-m", "nabrt", *spec.global_args, "supervise", "--state-dir", str(state_dir)],
            stdout=fh,
            stderr=subprocess.STDOUT,
            stdin=subprocess.DEVNULL,
            start_new_session=True,
            env=worker_env(),
            close_fds=True,
        )
    deadline = time.monotonic() + 120.0
    while time.monotonic() < deadline:
        if (state_dir / "processes.json").exists():
            state = read_state(state_dir)
            if state.get("supervisor") == proc.pid:
                return state
        if proc.poll() is not None:
            tail = log.read_text(errors="replace").strip().splitlines()[-1:] or ["(empty log)"]
            raise RuntimeError(f"the supervisor exited (code {proc.returncode}): {tail[0]} (log {log})")
        time.sleep(0.05)
    raise RuntimeError(f"the supervisor wrote no processes.json within 120 s (log {log})")


#: restart back-off of the supervisor: first delay, cap, and the run time after which it resets (s)
BACKOFF_S = (1.0, 30.0, 60.0)


class Supervisor:
    """Restarts the exited workers of ``stack`` with back-off and keeps ``processes.json`` current.

    :meth:`run` loops until ``stop`` is set, then stops the stack. Routers are restarted too."""

    def __init__(
        self,
        stack: Stack,
        spec: StackSpec,
        backoff_s: tuple[float, float, float] = BACKOFF_S,
        poll_s: float = 0.2,
    ) -> None:
        self.stack = stack
        self.spec = spec
        self.first_s, self.max_s, self.reset_after_s = backoff_s
        self.poll_s = poll_s
        self.restarts: dict[str, int] = {}
        self._delay: dict[str, float] = {}
        self._due: dict[str, float] = {}
        self._started_at: dict[str, float] = {n: time.monotonic() for n in stack.procs}
        self._argv: dict[str, tuple[str, list[str]]] = {}

    def write(self) -> None:
        state = self.stack.state(self.spec.endpoint)
        state["supervisor"] = os.getpid()
        state["restarts"] = dict(self.restarts)
        write_state(self.spec.state_dir, state)

    def step(self) -> list[str]:
        """One look: schedule exited processes, start those that are due; returns the names started."""
        now = time.monotonic()
        started = []
        for name, rc in self.stack.exited().items():
            if name not in self._due:
                ran = now - self._started_at.get(name, now)
                delay = (
                    self.first_s
                    if ran >= self.reset_after_s
                    else min(self.max_s, self._delay.get(name, self.first_s / 2) * 2)
                )
                self._delay[name] = delay
                self._due[name] = now + delay
                _log.warning("%s exited (code %s) after %.1f s; restarting in %.1f s", name, rc, ran, delay)
                continue
            if now >= self._due[name]:
                self.stack.restart(name)
                del self._due[name]
                self._started_at[name] = now
                self.restarts[name] = self.restarts.get(name, 0) + 1
                started.append(name)
                _log.warning("%s restarted (restart %d)", name, self.restarts[name])
        if started:
            self.write()
        return started

    def run(self, stop: threading.Event) -> None:
        self.write()
        try:
            while not stop.wait(self.poll_s):
                self.step()
        finally:
            self.stack.stop()


def read_state(state_dir: Path) -> dict[str, Any]:
    path = Path(state_dir) / "processes.json"
    try:
        data = json.loads(path.read_text())
    except FileNotFoundError:
        raise FileNotFoundError(
            f"{path} does not exist: no stack was started with this --state-dir"
        ) from None
    except json.JSONDecodeError as exc:
        raise ValueError(f"{path}: not valid JSON ({exc})") from None
    if not isinstance(data, dict) or not isinstance(data.get("services", {}), dict):
        raise ValueError(f"{path}: not a processes.json written by nabrt up")
    return data


def _all_pids(state: dict[str, Any]) -> list[int]:
    pids = [int(w["pid"]) for ws in state.get("services", {}).values() for w in ws if "pid" in w]
    if state.get("router"):
        pids.append(int(state["router"]))
    if state.get("supervisor"):
        pids.append(int(state["supervisor"]))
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
    """Stop the supervisor (if any: it stops its processes), then every process of processes.json
    still running (services, then the router); remove the file."""
    state = read_state(state_dir)
    out: dict[str, Any] = {}
    if state.get("supervisor"):
        out["supervisor"] = stop_pids([int(state["supervisor"])], timeout_s + 5.0)
        if (Path(state_dir) / "processes.json").exists():
            state = read_state(state_dir)  # the pids of workers it restarted since
    services = [int(w["pid"]) for ws in state.get("services", {}).values() for w in ws]
    out["services"] = stop_pids(services, timeout_s)
    if state.get("router"):
        out["router"] = stop_pids([int(state["router"])], timeout_s)
    (Path(state_dir) / "processes.json").unlink(missing_ok=True)
    return out
