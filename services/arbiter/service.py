"""``nabrt serve arbiter``: the Zenoh shell around the arbiter's scheduling.

Subscribes to every run's control markers and, for the pair shards it owns only, to the plan,
prediction, negotiation and verdict batches (``nabrt/*/<kind>/<shard>/**``; no frames: a plan batch
carries its shard's present pairs and their cars' states), and hands each decoded batch (or each
batch's items) to :class:`~services.arbiter.scheduling.ArbiterCore`, which keeps the
pending steps, their deadlines, the handover and the pruning (DESIGN.md §3; read that module for the
rules). A thread decides the ready steps, with one lookup query per batch to one reachability worker's
own key (:class:`RemoteLookup`, round robin over its live workers, failover on loss), and puts one
``VerdictBatch`` per (run, log, frame, shard) on ``nabrt/<run>/verdict/<shard>/<log>/<seq>``. The live
arbiter workers (liveliness tokens) decide which pair shards this worker owns; a worker that joined
late asks the replay for the start markers it missed.

Bad input (undecodable payloads, NaN, unknown pairs, time going backwards, stale steps) is counted
in the stats (``@nabrt/svc/arbiter/<worker>/stats``) and dropped; it never affects other pairs.
"""

from __future__ import annotations

import json
import logging
import sys
import threading
import time
from collections.abc import Sequence
from types import SimpleNamespace
from typing import TYPE_CHECKING, Any

import numpy as np

from nabrt.common import keys
from nabrt.common.config import Config
from nabrt.services.arbiter.scheduling import ArbiterCore, Rejected
from nabrt.services.run_linger import RunLinger

if TYPE_CHECKING:
    import zenoh

    from nabrt.common.service import Service

__all__ = ["RemoteLookup", "ArbiterCore", "Rejected", "serve", "create_service"]

_log = logging.getLogger("nabrt.arbiter")


class RemoteLookup:
    """The arbiter's lookup callable over the reachability queryable (same contract as BRTSet.lookup).

    Batches above ``max_batch`` are split (one call per batch of ready steps, i.e. all the pairs of a
    frame's shards together). Each query goes to one live reachability worker's own key
    (``keys.lookup_worker``, round robin), so only that worker receives it; if it is gone, the query
    is repeated on the shared key. Any failure raises, and the arbiter turns it into unsafe verdicts.
    """

    def __init__(self, session: zenoh.Session, cfg: Config, cache_id: str | None = None) -> None:
        self.session = session
        self.cfg = cfg
        self.cache_id = cache_id
        self.timeout_s = cfg.timeouts.lookup_ms / 1000.0
        self.max_batch = int(cfg.service.max_batch)
        self.entries: list[str] | None = None
        from nabrt.common.zenoh_runtime import LivenessTracker

        self.live = LivenessTracker(session, "reachability")
        self._rr = 0
        self.addressed = 0  # queries sent to one worker's own key

    def discover(self) -> str:
        """The cache id served by the reachability workers (``?info``)."""
        from nabrt.common.zenoh_runtime import NoWorker, get_all

        replies, errors = get_all(
            self.session, keys.selector(keys.lookup(keys.ANY), info=None), None, self.timeout_s
        )
        if not replies:
            raise errors[0] if errors else NoWorker("no reachability worker answers")
        infos = [json.loads(r.decode()) for _, r in replies]
        self.cache_id = str(infos[0]["cache_id"])
        self.entries = list(infos[0]["entries"])
        self.max_batch = min(self.max_batch, int(infos[0].get("max_batch", self.max_batch)))
        return self.cache_id

    def __call__(
        self, states: np.ndarray, entry_sets: Sequence[tuple[str, ...]], set_index: np.ndarray
    ) -> SimpleNamespace:
        from nabrt.common.messages import LookupReply, LookupRequest
        from nabrt.common.zenoh_runtime import NoWorker, get_one

        cache_id = self.cache_id if self.cache_id is not None else self.discover()
        n = len(states)
        parts = []
        for lo in range(0, n, self.max_batch):
            hi = min(n, lo + self.max_batch)
            req = LookupRequest(
                cache_id=cache_id,
                states=np.asarray(states[lo:hi], dtype=np.float32),
                entry_sets=tuple(tuple(s) for s in entry_sets),
                set_index=np.asarray(set_index[lo:hi], dtype=np.int32),
            ).to_wire()
            workers = sorted(self.live.workers())
            key = keys.lookup(cache_id)
            data = None
            if workers:
                self._rr = (self._rr + 1) % len(workers)
                try:  # the worker's own key: the router delivers the query to it alone
                    data = get_one(
                        self.session, keys.lookup_worker(cache_id, workers[self._rr]), req, self.timeout_s
                    )
                    self.addressed += 1
                except (NoWorker, keys.KeyPartError):  # gone (or too old to declare its own key)
                    data = None
            if data is None:
                data = get_one(self.session, key, req, self.timeout_s)
            rep = LookupReply.from_wire(data)
            if rep.values.shape[0] != hi - lo:
                raise ValueError("lookup reply has the wrong number of rows")
            parts.append(rep)
        if not parts:
            return SimpleNamespace(
                values=np.zeros(0),
                gradients=np.zeros((0, 5)),
                in_grid=np.zeros(0, bool),
                entry_used=np.zeros(0, np.int64),
            )
        return SimpleNamespace(
            values=np.concatenate([p.values for p in parts]),
            gradients=np.concatenate([p.gradients for p in parts]),
            in_grid=np.concatenate([p.in_grid for p in parts]),
            entry_used=np.concatenate([p.entry_used for p in parts]),
        )


def create_service(cfg: Config, worker: str | None = None, session: zenoh.Session | None = None) -> Service:
    """The arbiter as a ``common.service.Service`` (start/stop, or ``run_forever``)."""
    from nabrt.common import messages
    from nabrt.common import zenoh_runtime as zr
    from nabrt.common.service import Service

    class _Svc(Service):
        core: ArbiterCore

        def setup(self) -> None:
            self._out: dict[tuple[str, str, int, int], list[messages.Verdict]] = {}
            self._out_lock = threading.Lock()
            self.lookup = RemoteLookup(self.session, self.cfg)
            self.stage_live = {
                name: zr.LivenessTracker(self.session, name) for name in ("predictor", "negotiation")
            }
            alive = {name: (lambda t=t: bool(t.workers())) for name, t in self.stage_live.items()}
            self.core = ArbiterCore(
                self.cfg, self.worker, self.lookup, self._publish, self.stats, stage_alive=alive
            )
            # routed inputs only (no frames): the owned shards' plan batches (their present pairs and
            # cars' states), prediction, negotiation and verdict batches; the verdicts of shards it
            # lost are still followed while it watches their handed-over steps (linger)
            # a run's state leaves memory once its logs ended and it had no input for a while
            self.linger = RunLinger()
            self.subscribe_control(self._on_control)
            self.subscribe_batches("plan", on_batch=self._on_plan_batch, name="plans")
            self.subscribe_batches("pred", self.core.on_prediction, name="predictions")
            self.subscribe_batches("nego", self.core.on_negotiation, name="negotiations")
            self.subscribe_batches(
                "verdict", self.core.on_verdict, name="verdicts_seen", linger_s=self.core.handover_s + 2.0
            )
            self.core.on_workers(self.live_workers())
            self._thread = threading.Thread(target=self._loop, name="arbiter-decide", daemon=True)
            self._thread.start()

        def _on_control(self, msg: messages.RunControl) -> None:
            self.linger.control(msg.run, msg.log, msg.kind)
            self.core.on_control(msg)

        def _on_plan_batch(self, batch: messages.PlanBatch) -> None:
            self.linger.touch(batch.run)
            self.core.on_plan_batch(batch)

        def _forget_ended_runs(self) -> None:
            """Drop the state of the runs :class:`RunLinger` names (none of their steps pending)."""
            core = self.core
            for run in self.linger.due():
                with core.lock:
                    if any(k[0] == run for k in core.pending):
                        continue  # steps still to decide: not yet
                    core.runs.pop(run, None)
                    for k in [k for k in core.handed_over if k[0] == run]:
                        core.handed_over.pop(k, None)
                self.linger.forget(run)
                self.stats.incr("runs_forgotten")

        def _publish(self, run: str, shard: int, verdict: messages.Verdict) -> None:
            """Collect a verdict; :meth:`_flush` sends one ``VerdictBatch`` per (run, log, seq, shard)."""
            with self._out_lock:
                self._out.setdefault((run, verdict.log, verdict.seq, shard), []).append(verdict)

        def _flush(self) -> None:
            with self._out_lock:
                out, self._out = self._out, {}
            for (run, log, seq, shard), vs in out.items():
                try:
                    batch = messages.VerdictBatch(
                        run=run,
                        log=log,
                        seq=seq,
                        timestamp_ms=vs[0].timestamp_ms,
                        shard=shard,
                        n_shards=self.cfg.service.n_shards,
                        verdicts=tuple(vs),
                    )
                    zr.put(self.session, keys.batch("verdict", run, shard, log, seq), batch, zr.QOS_VERDICT)
                    self.stats.incr("verdict_batches")
                except Exception as exc:
                    self.stats.record("publish", 0.0, f"cannot publish verdicts: {type(exc).__name__}: {exc}")

        def on_workers_changed(self, workers: frozenset[str], owned: frozenset[int]) -> None:
            core = getattr(self, "core", None)
            if core is not None:
                core.on_workers(workers)

        def _fetch_missing_pairs(self) -> None:
            """Frames of a log whose start marker this worker missed (it joined late): ask the replay."""
            with self.core.lock:
                runs = [run for run, rs in self.core.runs.items() if rs.early]
            for run in runs:
                try:
                    ok, _ = zr.get_all(self.session, keys.control(run), None, 1.0)
                except Exception:
                    continue
                for _, payload in ok:
                    try:
                        self.core.on_control(messages.RunControl.from_wire(payload))
                    except messages.MessageError:
                        self.stats.incr("control_replies_rejected")

        def after_queued_batch(self) -> None:
            """After each burst of inputs, on the work thread: decide every step they made ready (and
            any whose deadline passed) in one batch, so a burst's steps share one lookup and one
            ``decide`` call (measured on k729 004: 1.32 ms CPU per pair-step deciding after each
            batch, 0.59 after every 8)."""
            self._decide_ready()

        def _decide_ready(self) -> int:
            n = 0  # (busy_s: the work loop counts the whole burst, this included)
            while True:
                try:
                    k = self.core.step_once()
                except Exception:
                    _log.exception("arbiter step failed")
                    k = 0
                if not k:
                    break
                n += k
            self._flush()
            return n

        def _loop(self) -> None:
            core = self.core
            last_fetch = 0.0
            next_forget = time.monotonic() + 1.0
            while not self.stopping:
                if time.monotonic() >= next_forget:
                    next_forget = time.monotonic() + 1.0
                    try:
                        self._forget_ended_runs()
                    except Exception:
                        _log.exception("arbiter: forgetting ended runs failed")
                if time.monotonic() - last_fetch > 0.5:
                    last_fetch = time.monotonic()
                    if any(rs.early for rs in list(core.runs.values())):
                        self._fetch_missing_pairs()
                if self.inputs_pending():
                    # the work thread decides what its burst makes ready (after_queued_batch): one
                    # batch, instead of this thread deciding each input's step as it comes
                    core.wake.wait(0.005)
                    core.wake.clear()
                    continue
                t0 = time.perf_counter()
                try:
                    n = core.step_once()
                except Exception:
                    _log.exception("arbiter step failed")
                    n = 0
                self._flush()
                if n:
                    self.stats.incr("busy_s", time.perf_counter() - t0)
                if n:
                    continue
                dl = core.next_deadline()
                wait = 0.05 if dl is None else max(0.0005, min(0.05, dl - time.monotonic()))
                core.wake.wait(wait)
                core.wake.clear()

        def teardown(self) -> None:
            t = getattr(self, "_thread", None)
            if t is not None:
                self.core.wake.set()
                t.join(timeout=5.0)
            lk = getattr(self, "lookup", None)
            if lk is not None:
                lk.live.close()
            for t in getattr(self, "stage_live", {}).values():
                t.close()

        def extra_stats(self) -> dict[str, Any]:
            core = getattr(self, "core", None)
            if core is None:
                return {}
            with core.lock:
                return {
                    "pending": len(core.pending),
                    "runs": list(core.runs),
                    "runs_tracked": len(self.linger.runs()),
                    "py_blocks": sys.getallocatedblocks(),  # the Python heap (RSS beside it: native)
                }

    return _Svc(cfg, "arbiter", worker, session=session)


def serve(cfg: Config, worker: str | None = None) -> int:
    """Run one arbiter worker until SIGINT/SIGTERM."""
    return create_service(cfg, worker).run_forever()
