"""``nabrt serve negotiation``: plan and prediction batches in, one ``NegotiationBatch`` per shard out.

Subscribes to every run's control markers (``nabrt/*/control``: a log's end releases its state) and,
for the shards it owns only (rendezvous over the live negotiation workers; a pair's shard is its
ego's, ``keys.pair_shard``), to the replay's ``PlanBatch``es (``nabrt/*/plan/<shard>/**``: the shard's
present pairs, their cars' states and recent histories, the egos' plans) and the ``PredictionBatch``es
(``nabrt/*/pred/<shard>/**``), never to frames, so traffic per worker falls as 1/W. A worker keeps the
belief b(leader) of each pair it owns and publishes each step's results of a shard as one batch on
``nabrt/<run>/nego/<shard>/<log>/<seq>`` (docs/DESIGN.md §3.2), without the kept controllers'
intervals (no consumer reads them).

A pair-step runs as soon as its plan batch (pairs, states, plan) and the other car's prediction for
that sequence number are both here (in any order); a step that never gets its ego's plan (an ego at
the end of its log has none) gets no result, and the arbiter's deadline falls back to the
prediction-based BRT (the pipeline, which knows no plan will come, says so in a degraded result
instead). The subscribers only decode and queue; one thread records the queued inputs in arrival
order and then runs every pair-step they made ready, of every frame and log, in one call to the
stage (``NegotiationStage.step_many``: one kernel call), so a slow negotiation never holds up Zenoh's
receive path. The logic is :class:`~services.negotiation.logic.NegotiationStage`, the same object the
in-process pipeline calls: each batch's speed history goes into the stage's ``SpeedHistory`` (the
samples it does not have yet), so a log gives the same results through either.

The predictions, plans and states of the owned shards are kept for ``negotiation.horizon_s`` + 1 s.
A shard that moves here needs no buffered frames (its batches carry the histories; the belief starts
afresh); a repeated plan batch (the replay resending after an outage) republishes the results already
computed for it, without touching the belief. Bad input is counted in
``@nabrt/svc/negotiation/<worker>/stats`` and never affects other pairs.
"""

from __future__ import annotations

import logging
import threading
import time
from collections import OrderedDict
from collections.abc import Callable
from types import SimpleNamespace
from typing import TYPE_CHECKING, Any

import numpy as np

from nabrt.common import keys
from nabrt.common.config import Config
from nabrt.common.identity import run_log_key
from nabrt.common.messages import NegotiationBatch
from nabrt.services.negotiation.logic import NegotiationModel, NegotiationStage, SpeedHistory

if TYPE_CHECKING:
    import zenoh

__all__ = ["NegotiationCore", "create_service", "feed_speed_history", "serve"]

_log = logging.getLogger("nabrt.negotiation")

_MAX_LOGS = 256
#: log time (s) of one log that one stage call may span (a longer burst is split); the speed
#: history keeps this much beyond what a step reads
SPAN_S = 4.0


_NO_INTERVALS = np.zeros((0, 2), np.float32)
_NO_INTERVALS.setflags(write=False)


def _without_intervals(msg: Any) -> Any:
    """``msg`` (a NegotiationResult) with an empty ``a_intervals``: the arbiter never reads the kept
    controllers' intervals, which were most of the message's bytes. A field copy, not a re-validation."""
    out = object.__new__(type(msg))
    out.__dict__.update(msg.__dict__)
    out.__dict__["a_intervals"] = _NO_INTERVALS
    return out


def feed_speed_history(history: SpeedHistory, key: str, batch: Any, fed: dict[tuple[str, int], int]) -> int:
    """Add to ``history`` (under ``key``) the speeds of ``batch``'s history windows it does not have yet
    and each car's speed at the frame itself (``fed``: the latest sample time given per (key, track),
    kept by the caller). Returns how many were added.

    The frame's own speeds go in here, on the batch's arrival, not only through the stage's
    ``observe`` when the step runs: plan batches run ahead of their steps (a step waits for its
    prediction), and a car that skips frames in this worker's shards brings its later speeds in
    through a later batch's window; fed first, they made the history refuse the earlier frame's own
    speed (time going backwards), a gap in that car's observed accelerations that depended on the
    worker count and the timing."""
    n = 0
    ts = batch.timestamp_ms
    dts = batch.hist_dt_ms
    v = batch.hist_state[:, 3]
    lo = 0
    for a, k in zip(batch.agents, batch.hist_len.tolist(), strict=True):
        hi = lo + k
        fk = (key, a.track_id)
        last = fed.get(fk)
        if k and (last is None or ts + int(dts[hi - 1]) > last):
            for dt, vv in zip(dts[lo:hi].tolist(), v[lo:hi].tolist(), strict=True):
                t = ts + dt
                if last is None or t > last:
                    history.add(key, a.track_id, t, vv)
                    n += 1
        if last is None or ts > last:
            history.add(key, a.track_id, ts, float(a.v_mps))
            n += 1
            fed[fk] = ts
        lo = hi
    return n


class _Step:
    """What one worker holds of one (run, log, seq): the owned shards' pairs, cars, plans, predictions."""

    __slots__ = ("frame", "agents", "pairs", "shards", "plans", "preds", "results")

    def __init__(self, run: str, log: str, seq: int, timestamp_ms: int) -> None:
        self.agents: dict[int, Any] = {}
        self.frame = SimpleNamespace(run=run, log=log, seq=seq, timestamp_ms=timestamp_ms, agents=())
        self.pairs: dict[tuple[int, int], int] = {}  # (ego, other) -> shard
        self.shards: set[int] = set()
        self.plans: dict[int, Any] = {}
        self.preds: dict[int, Any] = {}
        self.results: dict[tuple[int, int], Any] = {}


class NegotiationCore:
    """The service without Zenoh: feed it batches, it calls ``publish(key, NegotiationBatch)``.

    ``on_plan_batch`` (a ``PlanBatch``: pairs, cars, histories, plans) and ``on_prediction_batch`` (or
    ``on_prediction`` per item) in any order; ``defer``: inputs only record, and :meth:`flush` runs
    every ready pair-step in one stage call (the service flushes after each burst)."""

    def __init__(
        self,
        cfg: Config,
        model: NegotiationModel,
        owns: Callable[[int], bool],
        publish: Callable[[str, Any], None],
        stats: Any = None,
        *,
        defer: bool = False,
    ) -> None:
        self.cfg = cfg
        self.defer = defer
        self._dirty: dict[tuple[str, str], set[int]] = {}
        self.stage = NegotiationStage(model)
        # the speeds are kept SPAN_S longer than a step reads: the inputs of a burst (and steps
        # waiting for their predictions) may run ahead of the step computed
        self.stage.history = SpeedHistory(keep_s=model.horizon_s + 1.0 + SPAN_S)
        self.need_ms = model.horizon_s * 1000.0 + 250.0
        self.span_ms = SPAN_S * 1000.0
        self.owns = owns
        self.publish = publish
        self.stats = stats
        self.keep_ms = (model.horizon_s + 1.0) * 1000.0
        self.n_shards = int(cfg.service.n_shards)
        self.lock = threading.RLock()
        # per (run, log): seq -> _Step, recent only
        self.steps: OrderedDict[tuple[str, str], OrderedDict[int, _Step]] = OrderedDict()
        self.fed: dict[tuple[str, int], int] = {}

    # -- helpers -----------------------------------------------------------------------------
    def _incr(self, name: str, n: float = 1) -> None:
        if self.stats is not None:
            self.stats.incr(name, n)

    def shard(self, log: str, ego: int, other: int) -> int:
        """The pair's routing shard (its ego's, ``keys.pair_shard``)."""
        return keys.pair_shard(log, ego, other, self.n_shards)

    def _step(self, run: str, log: str, seq: int, timestamp_ms: int) -> _Step:
        rl = (run, log)
        per = self.steps.get(rl)
        if per is None:
            per = self.steps[rl] = OrderedDict()
        self.steps.move_to_end(rl)
        st = per.get(seq)
        if st is None:
            st = per[seq] = _Step(run, log, seq, timestamp_ms)
        return st

    def _publish_batches(self, rl: tuple[str, str], st: _Step, results: dict[tuple[int, int], Any]) -> int:
        """One ``NegotiationBatch`` per owned shard of ``results``; returns how many."""
        by_shard: dict[int, list[Any]] = {}
        for pair, msg in sorted(results.items()):
            sh = st.pairs.get(pair)
            if sh is None:
                sh = self.shard(rl[1], *pair)
            if self.owns(sh):
                by_shard.setdefault(sh, []).append(msg)
        for sh, msgs in by_shard.items():
            batch = NegotiationBatch(
                run=rl[0],
                log=rl[1],
                seq=st.frame.seq,
                timestamp_ms=st.frame.timestamp_ms,
                shard=sh,
                n_shards=self.n_shards,
                results=tuple(msgs),
            )
            self.publish(keys.batch("nego", rl[0], sh, rl[1], st.frame.seq), batch)
        self._incr("batches_published", len(by_shard))
        return len(by_shard)

    def _prune(self, rl: tuple[str, str], now_ms: int) -> None:
        per = self.steps.get(rl)
        if per is not None:
            for seq in [s for s, st in per.items() if st.frame.timestamp_ms < now_ms - self.keep_ms]:
                del per[seq]
        while len(self.steps) > _MAX_LOGS:
            old, _ = self.steps.popitem(last=False)
            self._forget_fed(old)

    def _forget_fed(self, rl: tuple[str, str]) -> None:
        key = run_log_key(*rl)
        for k in [k for k in self.fed if k[0] == key]:
            del self.fed[k]

    # -- inputs ------------------------------------------------------------------------------
    def on_control(self, msg: Any) -> None:
        if msg.kind != "end":
            return
        rl = (msg.run, msg.log)
        with self.lock:
            self.steps.pop(rl, None)
            self._dirty.pop(rl, None)
            self._forget_fed(rl)
            self.stage.end_log(msg.log, msg.run)

    def on_plan_batch(self, batch: Any) -> int:
        """A shard's pairs, cars, histories and plans at one frame; runs (or, deferred, marks) what is
        ready. Returns how many pair-steps ran. A batch seen before republishes its results."""
        rl = (batch.run, batch.log)
        with self.lock:
            self._incr("plan_batches")
            if not self.owns(batch.shard):
                self._incr("batches_not_owned")
                return 0
            if batch.history_ms < self.need_ms:
                self._incr("batches_short_history")
            st = self._step(batch.run, batch.log, batch.seq, batch.timestamp_ms)
            if batch.timestamp_ms != st.frame.timestamp_ms:
                self._incr("batches_inconsistent")
                return 0
            repeated = batch.shard in st.shards
            if repeated:
                self._incr("batches_repeated")
            else:
                st.shards.add(batch.shard)
                key = run_log_key(batch.run, batch.log)
                self._incr("samples_fed", feed_speed_history(self.stage.history, key, batch, self.fed))
                for a in batch.agents:
                    st.agents.setdefault(a.track_id, a)
                st.frame.agents = tuple(st.agents.values())
                for pair in batch.pairs:
                    st.pairs[pair] = batch.shard
                for p in batch.plans:
                    st.plans[p.track_id] = p
                self._incr("plans", len(batch.plans))
            if self.defer:
                if repeated:
                    self._republish(rl, st)
                self._dirty.setdefault(rl, set()).add(batch.seq)
                n = 0
            else:
                if repeated:
                    self._republish(rl, st)
                n = self._run([(rl, st)])
            self._prune(rl, int(batch.timestamp_ms))
            return n

    def on_prediction_batch(self, batch: Any) -> int:
        """The predictions of one shard's others at one frame (see :meth:`on_prediction`)."""
        with self.lock:
            st = self._step(batch.run, batch.log, batch.seq, batch.timestamp_ms)
            if batch.timestamp_ms != st.frame.timestamp_ms:
                self._incr("batches_inconsistent")
                return 0
            for p in batch.predictions:
                st.preds[p.track_id] = p
            self._incr("predictions", len(batch.predictions))
            rl = (batch.run, batch.log)
            if self.defer:
                self._dirty.setdefault(rl, set()).add(batch.seq)
                return 0
            return self._run([(rl, st)])

    def on_prediction(self, msg: Any) -> int:
        """One prediction (of the other car of some pairs at one frame)."""
        with self.lock:
            st = self._step(msg.run, msg.log, msg.seq, msg.timestamp_ms)
            st.preds[msg.track_id] = msg
            self._incr("predictions")
            rl = (msg.run, msg.log)
            if self.defer:
                self._dirty.setdefault(rl, set()).add(msg.seq)
                return 0
            return self._run([(rl, st)])

    # -- work ----------------------------------------------------------------------------------
    def flush(self) -> int:
        """Deferred mode: run the ready pairs of every dirty step in one stage call, frames of a log
        in seq order."""
        with self.lock:
            dirty, self._dirty = self._dirty, {}
            todo = []
            for rl, seqs in dirty.items():
                per = self.steps.get(rl)
                if per is None:
                    continue
                for seq in sorted(seqs):
                    st = per.get(seq)
                    if st is not None:
                        todo.append((rl, st))
            return self._run(todo) if todo else 0

    def _republish(self, rl: tuple[str, str], st: _Step) -> None:
        n = self._publish_batches(rl, st, st.results)
        if n:
            self._incr("republished", n)

    def _ready(self, st: _Step) -> list[tuple[int, int]]:
        if not st.agents:
            return []  # no plan batch yet: the pairs and the cars' states are not known
        preds, plans, results = st.preds, st.plans, st.results
        # both inputs are needed: Zenoh does not order a prediction after its plan batch, so a step
        # waits for both; one without a plan waits for ever (an ego at the end of its log) and the
        # arbiter's deadline falls back to the prediction-based BRT
        return [
            (e, o)
            for (e, o), sh in sorted(st.pairs.items())
            if o in preds and e in plans and (e, o) not in results and self.owns(sh)
        ]

    def _in_order(self, todo: list[tuple[tuple[str, str], _Step]]) -> list[tuple[tuple[str, str], _Step]]:
        """The kept steps to look at for ``todo``: every kept step of each of its logs from the
        earliest step of ``todo`` on, in seq order (a step held back for an earlier one of its pair
        is not dirty again when that one's prediction comes)."""
        first: dict[tuple[str, str], int] = {}
        for rl, st in todo:
            first[rl] = min(first.get(rl, st.frame.seq), st.frame.seq)
        out: list[tuple[tuple[str, str], _Step]] = []
        for rl, lo in first.items():
            per = self.steps.get(rl)
            if per is None:
                continue
            out.extend((rl, per[seq]) for seq in sorted(s for s in per if s >= lo))
        return out

    def _held_pairs(self, rl: tuple[str, str], before_seq: int) -> set[tuple[int, int]]:
        """The owned pairs with a kept step before ``before_seq`` that will run once its prediction comes
        (plan batch and ego's plan here, no result yet)."""
        held: set[tuple[int, int]] = set()
        per = self.steps.get(rl)
        if per is None:
            return held
        for seq, st in per.items():
            if seq >= before_seq or not st.agents:
                continue
            for (e, o), sh in st.pairs.items():
                if e in st.plans and (e, o) not in st.results and self.owns(sh):
                    held.add((e, o))
        return held

    def _run(self, todo: list[tuple[tuple[str, str], _Step]]) -> int:
        """Run the ready pairs of ``todo`` (in order), splitting the call where one log would span more
        than SPAN_S of log time, and publish each step's results.

        A pair's steps run in seq order: a ready step waits while an earlier step of its pair still
        waits for its prediction (it has its plan batch and ego's plan, so it will run). The belief
        and the time check carry a pair's past, and a step's prediction may come in another shard's
        batch (the same car is the other of pairs of several egos), from another predictor worker,
        earlier than its own shard's: run ahead, the earlier step was refused ("time went backwards")
        and the belief missed its update (k729 file 004 at W = 4: 72 results differed from the
        pipeline's). Plan batches of a shard come in seq order (one publisher), so an earlier step of
        the pair is known when a later one is looked at."""
        items: list[tuple[tuple[str, str], _Step, list[tuple[int, int]]]] = []
        todo = self._in_order(todo)
        held: dict[tuple[str, str], set[tuple[int, int]]] = {}
        for rl, st in todo:
            hold = held.get(rl)
            if hold is None:
                hold = held[rl] = self._held_pairs(rl, st.frame.seq)
            pairs = [p for p in self._ready(st) if p not in hold]
            if pairs:
                items.append((rl, st, pairs))
            # what stays waiting here holds its pair's later steps
            for (e, o), sh in st.pairs.items():
                if e in st.plans and (e, o) not in st.results and (e, o) not in pairs and self.owns(sh):
                    hold.add((e, o))
        if not items:
            return 0
        n = 0
        group: list[tuple[tuple[str, str], _Step, list[tuple[int, int]]]] = []
        first_t: dict[tuple[str, str], int] = {}
        for it in items:
            t0 = first_t.setdefault(it[0], it[1].frame.timestamp_ms)
            if it[1].frame.timestamp_ms - t0 > self.span_ms:
                n += self._run_group(group)
                group, first_t = [], {it[0]: it[1].frame.timestamp_ms}
            group.append(it)
        return n + self._run_group(group)

    def _run_group(self, items: list[tuple[tuple[str, str], _Step, list[tuple[int, int]]]]) -> int:
        t0 = time.perf_counter()
        step_many = getattr(self.stage, "step_many", None)
        if step_many is not None:
            outs = step_many([(st.frame, pairs, st.preds, st.plans) for _, st, pairs in items])
        else:
            outs = [self.stage.step(st.frame, pairs, st.preds, st.plans) for _, st, pairs in items]
        self._incr("negotiate_ms", (time.perf_counter() - t0) * 1000.0)
        self._incr("batches")
        n = 0
        for (rl, st, _), got in zip(items, outs, strict=True):
            fresh: dict[tuple[int, int], Any] = {}
            for pair, msg in got.items():
                slim = _without_intervals(msg)
                st.results[pair] = slim
                fresh[pair] = slim
                if msg.degraded:
                    self._incr("degraded")
            self._incr("results", len(fresh))
            n += len(fresh)
            self._publish_batches(rl, st, fresh)
        return n

    def on_gained(self, shards: frozenset[int]) -> int:
        """Shards newly owned: nothing buffered to replay (their batches carry the histories from now
        on, the replay resends the steps without a verdict; the pairs' beliefs start afresh)."""
        return 0

    def buffered(self) -> dict[str, int]:
        with self.lock:
            return {
                "logs": len(self.steps),
                "pairs_with_belief": len(self.stage.pairs),
                "tracks_with_speeds": len(self.stage.history),
                "results_kept": sum(len(st.results) for per in self.steps.values() for st in per.values()),
            }


def create_service(
    cfg: Config,
    worker: str | None = None,
    session: zenoh.Session | None = None,
    model: NegotiationModel | None = None,
) -> Any:
    """The negotiation model as a ``common.service.Service`` (start/stop, or ``run_forever``)."""
    from nabrt.common.service import CoreService

    mdl = model or NegotiationModel(cfg)

    class _Svc(CoreService):
        core: NegotiationCore

        def setup(self) -> None:
            # queued subscribers: one thread records the inputs in arrival order, and after each burst
            # negotiates, one batch per frame, what they made ready (flush); Zenoh's receive path
            # never waits for a negotiation
            self.core = NegotiationCore(self.cfg, mdl, self.owns, self.publish_output, self.stats, defer=True)
            # only the owned shards' plan batches (pairs, cars, histories, plans) and predictions
            # reach this worker (routed keys); no frames
            self.subscribe_control(self.core.on_control)
            self.subscribe_batches("pred", on_batch=self.core.on_prediction_batch, name="predictions")
            self.subscribe_batches("plan", on_batch=self.core.on_plan_batch, name="plans")

        def after_queued_batch(self) -> None:
            self.core.flush()

        def extra_stats(self) -> dict[str, Any]:
            out = {"weights": mdl.weights.source, "n_controllers": mdl.n, "delta": mdl.delta}
            if hasattr(self, "core"):
                out.update(self.core.buffered())
            return out

    return _Svc(cfg, "negotiation", worker, session=session)


def serve(cfg: Config, worker: str | None = None) -> int:
    """Run one negotiation worker until SIGINT/SIGTERM (``nabrt serve negotiation``)."""
    return create_service(cfg, worker).run_forever()
