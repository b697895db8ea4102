"""``nabrt serve predictor``: plan batches in, one ``PredictionBatch`` per (run, log, frame, owned shard) out.

Subscribes to every run's control markers (``nabrt/*/control``: a log's end releases its state) and,
for the shards it owns only (rendezvous over the live predictor workers; a shard is its pairs'
ego's, ``keys.ego_shard``), to the replay's ``PlanBatch``es (``nabrt/*/plan/<shard>/**``), never to
frames: a batch carries the shard's present pairs, their cars' states and each car's recent history
(``services/replay/history.py``), so traffic per worker falls as 1/W. For each batch it predicts the
other cars of the shard's pairs and publishes ``nabrt/<run>/pred/<shard>/<log>/<seq>`` (docs/DESIGN.md
§3.2), which only that shard's owners receive.

The core wraps the in-process pipeline's :class:`~services.predictor.logic.PredictionStage`: the
batch's history window is fed into the stage's sample buffer (the samples it does not have yet),
then every batch queued in a burst is predicted in one call (``step_many``: one model forward), so a
log gives the same predictions through either (a stage fed every frame has the same samples in the
window the predictor reads). A track wanted by two shards at one frame is predicted once.

Takeover needs no buffered frames: a shard that moves here gets its batches from then on, and the
replay resends the batches of steps that got no verdict (a resent batch seen before republishes
its predictions, never recomputed). Bad input (undecodable payloads, a batch of a shard not owned,
batches of a log out of order) is counted in ``@nabrt/svc/predictor/<worker>/stats`` and never
affects other tracks.
"""

from __future__ import annotations

import logging
import sys
import threading
import time
from collections import OrderedDict
from collections.abc import Callable
from types import SimpleNamespace
from typing import TYPE_CHECKING, Any

from nabrt.common import keys
from nabrt.common.config import Config
from nabrt.common.identity import run_log_key
from nabrt.common.messages import PlanBatch, Prediction, PredictionBatch, RunControl
from nabrt.services.predictor.logic import PredictionStage, Predictor, TrackBuffer
from nabrt.services.run_linger import RunLinger

if TYPE_CHECKING:
    import zenoh

    from nabrt.common.maps import LaneMap
    from nabrt.common.service import Service


__all__ = ["PredictorCore", "create_service", "feed_track_buffer", "serve"]

_log = logging.getLogger("nabrt.predictor")

_MAX_PUBLISHED = 20_000
#: log time (s) of one log that one stage call may span (a longer burst is split)
SPAN_S = 4.0


def feed_track_buffer(
    buffer: TrackBuffer, key: str, batch: PlanBatch, fed: dict[tuple[str, int], int]
) -> int:
    """Add to ``buffer`` (under ``key``) the samples of ``batch``'s history windows it does not have
    yet and each car's sample at the frame itself (``fed``: the latest sample time given per (key,
    track), kept by the caller). Returns how many samples were added.

    A stage fed this way holds every sample of the window before each frame it predicts, so its
    histories are those of a stage fed every frame (``TrackBuffer.history`` reads only that window).
    The frame's own samples go in here too, not only through the stage's ``observe`` when the batch
    is predicted: a burst feeds all its batches before it predicts any, and a car that skips frames
    in this worker's shards (its pairs' egos owned by another worker meanwhile) brings its later
    samples in through a later batch's window; fed first, they made the buffer refuse the earlier
    frame's own sample (time going backwards), a gap inside that car's history, so the prediction
    depended on the worker count and the burst sizes (k729 file 004 at W = 2: "gap inside the
    history" where the pipeline had none)."""
    n = 0
    ts = batch.timestamp_ms
    lens = batch.hist_len.tolist()
    dts = batch.hist_dt_ms
    st = batch.hist_state
    lo = 0
    for a, k in zip(batch.agents, lens, strict=True):
        hi = lo + k
        fk = (key, a.track_id)
        last = fed.get(fk)
        if k and (last is None or ts + int(dts[hi - 1]) > last):
            rows = st[lo:hi].tolist()
            for dt, (x, y, psi, v) in zip(dts[lo:hi].tolist(), rows, strict=True):
                t = ts + dt
                if last is None or t > last:
                    buffer.add(key, a.track_id, t, x, y, psi, v, a.agent_type)
                    n += 1
        if last is None or ts > last:
            buffer.add(key, a.track_id, ts, a.x_m, a.y_m, a.psi_rad, a.v_mps, a.agent_type)
            n += 1
            fed[fk] = ts
        lo = hi
    return n


class PredictorCore:
    """The service's logic without Zenoh: feed it ``PlanBatch``es, it calls ``publish(key, PredictionBatch)``.

    It wraps a :class:`~services.predictor.logic.PredictionStage` (the in-process pipeline's stage):
    each batch's history window goes into the stage's buffer, and the other cars of the batch's
    pairs are predicted; the core adds what only a sharded worker needs: one ``PredictionBatch`` per
    input batch, a track wanted by several shards at one frame predicted once, a resent batch
    republished, never recomputed. ``defer``: batches only queue until :meth:`flush` (the service
    flushes after each burst, so the burst is one model forward)."""

    def __init__(
        self,
        cfg: Config,
        predictor: Predictor,
        owns: Callable[[int], bool],
        publish: Callable[[str, PredictionBatch], None],
        stats: Any = None,
        lane_maps: dict[str, LaneMap] | LaneMap | None = None,
        *,
        defer: bool = False,
    ) -> None:
        self.cfg = cfg
        self.n_shards = int(cfg.service.n_shards)
        self.predictor = predictor
        self.owns = owns
        self.publish = publish
        self.stats = stats
        self.defer = defer
        # samples are kept SPAN_S beyond the history: one call may predict that much log time of a log
        self.span_ms = SPAN_S * 1000.0
        self.stage = PredictionStage(predictor, lane_maps, run="", keep_s=SPAN_S + 1.0)
        # how far back the stage reads (the batches' windows must cover it)
        self.need_ms = self.stage.history_s * 1000.0 + predictor.dt_s * 250.0
        self.lock = threading.Lock()
        self._queue: list[PlanBatch] = []
        # (run, log, seq, shard) -> the batch published (a resent batch republishes it)
        self.published: OrderedDict[tuple[str, str, int, int], PredictionBatch] = OrderedDict()
        # (run, log, seq) -> {track: Prediction} predicted at that frame (another shard may want it)
        self.preds: OrderedDict[tuple[str, str, int], dict[int, Prediction]] = OrderedDict()
        self.fed: dict[tuple[str, int], int] = {}
        self.latest: dict[tuple[str, str], int] = {}  # (run, log) -> newest seq predicted

    @property
    def buffer(self) -> TrackBuffer:
        """The stage's sample buffer."""
        return self.stage.buffer

    @property
    def lane_maps(self) -> dict[str, LaneMap] | LaneMap | None:
        return self.stage.lane_maps

    def _incr(self, name: str, n: float = 1) -> None:
        if self.stats is not None:
            self.stats.incr(name, n)

    def on_control(self, msg: RunControl) -> None:
        if msg.kind != "end":
            return
        with self.lock:
            self.stage.drop_log(msg.run, msg.log)
            key = run_log_key(msg.run, msg.log)
            for fk in [fk for fk in self.fed if fk[0] == key]:
                del self.fed[fk]
            self.latest.pop((msg.run, msg.log), None)
            for pk in [pk for pk in self.preds if pk[:2] == (msg.run, msg.log)]:
                del self.preds[pk]

    def forget_run(self, run: str) -> int:
        """Drop everything kept of ``run`` (its logs ended a while ago: see ``services/run_linger.py``):
        the batches published (what a resend would republish), predictions, fed marks and buffers.
        Returns the entries dropped."""
        with self.lock:
            logs = {k[1] for k in self.published if k[0] == run} | {k[1] for k in self.preds if k[0] == run}
            logs |= {lg for r, lg in self.latest if r == run}
            n = 0
            for k in [k for k in self.published if k[0] == run]:
                del self.published[k]
                n += 1
            for pk in [pk for pk in self.preds if pk[0] == run]:
                del self.preds[pk]
                n += 1
            for log in logs:
                self.stage.drop_log(run, log)
                self.latest.pop((run, log), None)
                key = run_log_key(run, log)
                for fk in [fk for fk in self.fed if fk[0] == key]:
                    del self.fed[fk]
            return n

    def on_plan_batch(self, batch: PlanBatch) -> int:
        """Queue (``defer``) or predict a batch; returns how many tracks were predicted (0 when queued).
        A batch seen before (a resend) republishes its predictions; one of a shard not owned is dropped."""
        with self.lock:
            self._incr("plan_batches")
            if not self.owns(batch.shard):
                self._incr("batches_not_owned")
                return 0
            if batch.history_ms < self.need_ms:
                self._incr("batches_short_history")  # predicted from what it carries (degraded if too little)
            self._queue.append(batch)
            if self.defer:
                return 0
        return self.flush()

    def flush(self) -> int:
        """Predict every queued batch in one call to the stage (one model forward), publish them in
        arrival order; returns how many tracks were predicted."""
        with self.lock:
            todo, self._queue = self._queue, []
            n = 0
            group: list[PlanBatch] = []
            first_t: dict[tuple[str, str], int] = {}
            for b in todo:
                # the buffer keeps SPAN_S beyond the history: a group never feeds a log's samples
                # further ahead than that of its first frame (which would push that frame's out)
                t0 = first_t.setdefault((b.run, b.log), b.timestamp_ms)
                if b.timestamp_ms - t0 > self.span_ms:
                    n += self._predict_group(group)
                    group, first_t = [], {(b.run, b.log): b.timestamp_ms}
                group.append(b)
            if group:
                n += self._predict_group(group)
            while len(self.published) > _MAX_PUBLISHED:
                self.published.popitem(last=False)
            while len(self.preds) > _MAX_PUBLISHED:
                self.preds.popitem(last=False)
            return n

    def _predict_group(self, todo: list[PlanBatch]) -> int:
        items: list[tuple[Any, list[int]]] = []
        plan: list[PlanBatch] = []  # the batches to compute, in items' order
        wanted: dict[tuple[str, str, int], set[int]] = {}
        for b in todo:
            old = self.published.get((b.run, b.log, b.seq, b.shard))
            if old is not None:
                self.publish(keys.batch("pred", b.run, b.shard, b.log, b.seq), old)
                self._incr("republished")
                continue
            if b.seq < self.latest.get((b.run, b.log), -1):
                self._incr("batches_out_of_order")
            key = run_log_key(b.run, b.log)
            self._incr("samples_fed", feed_track_buffer(self.stage.buffer, key, b, self.fed))
            fk = (b.run, b.log, b.seq)
            have = self.preds.get(fk, {})
            seen = wanted.setdefault(fk, set())
            tracks = sorted({o for _, o in b.pairs} - have.keys() - seen)
            seen.update(tracks)
            frame = SimpleNamespace(
                run=b.run, log=b.log, seq=b.seq, timestamp_ms=b.timestamp_ms, agents=b.agents
            )
            plan.append(b)
            items.append((frame, tracks))
        if not items:
            return 0
        t0 = time.perf_counter()
        outs = self._step_many(items)
        self._incr("predict_ms", (time.perf_counter() - t0) * 1000.0)
        n = 0
        for b, got in zip(plan, outs, strict=True):
            if got:
                self.preds.setdefault((b.run, b.log, b.seq), {}).update(got)
                n += len(got)
                self._incr("degraded", sum(1 for m in got.values() if m.degraded))
        if n:
            self._incr("batches")
            self._incr("predictions", n)
        for b in plan:
            have = self.preds.get((b.run, b.log, b.seq), {})
            others = sorted({o for _, o in b.pairs})
            out = PredictionBatch(
                run=b.run,
                log=b.log,
                seq=b.seq,
                timestamp_ms=b.timestamp_ms,
                shard=b.shard,
                n_shards=self.n_shards,
                predictions=tuple(have[t] for t in others if t in have),
            )
            self.publish(keys.batch("pred", b.run, b.shard, b.log, b.seq), out)
            self.published[(b.run, b.log, b.seq, b.shard)] = out
            self._incr("prediction_batches")
            rl = (b.run, b.log)
            self.latest[rl] = max(self.latest.get(rl, -1), b.seq)
        return n

    def _step_many(self, items: list[tuple[Any, list[int]]]) -> list[dict[int, Any]]:
        step_many = getattr(self.stage, "step_many", None)
        if step_many is not None:
            return list(step_many(items))
        return [self.stage.step(f, ts) for f, ts in items]

    def on_gained(self, shards: frozenset[int]) -> int:
        """Shards newly owned: nothing to recompute here (their batches carry their histories; the
        replay resends the batches of steps without a verdict)."""
        return 0


def create_service(
    cfg: Config,
    worker: str | None = None,
    session: zenoh.Session | None = None,
    predictor: Predictor | None = None,
    lane_maps: dict[str, LaneMap] | LaneMap | None = None,
) -> Service:
    """The predictor as a ``common.service.Service`` (start/stop, or ``run_forever``)."""
    import torch

    from nabrt.common.service import CoreService

    torch.set_num_threads(1)
    pred = predictor or Predictor.load(None, cfg)
    if lane_maps is None:
        from nabrt.services.predictor.logic import lane_maps_from_config

        lane_maps = lane_maps_from_config(cfg)

    class _Svc(CoreService):
        core: PredictorCore

        def setup(self) -> None:
            self.core = PredictorCore(
                self.cfg, pred, self.owns, self.publish_output, self.stats, lane_maps, defer=True
            )
            # queued: inference runs on the service's work thread, never on Zenoh's receive path; only
            # the owned shards' plan batches reach this worker (no frames: the batches carry histories)
            # a run's published batches leave memory once its logs ended and no input came a while
            self.linger = RunLinger()
            self._next_forget = time.monotonic() + 1.0
            self.subscribe_control(self._on_control)
            self.subscribe_batches("plan", on_batch=self._on_plan_batch, name="plans")

        def _on_control(self, msg: RunControl) -> None:
            self.linger.control(msg.run, msg.log, msg.kind)
            self.core.on_control(msg)

        def _on_plan_batch(self, batch: PlanBatch) -> int:
            self.linger.touch(batch.run)
            return self.core.on_plan_batch(batch)

        def after_queued_batch(self) -> None:
            self.core.flush()  # every batch of the burst in one model forward
            if time.monotonic() >= self._next_forget:  # on the work thread: no input is in flight
                self._next_forget = time.monotonic() + 1.0
                for run in self.linger.due():
                    self.core.forget_run(run)
                    self.linger.forget(run)
                    self.stats.incr("runs_forgotten")

        def extra_stats(self) -> dict[str, Any]:
            return {
                "model_version": pred.model_version,
                "margin_version": pred.margin_version,
                "tracks_buffered": len(self.core.buffer) if hasattr(self, "core") else 0,
                "published_batches": len(self.core.published) if hasattr(self, "core") else 0,
                "py_blocks": sys.getallocatedblocks(),  # the Python heap (RSS beside it: native)
            }

    return _Svc(cfg, "predictor", worker, session=session)


def serve(cfg: Config, worker: str | None = None) -> int:
    """Run one predictor worker until SIGINT/SIGTERM (``nabrt serve predictor``)."""
    return create_service(cfg, worker).run_forever()
