"""``nabrt serve predictor``: frames in, one ``PredictionBatch`` per (run, log, frame, owned shard) out.

Subscribes to every run's control markers and frames (``nabrt/*/control``, ``nabrt/*/frames/**``:
every worker buffers the tracks' histories, so a shard that moves here has them). A shard is its
pairs' ego's (``keys.ego_shard``); for each frame it predicts, in one call, the other cars of the
owned shards' pairs present with their ego, and publishes per shard
``nabrt/<run>/pred/<shard>/<log>/<seq>`` (docs/DESIGN.md §3.2), which only that shard's owners receive.

The core wraps the in-process pipeline's :class:`~services.predictor.logic.PredictionStage`
(``observe`` → ``predict_frame`` → ``message``), so a log gives the same predictions through either.

Takeover: the last frames of each log are kept for ``timeouts.prediction_ms``; when this worker gains
shards, the tracks of those shards are predicted for the kept frames at once, so an arbiter still
waiting for them gets them. Bad input (undecodable payloads, time going backwards, non-finite values)
is counted in ``@nabrt/svc/predictor/<worker>/stats`` and never affects other tracks; a bad history
gives a degraded prediction with the full bound.
"""

from __future__ import annotations

import logging
import threading
import time
from collections import OrderedDict, deque
from collections.abc import Callable
from typing import TYPE_CHECKING, Any

from nabrt.common import keys
from nabrt.common.config import Config
from nabrt.common.messages import Frame, PredictionBatch, RunControl
from nabrt.services.predictor.logic import PredictionStage, Predictor, TrackBuffer

if TYPE_CHECKING:
    import zenoh

    from nabrt.common.maps import LaneMap
    from nabrt.common.service import Service


__all__ = ["PredictorCore", "create_service", "serve"]

_log = logging.getLogger("nabrt.predictor")


class PredictorCore:
    """The service's logic without Zenoh: feed it messages, it calls ``publish(key, PredictionBatch)``.

    It wraps a :class:`~services.predictor.logic.PredictionStage` (the in-process pipeline's
    stage): the stage buffers every agent of the frames it gets and predicts; the core adds what only
    a sharded worker needs: per owned shard (``keys.ego_shard``: the shard of the pairs' egos) the
    other cars of its pairs present at the frame, predicted once per frame however many shards want
    them, one ``PredictionBatch`` per shard; the recent frames for a takeover; a resent frame gets
    its batches again, never recomputed."""

    def __init__(
        self,
        cfg: Config,
        predictor: Predictor,
        owns: Callable[[int], bool],
        publish: Callable[[str, PredictionBatch], None],
        stats: Any = None,
        lane_maps: dict[str, LaneMap] | LaneMap | None = None,
    ) -> None:
        self.cfg = cfg
        self.n_shards = int(cfg.service.n_shards)
        self.predictor = predictor
        self.owns = owns
        self.publish = publish
        self.stats = stats
        self.keep_recent_s = max(0.5, cfg.timeouts.prediction_ms / 1000.0)
        # samples are kept long enough for the oldest kept frame's history (a takeover predicts it)
        self.stage = PredictionStage(predictor, lane_maps, run="", keep_s=max(2.0, self.keep_recent_s + 1.0))
        # (run, log) -> ego -> (shard, others of the ego's pairs)
        self.egos: dict[tuple[str, str], dict[int, tuple[int, tuple[int, ...]]]] = {}
        self.recent: OrderedDict[tuple[str, str], deque[tuple[float, Frame]]] = OrderedDict()
        self.lock = threading.Lock()
        # (run, log, seq, shard) -> the batch published (a resent frame republishes it)
        self.published: OrderedDict[tuple[str, str, int, int], PredictionBatch] = OrderedDict()
        self.seen: OrderedDict[tuple[str, str, int], None] = OrderedDict()

    @property
    def buffer(self) -> TrackBuffer:
        """The stage's sample buffer (every agent of every (run, log))."""
        return self.stage.buffer

    @property
    def lane_maps(self) -> dict[str, LaneMap] | LaneMap | None:
        return self.stage.lane_maps

    def _incr(self, name: str, n: float = 1) -> None:
        if self.stats is not None:
            self.stats.incr(name, n)

    def on_control(self, msg: RunControl) -> None:
        rl = (msg.run, msg.log)
        late: list[Frame] = []
        with self.lock:
            if msg.kind == "start" or (msg.pairs and rl not in self.egos):
                fresh = rl not in self.egos
                by_ego: dict[int, list[int]] = {}
                for e, o in msg.pairs:
                    by_ego.setdefault(int(e), []).append(int(o))
                self.egos[rl] = {
                    e: (keys.ego_shard(msg.log, e, self.n_shards), tuple(os)) for e, os in by_ego.items()
                }
                if fresh:  # frames that came before the pair list: predict them now
                    late = [f for _, f in self.recent.get(rl, ())]
            if msg.kind == "end":
                self.egos.pop(rl, None)
                self.stage.drop_log(msg.run, msg.log)
                self.recent.pop(rl, None)
        for f in late:
            with self.lock:
                self._predict(f, self._wanted(f))

    def _wanted(self, frame: Frame, only_shards: frozenset[int] | None = None) -> dict[int, list[int]]:
        """Owned (or ``only_shards``) shard -> the others of its pairs with both cars in the frame."""
        egos = self.egos.get((frame.run, frame.log))
        if not egos:
            return {}
        present = {a.track_id for a in frame.agents}
        out: dict[int, list[int]] = {}
        for e in present:
            ent = egos.get(e)
            if ent is None:
                continue
            shard, others = ent
            if not (self.owns(shard) if only_shards is None else shard in only_shards):
                continue
            want = [o for o in others if o in present]
            if want:
                out.setdefault(shard, []).extend(want)
        return out

    def _predict(self, frame: Frame, wanted: dict[int, list[int]]) -> int:
        todo = {
            sh: ts for sh, ts in wanted.items() if (frame.run, frame.log, frame.seq, sh) not in self.published
        }
        if not todo:
            return 0
        tracks = sorted({t for ts in todo.values() for t in ts})
        t0 = time.perf_counter()
        outs = self.stage.predict_frame(frame, tracks)
        self._incr("predict_ms", (time.perf_counter() - t0) * 1000.0)
        self._incr("batches")
        msgs = {t: self.stage.message(out, frame) for t, out in zip(tracks, outs, strict=True)}
        self._incr("predictions", len(msgs))
        self._incr("degraded", sum(1 for o in outs if o.degraded))
        for shard, ts in sorted(todo.items()):
            batch = PredictionBatch(
                run=frame.run,
                log=frame.log,
                seq=frame.seq,
                timestamp_ms=frame.timestamp_ms,
                shard=shard,
                n_shards=self.n_shards,
                predictions=tuple(msgs[t] for t in sorted(set(ts))),
            )
            self.publish(keys.batch("pred", frame.run, shard, frame.log, frame.seq), batch)
            self.published[(frame.run, frame.log, frame.seq, shard)] = batch
            self._incr("prediction_batches")
        while len(self.published) > 20_000:
            self.published.popitem(last=False)
        return len(tracks)

    def on_frame(self, frame: Frame) -> int:
        """Buffer the frame's agents; predict and publish the owned shards' batches. Returns how many
        tracks were predicted. A frame seen before (a resend) republishes its batches."""
        now = time.monotonic()
        rl = (frame.run, frame.log)
        with self.lock:
            self._incr("frames")
            if (frame.run, frame.log, frame.seq) in self.seen:
                self._incr("frames_repeated")
                for (run, log, seq, shard), batch in list(self.published.items()):
                    if (run, log, seq) == (frame.run, frame.log, frame.seq) and self.owns(shard):
                        self.publish(keys.batch("pred", run, shard, log, seq), batch)
                        self._incr("republished")
                return self._predict(frame, self._wanted(frame))
            self.seen[(frame.run, frame.log, frame.seq)] = None
            while len(self.seen) > 100_000:
                self.seen.popitem(last=False)
            rejected = self.stage.observe(frame)
            if rejected:
                self._incr("samples_time_backwards", rejected)
            rec = self.recent.setdefault(rl, deque())
            rec.append((now, frame))
            while rec and rec[0][0] < now - self.keep_recent_s:
                rec.popleft()
            while len(self.recent) > 256:
                self.recent.popitem(last=False)
            return self._predict(frame, self._wanted(frame))

    def on_gained(self, shards: frozenset[int]) -> int:
        """Shards newly owned: predict their tracks for the recently kept frames."""
        if not shards:
            return 0
        n = 0
        with self.lock:
            for rec in list(self.recent.values()):
                for _, frame in list(rec):
                    n += self._predict(frame, self._wanted(frame, only_shards=shards))
        if n:
            self._incr("takeover_predictions", n)
        return n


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
            self.core = PredictorCore(self.cfg, pred, self.owns, self.publish_output, self.stats, lane_maps)
            # queued: inference runs on the service's work thread, never on Zenoh's receive path
            self.subscribe_control_and_frames(self.core.on_control, self.core.on_frame)

        def extra_stats(self) -> dict[str, Any]:
            return {
                "model_version": pred.model_version,
                "margin_version": pred.margin_version,
                "tracks_buffered": len(self.core.buffer) if hasattr(self, "core") else 0,
            }

    return _Svc(cfg, "predictor", worker, session=session)


def serve(cfg: Config, worker: str | None = None) -> int:
    """Run one predictor worker until SIGINT/SIGTERM (``nabrt serve predictor``)."""
    return create_service(cfg, worker).run_forever()
