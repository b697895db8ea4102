"""Zenoh sessions, the embedded router, QoS presets and safe query/subscribe helpers.

Everything that talks to Zenoh goes through here, so that every process gets the same
behaviour (``../shared/NOTES.md`` has the measured facts behind each choice):

- Sessions come from :class:`common.config.Config`: clients wait for the router forever
  (``connect/timeout_ms = -1``) and retry every ``zenoh.retry_period_ms``, so start order does
  not matter and a router restart heals by itself (subscribers, queryables and liveliness
  tokens come back; puts made while it was down are lost). Multicast and gossip scouting are
  off: processes meet only through the configured endpoints. The link lease is
  ``zenoh.lease_ms`` (a hung peer is noticed after about that long).
- The router is a Python session in router mode (no zenohd): :func:`run_router` blocks until
  SIGINT/SIGTERM (``nabrt router``); :class:`EmbeddedRouter` runs one inside a process (demo,
  tests).
- :func:`declare_safe_queryable` always finalises the query, validates through the handler,
  and turns every exception into an :class:`~common.messages.ErrorReply` with a code;
  :func:`get_one` tells :class:`NoWorker` (nobody answers the key) from :class:`QueryTimeout`
  and :class:`RemoteError`.
- :class:`LivenessTracker` keeps the set of live workers of a service (liveliness tokens
  ``@nabrt/alive/<service>/<worker>``) with a change callback.

Example::

    from nabrt.common.config import load_config
    from nabrt.common import keys, messages as msg, zenoh_runtime as zr

    cfg = load_config()
    with zr.open_session(cfg) as session:
        stats = zr.Stats()
        def lookup(req: zr.Request) -> msg.Message:
            request = req.message(msg.LookupRequest)     # MessageError -> BAD_REQUEST reply
            return compute(request)                      # any exception -> INTERNAL reply
        q = zr.declare_safe_queryable(session, keys.lookup("c0"), lookup, stats)
        reply = zr.get_one(session, keys.lookup("c0"), request.to_wire(), timeout_s=2.0,
                           expect=msg.LookupReply)      # NoWorker / QueryTimeout / RemoteError

Processes that open sessions must be started with the ``spawn`` (or forkserver) method.
"""

from __future__ import annotations

import contextlib
import json
import logging
import signal
import socket
import threading
import time
from dataclasses import dataclass
from typing import Any, Callable, Iterable, Iterator

import zenoh

from nabrt.common import keys
from nabrt.common.config import Config
from nabrt.common.messages import ErrorCode, ErrorReply, Message, MessageError

__all__ = [
    "QoS", "QOS_STREAM", "QOS_OUTPUT", "QOS_VERDICT", "QOS_CONTROL", "QOS_QUERY",
    "zenoh_config", "open_session", "open_interruptible", "RouterUnreachable", "wait_for_router", "run_router", "EmbeddedRouter",
    "free_endpoint", "mp_context", "Stats", "Request", "ServiceError", "declare_safe_queryable",
    "declare_safe_subscriber", "run_sample_handler", "QueryError", "NoWorker", "QueryTimeout", "RemoteError",
    "get_one", "get_all", "put", "declare_alive", "LivenessTracker",
]

log = logging.getLogger(__name__)


# --------------------------------------------------------------------------------------
# QoS presets


@dataclass(frozen=True)
class QoS:
    """A named bundle of put/get options (congestion control, priority, express)."""

    name: str
    congestion_control: zenoh.CongestionControl
    priority: zenoh.Priority
    express: bool = False

    def kwargs(self) -> dict[str, Any]:
        """Keyword arguments for ``session.put`` / ``declare_publisher`` / ``session.get``."""
        return {"congestion_control": self.congestion_control, "priority": self.priority,
                "express": self.express}


QOS_STREAM = QoS("stream", zenoh.CongestionControl.BLOCK, zenoh.Priority.DATA)
"""Log streams (frames) and RunControl markers: never dropped (BLOCK), one priority so that
markers stay ordered with the frames they close."""
QOS_CONTROL = QOS_STREAM
QOS_OUTPUT = QoS("output", zenoh.CongestionControl.BLOCK, zenoh.Priority.DATA_HIGH)
"""Stage outputs (plans, predictions, negotiation results): not dropped, ahead of raw frames."""
QOS_VERDICT = QoS("verdict", zenoh.CongestionControl.BLOCK, zenoh.Priority.DATA_HIGH)
"""Verdicts: not dropped."""
QOS_QUERY = QoS("query", zenoh.CongestionControl.BLOCK, zenoh.Priority.INTERACTIVE_HIGH)
"""Lookups and other request/reply traffic: ahead of streams so that latency stays low."""


# --------------------------------------------------------------------------------------
# Sessions and routers


def _ins(conf: zenoh.Config, key: str, value: Any) -> None:
    conf.insert_json5(key, json.dumps(value))


def zenoh_config(cfg: Config, mode: str | None = None, *, connect: Iterable[str] | None = None,
                 listen: Iterable[str] | None = None, wait_s: float | None = None) -> zenoh.Config:
    """A zenoh.Config for ``mode`` (default ``cfg.zenoh.mode``) from the nabrt configuration.

    client/peer: connect to ``cfg.zenoh.connect`` (waiting forever, retrying every
    ``retry_period_ms``), listen nowhere. router: listen on ``cfg.zenoh.listen`` and connect
    to the other routers in ``cfg.zenoh.connect`` (its own listen endpoints are skipped), in
    the background when they are not up yet.
    ``wait_s``: how long opening waits for the first connection (None: forever).
    """
    zc = cfg.zenoh
    mode = mode or zc.mode
    if mode not in ("client", "peer", "router"):
        raise ValueError(f"zenoh mode must be client, peer or router, got {mode!r}")
    listen_eps = list(listen) if listen is not None else (list(zc.listen) if mode == "router" else [])
    connect_eps = list(connect) if connect is not None else list(zc.connect)
    if mode == "router":
        connect_eps = [e for e in connect_eps if e not in listen_eps]
    conf = zenoh.Config()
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
    retry = {"period_init_ms": zc.retry_period_ms, "period_max_ms": max(zc.retry_period_ms, 2 * zc.retry_period_ms),
             "period_increase_factor": 1.5}
    _ins(conf, "connect/retry", retry)
    _ins(conf, "listen/retry", retry)
    _ins(conf, "listen/timeout_ms", 0)
    _ins(conf, "listen/exit_on_failure", True)  # a router whose port is taken fails at once
    _ins(conf, "scouting/multicast/enabled", False)
    _ins(conf, "scouting/gossip/enabled", False)
    _ins(conf, "transport/link/tx/lease", zc.lease_ms)
    return conf


@contextlib.contextmanager
def open_session(cfg: Config, mode: str | None = None, *, connect: Iterable[str] | None = None,
                 listen: Iterable[str] | None = None, wait_s: float | None = None) -> Iterator[zenoh.Session]:
    """A session for ``cfg`` (see :func:`zenoh_config`), closed on exit.

    Opening a client blocks until a router is reachable: forever by default (services: start
    order does not matter), at most ``wait_s`` seconds otherwise (command-line tools), after
    which :class:`RouterUnreachable` is raised. Once open, the session reconnects by itself.
    """
    try:
        session = zenoh.open(zenoh_config(cfg, mode, connect=connect, listen=listen, wait_s=wait_s))
    except zenoh.ZError as exc:
        where = ", ".join(connect if connect is not None else cfg.zenoh.connect)
        raise RouterUnreachable(f"cannot open a zenoh {mode or cfg.zenoh.mode} session (connect {where}): {exc}") from None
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
        except Exception as exc:  # noqa: BLE001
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


class EmbeddedRouter:
    """A router-mode session inside this process (the demo, tests): ``with EmbeddedRouter(cfg):``.

    ``listen`` defaults to ``cfg.zenoh.listen``; ``endpoints`` says where clients connect.
    """

    def __init__(self, cfg: Config, listen: Iterable[str] | None = None,
                 connect: Iterable[str] | None = None) -> None:
        self.cfg = cfg
        self.endpoints: tuple[str, ...] = tuple(listen) if listen is not None else tuple(cfg.zenoh.listen)
        self._connect = connect
        self.session: zenoh.Session | None = None

    def open(self) -> "EmbeddedRouter":
        if self.session is None:
            try:
                self.session = zenoh.open(zenoh_config(self.cfg, "router", listen=self.endpoints,
                                                       connect=self._connect))
            except zenoh.ZError as exc:
                raise RouterUnreachable(f"cannot start a router on {', '.join(self.endpoints)}: {exc}") from None
            log.info("embedded zenoh router listening on %s", ", ".join(self.endpoints))
        return self

    def close(self) -> None:
        if self.session is not None:
            with contextlib.suppress(Exception):
                self.session.close()
            self.session = None

    def __enter__(self) -> "EmbeddedRouter":
        return self.open()

    def __exit__(self, *exc: Any) -> None:
        self.close()


def run_router(cfg: Config, *, stop: threading.Event | None = None, ready: Callable[[], None] | None = None) -> int:
    """Run a router on ``cfg.zenoh.listen`` until SIGINT/SIGTERM (or ``stop`` is set); returns 0.

    Prints ``nabrt router: listening on <endpoints>`` on stdout once it listens.
    """
    stop = stop or threading.Event()
    previous = _install_stop_signals(stop)
    try:
        with EmbeddedRouter(cfg) as router:
            print(f"nabrt router: listening on {' '.join(router.endpoints)}", flush=True)
            if ready is not None:
                ready()
            while not stop.wait(0.5):
                pass
        log.info("router stopped")
        return 0
    finally:
        _restore_signals(previous)


def _install_stop_signals(stop: threading.Event) -> dict[int, Any]:
    """SIGINT/SIGTERM set ``stop`` (only possible from the main thread; elsewhere a no-op)."""
    previous: dict[int, Any] = {}
    if threading.current_thread() is not threading.main_thread():
        return previous
    for sig in (signal.SIGINT, signal.SIGTERM):
        previous[sig] = signal.signal(sig, lambda signum, frame: stop.set())
    return previous


def _restore_signals(previous: dict[int, Any]) -> None:
    for sig, handler in previous.items():
        with contextlib.suppress(Exception):
            signal.signal(sig, handler)


# --------------------------------------------------------------------------------------
# Stats


@dataclass
class _EndpointStats:
    requests: int = 0
    errors: int = 0
    processing_s: float = 0.0
    last_error: str = ""
    last_error_unix_s: float = 0.0


class Stats:
    """Thread-safe counters of a service: per endpoint requests, errors, processing time, last
    error (as in NATS micro services), plus free-form service counters."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._endpoints: dict[str, _EndpointStats] = {}
        self._counters: dict[str, float] = {}
        self.started_unix_s = time.time()

    def record(self, endpoint: str, elapsed_s: float, error: str | None = None) -> None:
        """Count one request on ``endpoint`` that took ``elapsed_s``; ``error`` if it failed."""
        with self._lock:
            ep = self._endpoints.setdefault(endpoint, _EndpointStats())
            ep.requests += 1
            ep.processing_s += elapsed_s
            if error is not None:
                ep.errors += 1
                ep.last_error = error[:500]
                ep.last_error_unix_s = time.time()

    def incr(self, name: str, n: float = 1) -> None:
        """Add ``n`` to a service-specific counter (e.g. ``frames_rejected``)."""
        with self._lock:
            self._counters[name] = self._counters.get(name, 0) + n

    def set(self, name: str, value: float) -> None:
        """Set a service-specific gauge (e.g. ``owned_shards``)."""
        with self._lock:
            self._counters[name] = value

    def get(self, name: str, default: float = 0) -> float:
        with self._lock:
            return self._counters.get(name, default)

    def snapshot(self) -> dict[str, Any]:
        """Totals, per-endpoint figures and counters as a JSON-able dict."""
        with self._lock:
            eps = {name: dict(vars(ep)) for name, ep in self._endpoints.items()}
            counters = dict(self._counters)
        last = max(eps.values(), key=lambda e: e["last_error_unix_s"], default=None)
        return {
            "uptime_s": time.time() - self.started_unix_s,
            "requests": sum(e["requests"] for e in eps.values()),
            "errors": sum(e["errors"] for e in eps.values()),
            "processing_s": sum(e["processing_s"] for e in eps.values()),
            "last_error": last["last_error"] if last else "",
            "endpoints": eps,
            "counters": counters,
        }


# --------------------------------------------------------------------------------------
# Queryables and subscribers


class ServiceError(Exception):
    """Raise from a handler to answer with a specific :class:`ErrorCode` (e.g. NOT_FOUND)."""

    def __init__(self, code: ErrorCode, message: str) -> None:
        super().__init__(message)
        self.code = ErrorCode(code)
        self.message = message


@dataclass(frozen=True)
class Request:
    """What a queryable handler receives: the query's key, parameters and payload bytes."""

    key: str
    parameters: str
    payload: bytes | None

    def message(self, cls: type[Message]) -> Any:
        """The payload decoded as ``cls``; MessageError (→ BAD_REQUEST reply) when it is not one."""
        if self.payload is None:
            raise MessageError(f"request on {self.key} carries no payload (expected {cls.__name__})")
        return cls.from_wire(self.payload)


_Reply = Message | bytes | bytearray | str | dict | None


def _encode_reply(value: _Reply) -> bytes | None:
    if value is None:
        return None
    if isinstance(value, Message):
        return value.to_wire()
    if isinstance(value, (bytes, bytearray)):
        return bytes(value)
    if isinstance(value, str):
        return value.encode("utf-8")
    if isinstance(value, dict):
        return json.dumps(value).encode("utf-8")
    raise TypeError(f"a handler must return a Message, bytes, str, dict or None, got {type(value).__name__}")


def _has_wild(key: str) -> bool:
    return "*" in key or "$" in key


def declare_safe_queryable(session: zenoh.Session, key: str, handler: Callable[[Request], _Reply],
                           stats: Stats | None = None, *, name: str | None = None,
                           complete: bool = False) -> zenoh.Queryable:
    """Declare a queryable on ``key`` that never leaves a query unanswered or unfinalised.

    ``handler(request)`` returns a Message, bytes, str, a JSON-able dict, or None (no reply:
    "not mine", e.g. a shard this worker does not own). Exceptions become an ErrorReply sent
    with ``reply_err``: :class:`~common.messages.MessageError` → BAD_REQUEST,
    :class:`ServiceError` → its code, anything else → INTERNAL. Each query is counted in
    ``stats`` under ``name`` (default: the key). Handlers run one at a time on a thread of
    their own.
    """
    endpoint = name or key
    stats = stats if stats is not None else Stats()

    def on_query(query: zenoh.Query) -> None:
        started = time.perf_counter()
        error: str | None = None
        with query:  # always finalise, whatever happens below
            try:
                qkey = str(query.key_expr)
                payload = query.payload.to_bytes() if query.payload is not None else None
                request = Request(key=qkey, parameters=str(query.parameters), payload=payload)
                data = _encode_reply(handler(request))
                if data is not None:
                    reply_key = qkey if not _has_wild(qkey) or _has_wild(key) else key
                    query.reply(reply_key, data)
            except Exception as exc:  # noqa: BLE001 - every failure becomes an error reply
                if isinstance(exc, MessageError):
                    code = ErrorCode.BAD_REQUEST
                elif isinstance(exc, ServiceError):
                    code = exc.code
                else:
                    code = ErrorCode.INTERNAL
                    log.exception("queryable %s: handler failed", key)
                error = f"{code.name}: {type(exc).__name__}: {exc}"
                try:
                    err = ErrorReply(code=code, message=f"{type(exc).__name__}: {exc}"[:4000],
                                     request=endpoint[:4000])
                    query.reply_err(err.to_wire())
                except Exception:  # noqa: BLE001 - the reply itself failed (session closing)
                    log.debug("queryable %s: could not send the error reply", key, exc_info=True)
        stats.record(endpoint, time.perf_counter() - started, error)

    return session.declare_queryable(key, on_query, complete=complete)


def declare_safe_subscriber(session: zenoh.Session, key: str, handler: Callable[[str, bytes], None],
                            stats: Stats | None = None, *, name: str | None = None) -> zenoh.Subscriber:
    """Subscribe ``handler(key, payload)`` to ``key``; exceptions are counted, logged, never fatal.

    A :class:`~common.messages.MessageError` (bad input) is counted as an error with the
    message as ``last_error`` and logged at WARNING; other exceptions at ERROR with a traceback.
    Delete samples are ignored.
    """
    endpoint = name or key
    stats = stats if stats is not None else Stats()

    def on_sample(sample: zenoh.Sample) -> None:
        if sample.kind != zenoh.SampleKind.PUT:
            return
        run_sample_handler(endpoint, handler, str(sample.key_expr), sample.payload.to_bytes(), stats)

    return session.declare_subscriber(key, on_sample)


def run_sample_handler(endpoint: str, handler: Callable[[str, bytes], None], key: str, payload: bytes,
                       stats: Stats) -> None:
    """``handler(key, payload)`` with the subscribers' error policy: a ``MessageError`` is counted as
    ``BAD_REQUEST`` and logged at WARNING, anything else as ``INTERNAL`` with a traceback; never raises."""
    started = time.perf_counter()
    error: str | None = None
    try:
        handler(key, payload)
    except MessageError as exc:
        error = f"BAD_REQUEST: {exc}"
        log.warning("subscriber %s: rejected a sample on %s: %s", endpoint, key, exc)
    except Exception as exc:  # noqa: BLE001 - one bad input never stops the others
        error = f"INTERNAL: {type(exc).__name__}: {exc}"
        log.exception("subscriber %s: handler failed", endpoint)
    stats.record(endpoint, time.perf_counter() - started, error)


# --------------------------------------------------------------------------------------
# Gets


class QueryError(RuntimeError):
    """Base of the ways a get can fail."""


class NoWorker(QueryError):
    """Nobody answered: no queryable matches the key (or no router is reachable)."""


class QueryTimeout(QueryError):
    """A queryable matched but did not answer within the timeout."""


class RemoteError(QueryError):
    """The queryable answered with an ErrorReply (``code``, ``message``)."""

    def __init__(self, code: int, message: str, request: str = "") -> None:
        super().__init__(f"remote error {int(code)}: {message}")
        self.code = code
        self.message = message
        self.request = request


def _reply_error(err: Any, key: str) -> QueryError:
    raw = err.payload.to_bytes()
    try:
        e = ErrorReply.from_wire(raw)
        return RemoteError(e.code, e.message, e.request)
    except MessageError:
        pass
    text = raw.decode("utf-8", "replace")
    if text.strip().lower() == "timeout":
        return QueryTimeout(f"get {key}: timed out")
    return RemoteError(ErrorCode.UNAVAILABLE, text[:500])


def get_all(session: zenoh.Session, key: str, payload: bytes | Message | None = None, timeout_s: float = 5.0,
            *, qos: QoS = QOS_QUERY) -> tuple[list[tuple[str, bytes]], list[QueryError]]:
    """Every reply to a get within ``timeout_s``: ``([(key, payload), ...], [errors])``."""
    if timeout_s <= 0:
        raise ValueError("timeout_s must be positive")
    data = payload.to_wire() if isinstance(payload, Message) else payload
    replies = session.get(key, payload=data, timeout=timeout_s, target=zenoh.QueryTarget.ALL,
                          consolidation=zenoh.ConsolidationMode.NONE, **qos.kwargs())
    ok: list[tuple[str, bytes]] = []
    errors: list[QueryError] = []
    for reply in replies:
        if reply.ok is not None:
            ok.append((str(reply.ok.key_expr), reply.ok.payload.to_bytes()))
        else:
            errors.append(_reply_error(reply.err, key))
    return ok, errors


def get_one(session: zenoh.Session, key: str, payload: bytes | Message | None = None, timeout_s: float = 5.0,
            *, expect: type[Message] | None = None, qos: QoS = QOS_QUERY) -> Any:
    """The first good reply to a get on ``key`` (bytes, or an ``expect`` message).

    Raises :class:`NoWorker` when nothing answers, :class:`QueryTimeout` when something
    matched but did not answer in ``timeout_s``, :class:`RemoteError` for an ErrorReply, and
    MessageError when the reply is not a valid ``expect``.
    """
    if timeout_s <= 0:
        raise ValueError("timeout_s must be positive")
    data = payload.to_wire() if isinstance(payload, Message) else payload
    replies = session.get(key, payload=data, timeout=timeout_s, **qos.kwargs())
    first_error: QueryError | None = None
    for reply in replies:
        if reply.ok is not None:
            raw = reply.ok.payload.to_bytes()
            if expect is None:
                return raw
            try:
                return expect.from_wire(raw)
            except MessageError as not_expected:
                try:  # an ErrorReply sent as a normal reply is still a remote error
                    e = ErrorReply.from_wire(raw)
                except MessageError:
                    raise not_expected from None
                raise RemoteError(e.code, e.message, e.request) from None
        err = _reply_error(reply.err, key)
        if first_error is None or isinstance(first_error, QueryTimeout):
            first_error = err
    if first_error is not None:
        raise first_error
    raise NoWorker(f"get {key}: no worker answered")


def put(session: zenoh.Session, key: str, value: bytes | Message, qos: QoS = QOS_OUTPUT) -> None:
    """Publish a message (or bytes) on ``key`` with a QoS preset."""
    data = value.to_wire() if isinstance(value, Message) else value
    session.put(key, data, **qos.kwargs())


# --------------------------------------------------------------------------------------
# Liveliness


def declare_alive(session: zenoh.Session, service: str, worker: str) -> zenoh.LivelinessToken:
    """Declare the liveliness token ``@nabrt/alive/<service>/<worker>`` (undeclare to leave)."""
    return session.liveliness().declare_token(keys.alive(service, worker))


class LivenessTracker:
    """The set of live workers of ``service``, kept current by a liveliness subscriber.

    ``on_change(workers)`` runs (on a Zenoh callback thread; keep it short) whenever the set
    changes. After a router restart the set first empties and then fills again as tokens
    come back.
    """

    def __init__(self, session: zenoh.Session, service: str,
                 on_change: Callable[[frozenset[str]], None] | None = None) -> None:
        self.service = keys.check_part(service, "service")
        self._on_change = on_change
        self._lock = threading.Condition()
        self._workers: set[str] = set()
        self._sub = session.liveliness().declare_subscriber(keys.alive_all(self.service), self._on_sample,
                                                           history=True)

    def _on_sample(self, sample: zenoh.Sample) -> None:
        worker = str(sample.key_expr).rsplit("/", 1)[-1]
        with self._lock:
            before = frozenset(self._workers)
            if sample.kind == zenoh.SampleKind.PUT:
                self._workers.add(worker)
            else:
                self._workers.discard(worker)
            after = frozenset(self._workers)
            self._lock.notify_all()
        if after != before and self._on_change is not None:
            try:
                self._on_change(after)
            except Exception:  # noqa: BLE001
                log.exception("liveness %s: on_change failed", self.service)

    def workers(self) -> frozenset[str]:
        """The workers alive now."""
        with self._lock:
            return frozenset(self._workers)

    def wait_for(self, predicate: Callable[[frozenset[str]], bool], timeout_s: float) -> bool:
        """Block until ``predicate(workers)`` holds (True) or ``timeout_s`` passes (False)."""
        deadline = time.monotonic() + timeout_s
        with self._lock:
            while not predicate(frozenset(self._workers)):
                left = deadline - time.monotonic()
                if left <= 0:
                    return False
                self._lock.wait(min(left, 0.1))
            return True

    def close(self) -> None:
        with contextlib.suppress(Exception):
            self._sub.undeclare()
