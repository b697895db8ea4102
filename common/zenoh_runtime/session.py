"""Sessions from the configuration: clients that wait for their router, endpoints, spawn."""

from __future__ import annotations

import contextlib
import json
import os
import re
import socket
import threading
import time
from collections.abc import Iterable, Iterator
from typing import Any

import zenoh

from nabrt.common.config import Config, ConfigError


def _ins(conf: zenoh.Config, key: str, value: Any) -> None:
    conf.insert_json5(key, json.dumps(value))


_RUST_AT = re.compile(r"\s+at\s+\S+\.rs:\d+\.?\s*$")
_PEST_AT = re.compile(r"-->\s*(\d+):(\d+)")
_PEST_MSG = re.compile(r"^\s*=\s*(.+)$", re.M)
_JSON_MSG = re.compile(
    r'msg:\s*"(.*?)",\s*location:\s*Some\(Location\s*\{\s*line:\s*(\d+),\s*column:\s*(\d+)'
)


def _zenoh_error_line(text: str) -> str:
    """One line out of a zenoh config error (no Rust source path, no multi-line caret art)."""
    text = _RUST_AT.sub("", text.strip())
    if (at := _PEST_AT.search(text)) and (msg := _PEST_MSG.findall(text)):
        return f"line {at.group(1)}, column {at.group(2)}: {msg[-1].strip()}"
    if m := _JSON_MSG.search(text):
        return f"line {m.group(2)}, column {m.group(3)}: {m.group(1)}"
    return " ".join(text.split())


def load_zenoh_file(path: str | os.PathLike[str]) -> zenoh.Config:
    """zenoh's own configuration file (``.json5``, ``.json`` or ``.yaml``, as zenoh's tools take
    it) as a zenoh.Config; :class:`~common.config.ConfigError` naming the file, in one line, when
    it is missing or zenoh refuses it (syntax, unknown key, bad value)."""
    p = os.fspath(path)
    if not os.path.isfile(p):
        raise ConfigError(f"zenoh config file {p}: does not exist")
    try:
        return zenoh.Config.from_file(p)
    except zenoh.ZError as exc:
        raise ConfigError(f"zenoh config file {p}: {_zenoh_error_line(str(exc))}") from None


def zenoh_config(
    cfg: Config,
    mode: str | None = None,
    *,
    connect: Iterable[str] | None = None,
    listen: Iterable[str] | None = None,
    wait_s: float | None = None,
) -> zenoh.Config:
    """A zenoh.Config for ``mode`` (default ``cfg.zenoh.mode``) from the nabrt configuration.

    client/peer: connect to ``cfg.zenoh.connect`` (waiting forever, retrying every
    ``retry_period_ms``), listen nowhere. router: listen on ``cfg.zenoh.listen`` and connect
    to the other routers in ``cfg.zenoh.connect`` (its own listen endpoints are skipped), in
    the background when they are not up yet.
    ``wait_s``: how long opening waits for the first connection (None: forever).

    ``cfg.zenoh.config_file`` (``-c``), when set, is the base: every key below is inserted on top
    of it (nabrt's keys win), every other key of the file (TLS, access control, ...) stays.
    """
    zc = cfg.zenoh
    mode = mode or zc.mode
    if mode not in ("client", "peer", "router"):
        raise ValueError(f"zenoh mode must be client, peer or router, got {mode!r}")
    listen_eps = list(listen) if listen is not None else (list(zc.listen) if mode == "router" else [])
    connect_eps = list(connect) if connect is not None else list(zc.connect)
    if mode == "router":
        connect_eps = [e for e in connect_eps if e not in listen_eps]
    conf = load_zenoh_file(zc.config_file) if zc.config_file else zenoh.Config()
    _ins(conf, "mode", mode)
    _ins(conf, "connect/endpoints", connect_eps)
    _ins(conf, "listen/endpoints", listen_eps)
    # wait for the other side forever and retry often: start order does not matter, restarts heal
    if mode == "router":
        # a router must not wait for the other routers: it tries for a moment, then serves its
        # own clients and keeps connecting in the background (measured: timeout 0 never retries)
        _ins(conf, "connect/timeout_ms", 500 if wait_s is None else max(1, int(wait_s * 1000)))
    else:
        _ins(conf, "connect/timeout_ms", -1 if wait_s is None else max(1, int(wait_s * 1000)))
    _ins(conf, "connect/exit_on_failure", False)
    retry = {
        "period_init_ms": zc.retry_period_ms,
        "period_max_ms": max(zc.retry_period_ms, 2 * zc.retry_period_ms),
        "period_increase_factor": 1.5,
    }
    _ins(conf, "connect/retry", retry)
    _ins(conf, "listen/retry", retry)
    _ins(conf, "listen/timeout_ms", 0)
    _ins(conf, "listen/exit_on_failure", True)  # a router whose port is taken fails at once
    _ins(conf, "scouting/multicast/enabled", False)
    _ins(conf, "scouting/gossip/enabled", False)
    _ins(conf, "transport/link/tx/lease", zc.lease_ms)
    _ins(conf, "transport/shared_memory/enabled", bool(zc.shared_memory))
    return conf


@contextlib.contextmanager
def open_session(
    cfg: Config,
    mode: str | None = None,
    *,
    connect: Iterable[str] | None = None,
    listen: Iterable[str] | None = None,
    wait_s: float | None = None,
) -> Iterator[zenoh.Session]:
    """A session for ``cfg`` (see :func:`zenoh_config`), closed on exit.

    Opening a client blocks until a router is reachable: forever by default (services: start
    order does not matter), at most ``wait_s`` seconds otherwise (command-line tools), after
    which :class:`RouterUnreachable` is raised. Once open, the session reconnects by itself.
    """
    try:
        session = zenoh.open(zenoh_config(cfg, mode, connect=connect, listen=listen, wait_s=wait_s))
    except zenoh.ZError as exc:
        where = ", ".join(connect if connect is not None else cfg.zenoh.connect)
        raise RouterUnreachable(
            f"cannot open a zenoh {mode or cfg.zenoh.mode} session (connect {where}): {exc}"
        ) from None
    try:
        yield session
    finally:
        with contextlib.suppress(Exception):
            session.close()


def open_interruptible(cfg: Config, stop: threading.Event, mode: str | None = None) -> zenoh.Session | None:
    """Open a session (waiting for the router) unless ``stop`` is set first; then None.

    ``zenoh.open`` cannot be interrupted by signals while it waits for a router, so it runs on
    a helper thread; a session that opens after ``stop`` was set is closed at once.
    """
    conf = zenoh_config(cfg, mode)
    box: dict[str, Any] = {}
    done = threading.Event()

    def opener() -> None:
        try:
            box["session"] = zenoh.open(conf)
        except Exception as exc:
            box["error"] = exc
        done.set()
        if stop.is_set() and "session" in box:
            with contextlib.suppress(Exception):
                box["session"].close()

    threading.Thread(target=opener, name="zenoh-open", daemon=True).start()
    while not done.wait(0.1):
        if stop.is_set():
            return None
    if "error" in box:
        err = box["error"]
        if isinstance(err, zenoh.ZError):
            raise RouterUnreachable(f"cannot open a zenoh session: {err}") from None
        raise err
    if stop.is_set():
        with contextlib.suppress(Exception):
            box["session"].close()
        return None
    return box["session"]


class RouterUnreachable(ConnectionError):
    """No router answered within ``wait_s`` when opening a session (or a router could not listen)."""


def wait_for_router(session: zenoh.Session, timeout_s: float) -> bool:
    """True once ``session`` is connected to at least one router (or peer), False on timeout."""
    deadline = time.monotonic() + timeout_s
    while True:
        info = session.info
        if list(info.routers_zid()) or list(info.peers_zid()):
            return True
        if time.monotonic() >= deadline:
            return False
        time.sleep(0.02)


def mp_context() -> Any:
    """The multiprocessing context for processes that open sessions: ``spawn`` (a child forked
    from a process with an open session took 3 s to open its own; NOTES.md)."""
    import multiprocessing

    return multiprocessing.get_context("spawn")


_HANDED_OUT_PORTS: set[int] = set()


def free_endpoint(host: str = "127.0.0.1") -> str:
    """``tcp/<host>:<port>`` with a port that is free now (for tests and the in-process demo).

    A port is never handed out twice by one process: clients of an earlier, stopped router keep
    retrying their old endpoint, and a new router on that port would adopt them (a leftover worker
    then takes a share of the shards)."""
    for _ in range(1000):
        with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
            s.bind((host, 0))
            port = s.getsockname()[1]
        if port not in _HANDED_OUT_PORTS:
            _HANDED_OUT_PORTS.add(port)
            return f"tcp/{host}:{port}"
    raise RuntimeError("no fresh free port found")
