"""Process helpers for the Zenoh tests, and the client programs they start.

As a library (imported by tests): :class:`Proc` starts a program in its own process group,
collects its stdout lines on a thread and lets a test ``expect`` a line with a timeout;
``start_router`` starts ``nabrt router`` (``python -m nabrt router``) on an endpoint.

As a script (run by tests as a subprocess, always spawned fresh, never forked)::

    python tests/zenoh_helpers.py worker ENDPOINT NAME   # a Service: subscriber, queryable, token
    python tests/zenoh_helpers.py driver ENDPOINT        # reads commands on stdin, prints results

Driver commands (one per line): ``put TEXT``, ``get TEXT``, ``live``, ``stats NAME``,
``quit``; each answers one line starting with the command name in capitals.
"""

from __future__ import annotations

import json
import os
import queue
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Sequence
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
SERVICE = "itest"
STREAM_KEY = "nabrt-test/stream"
ECHO_KEY = "nabrt-test/echo"


class Proc:
    """A child process in its own process group with line-buffered stdout collected on a thread."""

    def __init__(
        self, argv: Sequence[str], *, stdin: bool = False, env: dict[str, str] | None = None
    ) -> None:
        full_env = dict(os.environ, PYTHONUNBUFFERED="1", **(env or {}))
        self.argv = list(argv)
        self.popen = subprocess.Popen(
            self.argv,
            cwd=REPO,
            env=full_env,
            text=True,
            bufsize=1,
            start_new_session=True,
            stdin=subprocess.PIPE if stdin else subprocess.DEVNULL,
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
        )
        self.lines: queue.Queue[str] = queue.Queue()
        self.history: list[str] = []
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    def _read(self) -> None:
        assert self.popen.stdout is not None
        for line in self.popen.stdout:
            line = line.rstrip("\n")
            self.history.append(line)
            self.lines.put(line)

    def expect(self, prefix: str, timeout_s: float) -> str:
        """The next output line starting with ``prefix`` (other lines are skipped)."""
        deadline = time.monotonic() + timeout_s
        while True:
            left = deadline - time.monotonic()
            if left <= 0:
                raise TimeoutError(
                    f"{self.argv[:4]}: no line starting with {prefix!r} within {timeout_s} s; "
                    f"output so far: {self.history[-20:]}"
                )
            try:
                line = self.lines.get(timeout=min(left, 0.2))
            except queue.Empty:
                if self.popen.poll() is not None:
                    self._reader.join(2.0)  # the last lines may still be on their way
                if self.popen.poll() is not None and self.lines.empty():
                    raise RuntimeError(
                        f"{self.argv[:4]} exited with {self.popen.returncode} before "
                        f"{prefix!r}; output: {self.history[-20:]}"
                    ) from None
                continue
            if line.startswith(prefix):
                return line

    def send(self, command: str, answer_prefix: str, timeout_s: float = 30.0) -> str:
        """Write one command line to stdin and return its answer line."""
        assert self.popen.stdin is not None
        self.popen.stdin.write(command + "\n")
        self.popen.stdin.flush()
        return self.expect(answer_prefix, timeout_s)

    def signal(self, sig: int) -> None:
        """Signal the whole process group (no-op if it is gone)."""
        try:
            os.killpg(self.popen.pid, sig)
        except ProcessLookupError:
            pass

    def wait(self, timeout_s: float) -> int:
        return self.popen.wait(timeout=timeout_s)

    def stop(self) -> None:
        """Terminate, then kill, the process group; always reaps the child."""
        if self.popen.poll() is None:
            self.signal(signal.SIGTERM)
            try:
                self.popen.wait(timeout=3)
            except subprocess.TimeoutExpired:
                self.signal(signal.SIGKILL)
                self.popen.wait(timeout=5)
        else:
            self.signal(signal.SIGKILL)  # stray grandchildren, if any
        for stream in (self.popen.stdin, self.popen.stdout):
            if stream is not None:
                try:
                    stream.close()
                except OSError:
                    pass


def start_router(endpoint: str, timeout_s: float = 120.0) -> Proc:
    """``nabrt router --listen ENDPOINT`` as a child; returns once it listens."""
    proc = Proc([sys.executable, "-m", "nabrt", "--log-level", "WARNING", "router", "--listen", endpoint])
    try:
        proc.expect("nabrt router: listening on", timeout_s)
    except BaseException:
        proc.stop()
        raise
    return proc


def script(role: str, *args: str) -> list[str]:
    return [sys.executable, str(Path(__file__).resolve()), role, *args]


# ----------------------------------------------------------------------------------------
# The programs (run as scripts)


def _cfg(endpoint: str):
    from nabrt.common.config import load_config

    return load_config(
        overrides={
            "zenoh.connect": [endpoint],
            "zenoh.listen": [endpoint],
            "zenoh.retry_period_ms": 50,
            "service.n_shards": 16,
        }
    )


def _worker(endpoint: str, name: str) -> int:
    from nabrt.common.service import Service

    class Worker(Service):
        def setup(self) -> None:
            self.subscribe(STREAM_KEY, self.on_stream, name="stream")
            self.queryable(ECHO_KEY, self.on_echo, name="echo")
            print("READY", flush=True)

        def on_stream(self, key: str, payload: bytes) -> None:
            self.stats.incr("received")
            print(f"RECV {payload.decode()}", flush=True)

        def on_echo(self, request) -> bytes:
            text = (request.payload or b"").decode()
            if text == "fail":
                raise RuntimeError("asked to fail")
            return f"{self.worker}:{text[::-1]}".encode()

    worker = Worker(_cfg(endpoint), SERVICE, name)
    code = worker.run_forever()
    print("STOPPED", flush=True)
    return code


def _driver(endpoint: str) -> int:
    from nabrt.common import keys
    from nabrt.common import zenoh_runtime as zr

    cfg = _cfg(endpoint)
    with zr.open_session(cfg) as session:
        tracker = zr.LivenessTracker(session, SERVICE)
        print("READY", flush=True)
        for line in sys.stdin:
            cmd, _, arg = line.strip().partition(" ")
            try:
                if cmd == "put":
                    zr.put(session, STREAM_KEY, arg.encode(), zr.QOS_STREAM)
                    print("PUT ok", flush=True)
                elif cmd == "get":
                    try:
                        reply = zr.get_one(session, ECHO_KEY, arg.encode(), 1.0)
                        print(f"GET {reply.decode()}", flush=True)
                    except zr.RemoteError as exc:
                        print(f"GET RemoteError {int(exc.code)}", flush=True)
                    except zr.QueryError as exc:
                        print(f"GET {type(exc).__name__}", flush=True)
                elif cmd == "live":
                    print("LIVE " + ",".join(sorted(tracker.workers())), flush=True)
                elif cmd == "stats":
                    try:
                        doc = json.loads(zr.get_one(session, keys.stats(SERVICE, arg), None, 1.0))
                        print("STATS " + json.dumps(doc), flush=True)
                    except zr.QueryError as exc:
                        print(f"STATS {type(exc).__name__}", flush=True)
                elif cmd == "quit":
                    print("QUIT", flush=True)
                    break
                else:
                    print(f"ERROR unknown command {cmd!r}", flush=True)
            except Exception as exc:
                print(f"ERROR {type(exc).__name__}: {exc}", flush=True)
        tracker.close()
    return 0


if __name__ == "__main__":
    sys.path.insert(0, str(REPO))
    role = sys.argv[1]
    if role == "worker":
        sys.exit(_worker(sys.argv[2], sys.argv[3]))
    if role == "driver":
        sys.exit(_driver(sys.argv[2]))
    sys.exit(f"unknown role {role!r}")
