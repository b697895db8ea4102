"""Gets and puts: the ways a get fails (no worker, timeout, remote error) told apart."""

from __future__ import annotations

from typing import Any, TypeVar, overload

import zenoh

from nabrt.common.messages import ErrorCode, ErrorReply, Message, MessageError
from nabrt.common.zenoh_runtime.qos import QOS_OUTPUT, QOS_QUERY, QoS

_M = TypeVar("_M", bound=Message)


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


def _query_data(payload: bytes | Message | None, timeout_s: float) -> bytes | None:
    """The payload of a get (a message encoded), once ``timeout_s`` is checked."""
    if timeout_s <= 0:
        raise ValueError("timeout_s must be positive")
    return payload.to_wire() if isinstance(payload, Message) else payload


def get_all(
    session: zenoh.Session,
    key: str,
    payload: bytes | Message | None = None,
    timeout_s: float = 5.0,
    *,
    qos: QoS = QOS_QUERY,
) -> tuple[list[tuple[str, bytes]], list[QueryError]]:
    """Every reply to a get within ``timeout_s``: ``([(key, payload), ...], [errors])``."""
    data = _query_data(payload, timeout_s)
    replies = session.get(
        key,
        payload=data,
        timeout=timeout_s,
        target=zenoh.QueryTarget.ALL,
        consolidation=zenoh.ConsolidationMode.NONE,
        **qos.kwargs(),
    )
    ok: list[tuple[str, bytes]] = []
    errors: list[QueryError] = []
    for reply in replies:
        if reply.ok is not None:
            ok.append((str(reply.ok.key_expr), reply.ok.payload.to_bytes()))
        else:
            errors.append(_reply_error(reply.err, key))
    return ok, errors


@overload
def get_one(
    session: zenoh.Session,
    key: str,
    payload: bytes | Message | None = None,
    timeout_s: float = 5.0,
    *,
    expect: None = None,
    qos: QoS = QOS_QUERY,
) -> bytes: ...
@overload
def get_one(
    session: zenoh.Session,
    key: str,
    payload: bytes | Message | None = None,
    timeout_s: float = 5.0,
    *,
    expect: type[_M],
    qos: QoS = QOS_QUERY,
) -> _M: ...
def get_one(
    session: zenoh.Session,
    key: str,
    payload: bytes | Message | None = None,
    timeout_s: float = 5.0,
    *,
    expect: type[Message] | None = None,
    qos: QoS = QOS_QUERY,
) -> bytes | Message:
    """The first good reply to a get on ``key`` (bytes, or an ``expect`` message).

    Raises :class:`NoWorker` when nothing answers, :class:`QueryTimeout` when something
    matched but did not answer in ``timeout_s``, :class:`RemoteError` for an ErrorReply, and
    MessageError when the reply is not a valid ``expect``.
    """
    data = _query_data(payload, timeout_s)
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
