"""``nabrt serve reachability``: the lookup queryable over the memory-mapped BRT cache.

Key ``@nabrt/brt/<cache-id>/lookup`` (a verbatim first chunk: no run-key wildcard reaches it). A
query's payload is a ``LookupRequest`` (states, the entry set per state); the reply is a ``LookupReply`` (values, gradients, in-grid flags, the minimising
entry) or an ``ErrorReply`` (400: malformed, wrong cache id, unknown entry, NaN, oversized batch;
500: a bug). Several workers on one machine open the same files read-only through ``mmap``, so the
kernel keeps one copy of the pages for all of them.

Routing: Zenoh does not balance several queryables on one key (every one computes every query,
NOTES.md), so each worker also declares its own key ``@nabrt/brt/<cache-id>/lookup/<worker>``
(``keys.lookup_worker``): a client picks a live worker (liveliness) and the router delivers the query
to that worker only. On the shared key, the selector parameter ``w=<worker>`` still addresses one
worker (the others finalise at once without computing); a query without ``w`` is answered by all.
``?info`` answers JSON ``{"cache_id", "entries", "worker", "max_batch"}`` without a payload.
"""

from __future__ import annotations

import json
import logging
import time
from typing import TYPE_CHECKING, Any

import numpy as np

from nabrt.common.keys import parse_params

if TYPE_CHECKING:
    from nabrt.brt_cache.lookup import BRTSet
    from nabrt.common.config import Config

__all__ = ["LookupHandler", "ReachabilityService", "serve", "parse_params"]

_log = logging.getLogger("nabrt.reachability")


class LookupHandler:
    """Validates and answers one lookup query against an open ``BRTSet`` (pure, testable)."""

    def __init__(self, brt: Any, worker: str, max_batch: int) -> None:
        self.brt = brt
        self.worker = worker
        self.max_batch = int(max_batch)
        self.cache_id = str(brt.cache_id)
        self.entries = frozenset(str(e) for e in brt.entries)

    def info(self) -> bytes:
        return json.dumps(
            {
                "cache_id": self.cache_id,
                "entries": sorted(self.entries),
                "worker": self.worker,
                "max_batch": self.max_batch,
            }
        ).encode()

    def answer(self, payload: bytes) -> bytes:
        """LookupRequest bytes → LookupReply bytes; ``ValueError``/``MessageError`` for bad requests."""
        from nabrt.common.messages import LookupReply, LookupRequest

        req = LookupRequest.from_wire(payload)
        if req.cache_id != self.cache_id:
            raise KeyError(
                f"cache {req.cache_id!r} is not served here (this worker serves {self.cache_id!r})"
            )
        n = int(req.states.shape[0])
        if n > self.max_batch:
            raise ValueError(f"batch of {n} states exceeds service.max_batch = {self.max_batch}")
        unknown = sorted({e for s in req.entry_sets for e in s if e not in self.entries})
        if unknown:
            raise ValueError(f"unknown BRT entries: {', '.join(unknown[:5])}")
        if n == 0:
            z = np.zeros(0)
            return LookupReply(
                cache_id=self.cache_id,
                values=z,
                gradients=np.zeros((0, 5)),
                in_grid=np.zeros(0, bool),
                entry_used=np.zeros(0, np.int32),
            ).to_wire()
        res = self.brt.lookup(
            np.asarray(req.states), [tuple(s) for s in req.entry_sets], np.asarray(req.set_index)
        )
        values = np.asarray(res.values, dtype=np.float32)
        grads = np.asarray(res.gradients, dtype=np.float32)
        in_grid = np.asarray(res.in_grid, dtype=bool)
        bad = ~np.isfinite(values) | ~np.isfinite(grads).all(axis=1)
        if bad.any():  # the wire carries finite numbers only: mark such rows as unusable (fail-safe)
            values = np.where(bad, np.float32(-1e9), values)
            grads = np.where(bad[:, None], np.float32(0.0), grads)
            in_grid = in_grid & ~bad
        return LookupReply(
            cache_id=self.cache_id,
            values=values,
            gradients=grads,
            in_grid=in_grid,
            entry_used=np.asarray(res.entry_used, dtype=np.int32),
        ).to_wire()


def open_brt(cfg: Config) -> BRTSet:
    """The configured BRT set (built on first use), memory-mapped."""
    from nabrt.brt_cache.cache import ensure_cache
    from nabrt.brt_cache.lookup import BRTSet

    return BRTSet.open(ensure_cache(cfg, progress=False))


class ReachabilityService:
    """Builds the ``Service`` lazily so that importing this module needs no Zenoh."""

    @staticmethod
    def create(cfg: Config, worker: str | None, brt: Any = None, session: Any = None) -> Any:
        from nabrt.common import keys
        from nabrt.common import zenoh_runtime as zr
        from nabrt.common.messages import ErrorCode, MessageError
        from nabrt.common.service import Service
        from nabrt.common.zenoh_runtime import ServiceError

        class _Svc(Service):
            def setup(self) -> None:
                self.brt = brt if brt is not None else open_brt(self.cfg)
                self.handler = LookupHandler(self.brt, self.worker, self.cfg.service.max_batch)
                self.stats.set("entries", len(self.handler.entries))
                self._warm_up()
                # answered on Zenoh's receiving thread (``direct``): a lookup takes ~0.15–0.25 ms here
                # (decode, kernel, encode; 6–150 states), less than the hand-over to a Python thread
                # (~0.8 ms of each round trip at load, bench_transport.py --hops)
                for key, name in (
                    (keys.lookup(self.handler.cache_id), "lookup"),
                    # this worker's own key: a client that picks it is routed here alone
                    (keys.lookup_worker(self.handler.cache_id, self.worker), "lookup_own"),
                ):
                    self._declared.append(
                        zr.declare_safe_queryable(
                            self.session, key, self.on_query, self.stats, name=name, direct=True
                        )
                    )
                self._inputs.update(("lookup", "lookup_own"))  # traffic.by_input: the queries per key
                _log.info(
                    "reachability %s serving %s (%d entries)",
                    self.worker,
                    keys.lookup(self.handler.cache_id),
                    len(self.handler.entries),
                )

            def _warm_up(self) -> None:
                """One tiny lookup before the worker shows up alive, so that one-off costs (the
                lookup kernel's compilation, first page faults) are not paid by a real query."""
                t0 = time.perf_counter()
                try:
                    ents = list(self.handler.entries)
                    self.brt.lookup(
                        np.zeros((2, 5), np.float32),
                        [tuple(ents[:1]), tuple(ents)],
                        np.array([0, 1], np.int64),
                    )
                except Exception:
                    _log.exception("reachability %s: warm-up lookup failed", self.worker)
                self.stats.set("warm_up_ms", (time.perf_counter() - t0) * 1000.0)

            def on_query(self, req: Any) -> bytes | None:
                # traffic (``nabrt stats``): every query this worker receives counts, like a subscriber's
                # sample: processed when answered, dropped when addressed to another worker
                stats = self.stats
                stats.incr("msgs_received")
                p = parse_params(req.parameters)
                if "info" in p:
                    stats.incr("msgs_processed")
                    return self.handler.info()
                target = p.get("w")
                if target and target != self.worker:
                    stats.incr("msgs_dropped")
                    return None  # addressed to another worker: finalise without computing
                if req.payload is None:
                    raise MessageError("lookup query without a LookupRequest payload")
                t0 = time.perf_counter()
                try:
                    out = self.handler.answer(req.payload)
                except KeyError as exc:
                    raise ServiceError(ErrorCode.NOT_FOUND, str(exc.args[0] if exc.args else exc)) from None
                except ValueError as exc:
                    if isinstance(exc, MessageError):
                        raise
                    stats.incr("bad_requests")
                    raise ServiceError(ErrorCode.BAD_REQUEST, str(exc)) from None
                stats.incr("busy_s", time.perf_counter() - t0)
                stats.incr("lookups")
                stats.incr("msgs_processed")
                return out

            def extra_stats(self) -> dict[str, Any]:
                h = getattr(self, "handler", None)
                return {"cache_id": h.cache_id if h else None}

        return _Svc(cfg, "reachability", worker, session=session)


def serve(cfg: Config, worker: str | None = None, brt: BRTSet | None = None) -> int:
    """Run one reachability worker until SIGINT/SIGTERM."""
    return ReachabilityService.create(cfg, worker, brt).run_forever()
