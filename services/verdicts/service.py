"""``nabrt serve verdicts``: the verdict store, a queryable at ``nabrt/<run>/verdicts/**``.

It listens to every run's control markers, frames (to know which pair-steps are expected) and
verdicts, and keeps them in :class:`services.verdicts.store.VerdictStore`. Queries (``<run>`` any
run id; replies are JSON unless said otherwise):

- ``nabrt/<run>/verdicts/summary`` — the per-run summary (``common/run_store.py``);
- ``nabrt/<run>/verdicts/latest/<log>/<ego>/<other>`` — the latest ``Verdict`` (wire bytes);
- ``nabrt/<run>/verdicts/history/<log>/<ego>/<other>[?since=SEQ]`` — msgpack list of ``Verdict``
  wire bytes, in arrival order;
- ``nabrt/<run>/verdicts/pairs`` — the run's pairs as ``LOG/EGO/OTHER``;
- ``nabrt/<run>/verdicts/missing[?limit=N]`` — expected pair-steps without a verdict.

An unknown run or pair is NOT_FOUND (404), a malformed key or parameter BAD_REQUEST (400). Several
store workers may run: each keeps everything (replicas), and a client takes the most complete reply.
"""

from __future__ import annotations

import json
import logging
import threading
from typing import TYPE_CHECKING, Any

from nabrt.common import keys
from nabrt.common.config import Config
from nabrt.common.identity import pair_id
from nabrt.services.verdicts.store import VerdictStore

if TYPE_CHECKING:
    from nabrt.common.messages import Frame, RunControl, Verdict
    from nabrt.common.service import Service

__all__ = ["StoreCore", "create_service", "serve"]

_log = logging.getLogger("nabrt.verdicts")


class StoreCore:
    """The store and its query answers, independent of Zenoh (thread-safe)."""

    def __init__(self, max_runs: int = 64) -> None:
        self.store = VerdictStore(max_runs=max_runs)
        self.lock = threading.Lock()

    def on_control(self, msg: RunControl) -> None:
        with self.lock:
            self.store.run(msg.run).on_control(msg.log, msg.kind, msg.pairs, msg.n_frames, msg.last_seq)

    def on_frame(self, msg: Frame) -> None:
        with self.lock:
            self.store.run(msg.run).on_frame(msg.log, msg.seq, (a.track_id for a in msg.agents))

    def on_verdict(self, msg: Verdict) -> None:
        with self.lock:
            rs = self.store.run(msg.run)
            if not rs.knows_pair(msg.log, msg.ego, msg.other):  # O(1): this was a set of every pair per verdict
                raise ValueError(f"verdict for unknown pair {pair_id(msg.log, msg.ego, msg.other)}")
            rs.on_verdict(msg)

    def answer(self, key: str, parameters: str) -> bytes:
        """The reply bytes for a store query key; KeyError (404) or ValueError (400)."""
        import msgpack

        q = keys.parse_store_query(key)
        if q is None:
            raise ValueError(f"not a verdict store key: {key!r}")
        run, what, rest = q.run, q.what, list(q.rest)
        params = keys.parse_params(parameters)
        with self.lock:
            rs = self.store.run(run, create=False)
            if rs is None:
                raise KeyError(f"run {run!r} is not known to this store")
            if what == "summary" and not rest:
                return json.dumps(rs.summary()).encode()
            if what == "pairs" and not rest:
                return json.dumps([pair_id(*p) for p in rs.pairs()]).encode()
            if what == "missing" and not rest:
                limit = _int_param(params, "limit", 10_000)
                miss = rs.missing()
                return json.dumps({"count": len(miss), "steps": [list(m) for m in miss[:limit]]}).encode()
            if what in ("latest", "history") and len(rest) == 3:
                log = rest[0]
                try:
                    ego, other = int(rest[1]), int(rest[2])
                except ValueError:
                    raise ValueError(f"pair must be LOG/EGO/OTHER with integer ids, got {'/'.join(rest)!r}") from None
                if what == "latest":
                    v = rs.latest.get((log, ego, other))
                    if v is None:
                        raise KeyError(f"no verdict for {pair_id(log, ego, other)} in run {run!r}")
                    return v.to_wire()
                since = _int_param(params, "since", -1)
                hist = [v.to_wire() for v in rs.history(log, ego, other) if v.seq > since]
                if not hist and (log, ego, other) not in rs.latest and (ego, other) not in \
                        {p for st in rs.logs.values() for p in st.pairs}:
                    raise KeyError(f"pair {pair_id(log, ego, other)} is not part of run {run!r}")
                return msgpack.packb(hist, use_bin_type=True)
        raise ValueError(f"unknown verdict store query {key!r} (summary, pairs, missing, latest/L/E/O, history/L/E/O)")


def _int_param(params: dict, name: str, default: int) -> int:
    if name not in params:
        return default
    try:
        return int(params[name])
    except ValueError:
        raise ValueError(f"parameter {name} must be an integer, got {params[name]!r}") from None


def create_service(cfg: Config, worker: str | None = None, session: Any = None) -> Service:
    """The store as a ``common.service.Service``."""
    from nabrt.common import messages
    from nabrt.common.messages import ErrorCode
    from nabrt.common.service import Service
    from nabrt.common.zenoh_runtime import ServiceError

    class _Svc(Service):
        def setup(self) -> None:
            self.core = StoreCore()
            # queued: decoding and storing run on the work thread; a store that kept Zenoh's receive
            # path busy under load lost its session (and every frame and verdict in flight)
            self.subscribe_messages(keys.all_runs("control"), messages.RunControl, self.core.on_control,
                                    name="control", queued=True)
            self.subscribe_messages(keys.all_runs("frames"), messages.Frame, self.core.on_frame,
                                    name="frames", queued=True)
            self.subscribe_messages(keys.all_runs("verdict"), messages.Verdict, self._on_verdict,
                                    name="verdicts", queued=True)
            self.queryable(keys.all_runs("verdicts"), self._on_query, name="store")

        def _on_verdict(self, msg: Verdict) -> None:
            try:
                self.core.on_verdict(msg)
            except ValueError as exc:
                self.stats.incr("verdicts_unknown_pair")
                raise messages.MessageError(str(exc)) from None

        def _on_query(self, req: Any) -> bytes | None:
            if keys.parse_store_query(req.key) is None:
                return None  # a wildcard query over several runs' stores (e.g. nabrt/*/verdicts/**)
            try:
                return self.core.answer(req.key, req.parameters)
            except KeyError as exc:
                raise ServiceError(ErrorCode.NOT_FOUND, str(exc.args[0] if exc.args else exc)) from None
            except ValueError as exc:
                raise ServiceError(ErrorCode.BAD_REQUEST, str(exc)) from None

        def extra_stats(self) -> dict[str, Any]:
            core = getattr(self, "core", None)
            return {"runs": list(core.store.runs)} if core else {}

    return _Svc(cfg, "verdicts", worker, session=session)


def serve(cfg: Config, worker: str | None = None) -> int:
    """Run one verdict store worker until SIGINT/SIGTERM."""
    return create_service(cfg, worker).run_forever()
