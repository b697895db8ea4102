"""A small Python client of the verdict store: the queries ``nabrt verdicts`` makes, from any process.

Example::

    from nabrt.common.config import load_config
    from nabrt.services.verdicts.client import VerdictClient
    with VerdictClient(load_config()) as c:
        print(c.summary("run1")["missing"])
        for v in c.history("run1", "k729_7/3/4"):
            print(v.seq, [m.breach for m in v.monitors])
"""

from __future__ import annotations

import json
from collections.abc import Callable
from typing import Any

from nabrt.common.identity import parse_pair_id

__all__ = ["VerdictClient"]


class VerdictClient:
    """Queries against ``nabrt/<run>/verdicts/**``; errors are ``common.zenoh_runtime`` QueryErrors."""

    def __init__(self, cfg: Any, session: Any = None, timeout_s: float | None = None, wait_s: float = 10.0) -> None:
        self.cfg = cfg
        self.timeout_s = timeout_s if timeout_s is not None else cfg.timeouts.query_ms / 1000.0
        self._own = session is None
        if session is None:
            import zenoh

            from nabrt.common import zenoh_runtime as zr

            try:
                session = zenoh.open(zr.zenoh_config(cfg, wait_s=wait_s))
            except zenoh.ZError as exc:
                raise zr.RouterUnreachable(f"cannot reach a router at {', '.join(cfg.zenoh.connect)}: {exc}") from None
        self.session = session
        self._subs: list[Any] = []

    def __enter__(self) -> VerdictClient:
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()

    def close(self) -> None:
        for s in self._subs:
            try:
                s.undeclare()
            except Exception:
                pass
        if self._own:
            try:
                self.session.close()
            except Exception:
                pass

    def _all(self, key: str) -> list[bytes]:
        from nabrt.common import zenoh_runtime as zr

        ok, errors = zr.get_all(self.session, key, None, self.timeout_s)
        if not ok:
            if errors:
                raise errors[0]
            raise zr.NoWorker(f"no verdict store answers {key}")
        return [p for _, p in ok]

    def summary(self, run: str) -> dict[str, Any]:
        """The run's summary; with several store replicas, the most complete one."""
        from nabrt.common import keys

        docs = [json.loads(b.decode()) for b in self._all(keys.verdict_store_key(run, "summary"))]
        return max(docs, key=lambda d: (d.get("verified", 0), d.get("steps", 0)))

    def pairs(self, run: str) -> list[str]:
        from nabrt.common import keys

        return max((json.loads(b.decode()) for b in self._all(keys.verdict_store_key(run, "pairs"))), key=len)

    def missing(self, run: str, limit: int = 10_000) -> dict[str, Any]:
        from nabrt.common import keys

        key = keys.selector(keys.verdict_store_key(run, "missing"), limit=int(limit))
        docs = [json.loads(b.decode()) for b in self._all(key)]
        return min(docs, key=lambda d: d["count"])

    def latest(self, run: str, pair: str) -> Any:
        from nabrt.common import keys
        from nabrt.common.messages import Verdict

        log, ego, other = parse_pair_id(pair)
        vs = [Verdict.from_wire(b) for b in self._all(keys.verdict_store_key(run, "latest", log, ego, other))]
        return max(vs, key=lambda v: v.seq)

    def history(self, run: str, pair: str, since: int = -1) -> list[Any]:
        import msgpack

        from nabrt.common import keys
        from nabrt.common.messages import MessageError, Verdict

        log, ego, other = parse_pair_id(pair)
        best: list[Any] = []
        for b in self._all(keys.selector(keys.verdict_store_key(run, "history", log, ego, other),
                                                  since=int(since))):
            try:
                items = msgpack.unpackb(b, raw=False)
            except Exception as exc:
                raise MessageError(f"history reply is not a msgpack list: {exc}") from None
            if not isinstance(items, list):
                raise MessageError("history reply is not a list")
            vs = [Verdict.from_wire(x) for x in items]
            if len(vs) > len(best):
                best = vs
        return best

    def follow(self, run: str, callback: Callable[[Any], None], pair: str | None = None) -> Any:
        """Call ``callback(verdict)`` for every new verdict of the run (or one pair); returns the subscriber."""
        from nabrt.common import keys
        from nabrt.common.messages import MessageError, Verdict

        if pair is not None:
            log, ego, other = parse_pair_id(pair)
            key = keys.verdict(run, keys.ANY, log, ego, other)
        else:
            key = keys.verdict_all(run)

        def on_sample(sample: Any) -> None:
            try:
                callback(Verdict.from_wire(sample.payload.to_bytes()))
            except MessageError:
                pass

        sub = self.session.declare_subscriber(key, on_sample)
        self._subs.append(sub)
        return sub
