"""Zenoh sessions, the embedded router, QoS presets and safe query/subscribe helpers.

One module per concern (``qos``, ``session``, ``router``, ``stats``, ``endpoints``, ``queries``,
``liveliness``); this package re-exports their public surface.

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
  and turns every exception into an :class:`~common.messages.ErrorReply` with a code (``direct``:
  the handler runs on Zenoh's receiving thread, for fast handlers such as the BRT lookup);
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

from nabrt.common.zenoh_runtime.endpoints import (
    HANDLER_FAILED,
    Request,
    ServiceError,
    declare_safe_queryable,
    declare_safe_subscriber,
    run_sample_handler,
)
from nabrt.common.zenoh_runtime.fanout import FrameFilter, publish_frame
from nabrt.common.zenoh_runtime.liveliness import LivenessTracker, declare_alive, live_workers
from nabrt.common.zenoh_runtime.qos import (
    QOS_CONTROL,
    QOS_OUTPUT,
    QOS_QUERY,
    QOS_STREAM,
    QOS_VERDICT,
    QoS,
)
from nabrt.common.zenoh_runtime.queries import (
    NoWorker,
    QueryError,
    QueryTimeout,
    RemoteError,
    get_all,
    get_one,
    put,
)
from nabrt.common.zenoh_runtime.router import (
    EmbeddedRouter,
    run_router,
)
from nabrt.common.zenoh_runtime.session import (
    RouterUnreachable,
    free_endpoint,
    load_zenoh_file,
    mp_context,
    open_interruptible,
    open_session,
    wait_for_router,
    zenoh_config,
)
from nabrt.common.zenoh_runtime.stats import Stats, collect_traffic

__all__ = [
    "QoS",
    "QOS_STREAM",
    "QOS_OUTPUT",
    "QOS_VERDICT",
    "QOS_CONTROL",
    "QOS_QUERY",
    "zenoh_config",
    "load_zenoh_file",
    "open_session",
    "open_interruptible",
    "RouterUnreachable",
    "wait_for_router",
    "run_router",
    "EmbeddedRouter",
    "free_endpoint",
    "mp_context",
    "Stats",
    "collect_traffic",
    "Request",
    "ServiceError",
    "declare_safe_queryable",
    "declare_safe_subscriber",
    "run_sample_handler",
    "HANDLER_FAILED",
    "publish_frame",
    "FrameFilter",
    "QueryError",
    "NoWorker",
    "QueryTimeout",
    "RemoteError",
    "get_one",
    "get_all",
    "put",
    "declare_alive",
    "LivenessTracker",
    "live_workers",
]
