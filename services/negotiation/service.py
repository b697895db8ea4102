"""``nabrt serve negotiation``: frames, predictions and plans in, one ``NegotiationBatch`` per shard out.

Subscribes to every run's control markers (``nabrt/*/control``: the pair list) and frames
(``nabrt/*/frames/**``: the observed controls) and, for the shards it owns only (rendezvous over the
live negotiation workers; a pair's shard is its ego's, ``keys.pair_shard``), to the
``PredictionBatch``es (``nabrt/*/pred/<shard>/**``) and the egos' ``PlanBatch``es
(``nabrt/*/plan/<shard>/**``). A worker keeps the belief b(leader) of each pair it owns and publishes
each step's results of a shard as one batch on ``nabrt/<run>/nego/<shard>/<log>/<seq>``
(docs/DESIGN.md §3.2), without the kept controllers' intervals (no consumer reads them).

A pair-step runs as soon as its frame, the other car's prediction and the ego's plan for that
sequence number are all here (in any order); a step that never gets all three (an ego at the end of
its log has no plan) gets no result, and the arbiter's deadline falls back to the prediction-based
BRT (the pipeline, which knows no plan will come, says so in a degraded result instead). The
subscribers only decode and queue; one thread records the queued inputs in arrival order and then
runs, per frame, every pair-step that became ready in one batch (:meth:`NegotiationModel.step_batch`),
so that the pairs completed by several predictions of a frame share one call, and a slow negotiation
never holds up Zenoh's receive path. The logic is :class:`~services.negotiation.logic.NegotiationStage`,
the same object the in-process pipeline calls, so a log gives the same results through either.

Every worker records every track's speeds and buffers the recent frames, and the predictions and
plans of its shards (``negotiation.horizon_s`` + 1 s). When it gains shards (a worker died or left),
it replays the buffered steps of those pairs in time order (the gained shards' predictions and plans
come from then on) and publishes the latest; a repeated frame (the replay resending after an outage) republishes the
results already computed for it, without touching the belief. Bad input is counted in
``@nabrt/svc/negotiation/<worker>/stats`` and never affects other pairs.
"""

from __future__ import annotations

import logging
import threading
import time
from collections import OrderedDict
from collections.abc import Callable
from typing import TYPE_CHECKING, Any

import numpy as np

from nabrt.common.config import Config
from nabrt.services.negotiation.logic import NegotiationModel, NegotiationStage

if TYPE_CHECKING:
    import zenoh

__all__ = ["NegotiationCore", "create_service", "serve"]

_log = logging.getLogger("nabrt.negotiation")

_MAX_LOGS = 256


_NO_INTERVALS = np.zeros((0, 2), np.float32)
_NO_INTERVALS.setflags(write=False)


def _without_intervals(msg: Any) -> Any:
    """``msg`` (a NegotiationResult) with an empty ``a_intervals``: the arbiter never reads the kept
    controllers' intervals, which were most of the message's bytes. A field copy, not a re-validation."""
    out = object.__new__(type(msg))
    out.__dict__.update(msg.__dict__)
    out.__dict__["a_intervals"] = _NO_INTERVALS
    return out


class NegotiationCore:
    """The service without Zenoh: feed it messages, it calls ``publish(key, NegotiationResult)``."""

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
        # defer: inputs only record and mark their step dirty; flush() then runs each dirty frame's
        # ready pairs in one batch (the service flushes after draining what has queued up, so the
        # pairs completed by several predictions of one frame share a step_batch call)
        self.defer = defer
        self._dirty: dict[tuple[str, str], set[int]] = {}
        self.stage = NegotiationStage(model)
        self.owns = owns
        self.publish = publish
        self.stats = stats
        self.keep_ms = (model.horizon_s + 1.0) * 1000.0
        self.lock = threading.RLock()
        self.pairs: dict[tuple[str, str], tuple[tuple[int, int], ...]] = {}
        # per (run, log): seq -> frame / {track: Prediction} / {track: Plan}, recent only
        self.frames: OrderedDict[tuple[str, str], OrderedDict[int, Any]] = OrderedDict()
        self.preds: dict[tuple[str, str], dict[int, dict[int, Any]]] = {}
        self.plans: dict[tuple[str, str], dict[int, dict[int, Any]]] = {}
        # per (run, log): seq -> {(ego, other): NegotiationResult}, recent only (for repeated frames)
        self.results: dict[tuple[str, str], OrderedDict[int, dict[tuple[int, int], Any]]] = {}

    # -- helpers -----------------------------------------------------------------------------
    def _incr(self, name: str, n: float = 1) -> None:
        if self.stats is not None:
            self.stats.incr(name, n)

    def shard(self, log: str, ego: int, other: int) -> int:
        """The pair's routing shard (its ego's, ``keys.pair_shard``)."""
        from nabrt.common import keys

        return keys.pair_shard(log, ego, other, self.cfg.service.n_shards)

    def _publish_batches(self, rl: tuple[str, str], seq: int, results: dict[tuple[int, int], Any]) -> int:
        """One ``NegotiationBatch`` per owned shard of ``results`` (pairs of step ``seq``); returns how many."""
        from nabrt.common import keys
        from nabrt.common.messages import NegotiationBatch

        by_shard: dict[int, list[Any]] = {}
        for (ego, other), msg in sorted(results.items()):
            sh = self.shard(rl[1], ego, other)
            if self.owns(sh):
                by_shard.setdefault(sh, []).append(msg)
        kept = self.frames.get(rl)
        frame = kept.get(seq) if kept is not None else None
        for sh, msgs in by_shard.items():
            ts = msgs[0].timestamp_ms if frame is None else frame.timestamp_ms
            batch = NegotiationBatch(
                run=rl[0],
                log=rl[1],
                seq=seq,
                timestamp_ms=ts,
                shard=sh,
                n_shards=self.cfg.service.n_shards,
                results=tuple(msgs),
            )
            self.publish(keys.batch("nego", rl[0], sh, rl[1], seq), batch)
        self._incr("batches_published", len(by_shard))
        return len(by_shard)

    def _prune(self, rl: tuple[str, str], now_ms: int) -> None:
        fr = self.frames.get(rl)
        if fr is not None:
            while fr and next(iter(fr.values())).timestamp_ms < now_ms - self.keep_ms:
                fr.popitem(last=False)
        if fr:
            oldest = next(iter(fr))
            for store in (self.preds.get(rl), self.plans.get(rl)):
                if store is None:
                    continue
                for seq in [s for s in store if s < oldest]:
                    del store[seq]
            res = self.results.get(rl)
            while res and next(iter(res)) < oldest:
                res.popitem(last=False)
        while len(self.frames) > _MAX_LOGS:
            old, _ = self.frames.popitem(last=False)
            self.preds.pop(old, None)
            self.plans.pop(old, None)
            self.results.pop(old, None)

    # -- inputs ------------------------------------------------------------------------------
    def on_control(self, msg: Any) -> None:
        rl = (msg.run, msg.log)
        with self.lock:
            if msg.kind == "start" or msg.pairs:
                self.pairs[rl] = tuple((int(e), int(o)) for e, o in msg.pairs)
            if msg.kind == "end":
                self.pairs.pop(rl, None)
                self.frames.pop(rl, None)
                self.preds.pop(rl, None)
                self.plans.pop(rl, None)
                self.results.pop(rl, None)
                self.stage.end_log(msg.log, msg.run)

    def on_frame(self, frame: Any) -> int:
        """Record the frame; run the owned pair-steps whose inputs are complete. Returns how many."""
        rl = (frame.run, frame.log)
        with self.lock:
            fr = self.frames.setdefault(rl, OrderedDict())
            self.frames.move_to_end(rl)
            repeated = frame.seq in fr
            if repeated:
                self._incr("frames_repeated")
            else:
                if fr and frame.timestamp_ms <= next(reversed(fr.values())).timestamp_ms:
                    self._incr("frames_out_of_order")
                fr[frame.seq] = frame
                self.stage.observe(frame)
            self._incr("frames")
            if self.defer:
                if repeated:
                    self._republish(rl, frame.seq)
                self._mark(rl, frame.seq)
                n = 0
            else:
                n = self._run_ready(rl, frame.seq, republish=repeated)
            self._prune(rl, int(frame.timestamp_ms))
            return n

    def on_prediction(self, msg: Any) -> int:
        rl = (msg.run, msg.log)
        with self.lock:
            self.preds.setdefault(rl, {}).setdefault(int(msg.seq), {})[int(msg.track_id)] = msg
            self._incr("predictions")
            return self._mark(rl, int(msg.seq)) if self.defer else self._run_ready(rl, int(msg.seq))

    def on_plan(self, msg: Any) -> int:
        rl = (msg.run, msg.log)
        with self.lock:
            self.plans.setdefault(rl, {}).setdefault(int(msg.seq), {})[int(msg.track_id)] = msg
            self._incr("plans")
            return self._mark(rl, int(msg.seq)) if self.defer else self._run_ready(rl, int(msg.seq))

    # -- work ----------------------------------------------------------------------------------
    def _mark(self, rl: tuple[str, str], seq: int) -> int:
        self._dirty.setdefault(rl, set()).add(seq)
        return 0

    def flush(self) -> int:
        """Deferred mode: run the ready pairs of every dirty step, one batch per frame, in seq order."""
        n = 0
        with self.lock:
            dirty, self._dirty = self._dirty, {}
            for rl, seqs in dirty.items():
                if rl in self.frames:
                    for seq in sorted(seqs):
                        n += self._run_ready(rl, seq)
        return n

    def _results_at(self, rl: tuple[str, str], seq: int) -> dict[tuple[int, int], Any]:
        """The results of step ``seq`` of ``rl`` so far ((ego, other) -> message; empty if none)."""
        res = self.results.get(rl)
        return res.get(seq, {}) if res is not None else {}

    def _republish(self, rl: tuple[str, str], seq: int) -> None:
        n = self._publish_batches(rl, seq, self._results_at(rl, seq))
        if n:
            self._incr("republished", n)

    def _ready(
        self, rl: tuple[str, str], seq: int, only_shards: frozenset[int] | None = None
    ) -> list[tuple[int, int]]:
        frames = self.frames.get(rl)
        frame = frames.get(seq) if frames is not None else None
        pairs = self.pairs.get(rl)
        if frame is None or not pairs:
            return []
        present = {a.track_id for a in frame.agents}
        preds = self.preds.get(rl, {}).get(seq, {})
        plans = self.plans.get(rl, {}).get(seq, {})
        out = []
        for ego, other in pairs:
            # all three inputs are needed: Zenoh does not order a plan before its frame (measured in
            # the stack test: a plan arrived after its frame and prediction), so a step without a
            # plan waits; if none ever comes (an ego at the end of its log), the arbiter's deadline
            # falls back to the prediction-based BRT
            if ego not in present or other not in present or other not in preds or ego not in plans:
                continue
            if (ego, other) in self._results_at(rl, seq):
                continue
            sh = self.shard(rl[1], ego, other)
            if (only_shards is None and self.owns(sh)) or (only_shards is not None and sh in only_shards):
                out.append((ego, other))
        return out

    def _run_ready(
        self,
        rl: tuple[str, str],
        seq: int,
        republish: bool = False,
        only_shards: frozenset[int] | None = None,
        publish: bool = True,
    ) -> int:
        if republish:
            self._republish(rl, seq)
        todo = self._ready(rl, seq, only_shards)
        if not todo:
            return 0
        frame = self.frames[rl][seq]
        t0 = time.perf_counter()
        outs = self.stage.negotiate(
            frame, todo, self.preds.get(rl, {}).get(seq, {}), self.plans.get(rl, {}).get(seq, {})
        )
        self._incr("negotiate_ms", (time.perf_counter() - t0) * 1000.0)
        self._incr("batches")
        fresh: dict[tuple[int, int], Any] = {}
        for (ego, other), (res, msg) in outs.items():
            slim = _without_intervals(msg)
            self.results.setdefault(rl, OrderedDict()).setdefault(seq, {})[(ego, other)] = slim
            fresh[(ego, other)] = slim
            self._incr("results")
            if res.degraded:
                self._incr("degraded")
        if publish:
            self._publish_batches(rl, seq, fresh)
        return len(outs)

    def on_gained(self, shards: frozenset[int]) -> int:
        """Shards newly owned: replay their buffered steps in order (beliefs), publish the latest."""
        if not shards:
            return 0
        n = 0
        with self.lock:
            for rl, fr in list(self.frames.items()):
                seqs = list(fr)
                for i, seq in enumerate(seqs):
                    n += self._run_ready(rl, seq, only_shards=shards, publish=(i == len(seqs) - 1))
        if n:
            self._incr("takeover_steps", n)
        return n

    def buffered(self) -> dict[str, int]:
        with self.lock:
            return {
                "logs": len(self.frames),
                "pairs_with_belief": len(self.stage.pairs),
                "tracks_with_speeds": len(self.stage.history),
                "results_kept": sum(len(v) for r in self.results.values() for v in r.values()),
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
            # only the owned shards' frames, predictions and plans reach this worker (routed keys)
            self.subscribe_control_and_frames(self.core.on_control, self.core.on_frame)
            self.subscribe_batches("pred", self.core.on_prediction, name="predictions")
            self.subscribe_batches("plan", self.core.on_plan, name="plans")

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
