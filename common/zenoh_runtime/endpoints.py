"""Queryables and subscribers that validate, finalise and answer every error with a code."""

from __future__ import annotations

import json
import logging
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, TypeVar

import zenoh

from nabrt.common.messages import ErrorCode, ErrorReply, Message, MessageError
from nabrt.common.zenoh_runtime.stats import Stats

log = logging.getLogger("nabrt.common.zenoh_runtime")


class ServiceError(Exception):
    """Raise from a handler to answer with a specific :class:`ErrorCode` (e.g. NOT_FOUND)."""

    def __init__(self, code: ErrorCode, message: str) -> None:
        super().__init__(message)
        self.code = ErrorCode(code)
        self.message = message


_M = TypeVar("_M", bound=Message)

HANDLER_FAILED = object()
"""What :func:`run_sample_handler` returns when the handler raised (counted as an error)."""


@dataclass(frozen=True)
class Request:
    """What a queryable handler receives: the query's key, parameters and payload bytes."""

    key: str
    parameters: str
    payload: bytes | None

    def message(self, cls: type[_M]) -> _M:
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


def declare_safe_queryable(
    session: zenoh.Session,
    key: str,
    handler: Callable[[Request], _Reply],
    stats: Stats | None = None,
    *,
    name: str | None = None,
    complete: bool = False,
    direct: bool = False,
) -> zenoh.Queryable:
    """Declare a queryable on ``key`` that never leaves a query unanswered or unfinalised.

    ``handler(request)`` returns a Message, bytes, str, a JSON-able dict, or None (no reply:
    "not mine", e.g. a shard this worker does not own). Exceptions become an ErrorReply sent
    with ``reply_err``: :class:`~common.messages.MessageError` → BAD_REQUEST,
    :class:`ServiceError` → its code, anything else → INTERNAL. Each query is counted in
    ``stats`` under ``name`` (default: the key). Handlers run one at a time on a thread of
    their own; with ``direct`` on Zenoh's receiving thread instead (no hand-over to a Python
    thread: a get round trip through the router fell from 1.6–2.1 to 0.8–1.1 ms p50 at load 12,
    ``bench_transport.py --hops``), only for handlers that take well under a millisecond or two:
    while one runs, that session receives nothing else.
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
            except Exception as exc:
                if isinstance(exc, MessageError):
                    code = ErrorCode.BAD_REQUEST
                elif isinstance(exc, ServiceError):
                    code = exc.code
                else:
                    code = ErrorCode.INTERNAL
                    log.exception("queryable %s: handler failed", key)
                error = f"{code.name}: {type(exc).__name__}: {exc}"
                try:
                    err = ErrorReply(
                        code=code, message=f"{type(exc).__name__}: {exc}"[:4000], request=endpoint[:4000]
                    )
                    query.reply_err(err.to_wire())
                except Exception:
                    log.debug("queryable %s: could not send the error reply", key, exc_info=True)
        stats.record(endpoint, time.perf_counter() - started, error)

    handler_arg: Any = zenoh.handlers.Callback(on_query, indirect=False) if direct else on_query
    return session.declare_queryable(key, handler_arg, complete=complete)


def declare_safe_subscriber(
    session: zenoh.Session,
    key: str,
    handler: Callable[[str, bytes], object],
    stats: Stats | None = None,
    *,
    name: str | None = None,
) -> zenoh.Subscriber:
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


def run_sample_handler(
    endpoint: str, handler: Callable[[str, bytes], object], key: str, payload: bytes, stats: Stats
) -> object:
    """``handler(key, payload)`` with the subscribers' error policy: a ``MessageError`` is counted as
    ``BAD_REQUEST`` and logged at WARNING, anything else as ``INTERNAL`` with a traceback; never raises.
    Returns what the handler returned, or :data:`HANDLER_FAILED` when it raised."""
    started = time.perf_counter()
    error: str | None = None
    result: object = HANDLER_FAILED
    try:
        result = handler(key, payload)
    except MessageError as exc:
        error = f"BAD_REQUEST: {exc}"
        log.warning("subscriber %s: rejected a sample on %s: %s", endpoint, key, exc)
    except Exception as exc:
        error = f"INTERNAL: {type(exc).__name__}: {exc}"
        log.exception("subscriber %s: handler failed", endpoint)
    stats.record(endpoint, time.perf_counter() - started, error)
    return result
