"""``nabrt serve predictor``: frames in, ``Prediction`` messages out, per owned track shard.

Subscribes to every run's control markers and frames (``nabrt/*/control``, ``nabrt/*/frames/*``).
Every worker buffers every agent's recent samples (so a track's history is there the moment its
shard moves to this worker); for each frame it predicts, in one batch, the tracks whose virtual shard
(crc32 of ``keys.track_key(log, track)``) it owns among the run's pairs' "other" cars (or every
vehicle of the frame while the run's pair list is not known), and publishes each on
``nabrt/<run>/pred/<shard>/<log>/<track>`` (docs/DESIGN.md §3.2).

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
from nabrt.common.messages import Frame, Prediction, RunControl
from nabrt.services.predictor.logic import PredictionStage, Predictor, TrackBuffer

if TYPE_CHECKING:
    import zenoh

    from nabrt.common.maps import LaneMap
    from nabrt.common.service import Service


__all__ = ["PredictorCore", "create_service", "serve"]

_log = logging.getLogger("nabrt.predictor")


class PredictorCore:
    """The service's logic without Zenoh: feed it messages, it calls ``publish(key, Prediction)``.

    It wraps a :class:`~services.predictor.logic.PredictionStage` (the in-process pipeline's
    stage): the stage buffers every agent and predicts; the core adds what only a sharded worker
    needs (which tracks it owns, the recent frames for a takeover, nothing published twice)."""

    def __init__(
        self,
        cfg: Config,
        predictor: Predictor,
        owns: Callable[[int], bool],
        publish: Callable[[str, Prediction], None],
        stats: Any = None,
        lane_maps: dict[str, LaneMap] | LaneMap | None = None,
    ) -> None:
        from nabrt.common.logs import VEHICLE_TYPES

        self.cfg = cfg
        self.predictor = predictor
        self.owns = owns
        self.publish = publish
        self.stats = stats
        self.vehicle_types = VEHICLE_TYPES
        self.keep_recent_s = max(0.5, cfg.timeouts.prediction_ms / 1000.0)
        # samples are kept long enough for the oldest kept frame's history (a takeover predicts it)
        self.stage = PredictionStage(predictor, lane_maps, run="", keep_s=max(2.0, self.keep_recent_s + 1.0))
        self.others: dict[tuple[str, str], frozenset[int]] = {}
        self.recent: OrderedDict[tuple[str, str], deque[tuple[float, Frame]]] = OrderedDict()
        self.lock = threading.Lock()
        self.published: OrderedDict[tuple[str, str, int, int], None] = OrderedDict()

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
        with self.lock:
            if msg.kind == "start" or msg.pairs:
                self.others[(msg.run, msg.log)] = frozenset(int(o) for _, o in msg.pairs)
            if msg.kind == "end":
                self.others.pop((msg.run, msg.log), None)
                self.stage.drop_log(msg.run, msg.log)
                self.recent.pop((msg.run, msg.log), None)

    def _wanted(self, frame: Frame, only_shards: frozenset[int] | None = None) -> list[tuple[int, int]]:
        others = self.others.get((frame.run, frame.log))
        out = []
        for a in frame.agents:
            if others is not None:
                if a.track_id not in others:
                    continue
            elif a.agent_type not in self.vehicle_types:
                continue
            shard = keys.shard_of(keys.track_key(frame.log, a.track_id), self.cfg.service.n_shards)
            if self.owns(shard) if only_shards is None else shard in only_shards:
                out.append((a.track_id, shard))
        return out

    def _predict(self, frame: Frame, wanted: list[tuple[int, int]]) -> int:
        todo = [(t, sh) for t, sh in wanted if (frame.run, frame.log, t, frame.seq) not in self.published]
        if not todo:
            return 0
        t0 = time.perf_counter()
        outs = self.stage.predict_frame(frame, [t for t, _ in todo])
        self._incr("predict_ms", (time.perf_counter() - t0) * 1000.0)
        self._incr("batches")
        for (track, shard), out in zip(todo, outs, strict=True):
            self.publish(keys.pred(frame.run, shard, frame.log, track), self.stage.message(out, frame))
            self.published[(frame.run, frame.log, track, frame.seq)] = None
            self._incr("predictions")
            if out.degraded:
                self._incr("degraded")
        while len(self.published) > 200_000:
            self.published.popitem(last=False)
        return len(outs)

    def on_frame(self, frame: Frame) -> int:
        """Buffer the frame's agents; predict and publish the owned tracks. Returns how many."""
        now = time.monotonic()
        with self.lock:
            rejected = self.stage.observe(frame)
            if rejected:
                self._incr("samples_time_backwards", rejected)
            rec = self.recent.setdefault((frame.run, frame.log), deque())
            rec.append((now, frame))
            while rec and rec[0][0] < now - self.keep_recent_s:
                rec.popleft()
            while len(self.recent) > 256:
                self.recent.popitem(last=False)
            self._incr("frames")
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
