"""The arbiter's scheduling, without Zenoh: pending steps, deadlines, handover, pruning.

:class:`ArbiterCore` holds every run's recent frames, predictions and negotiation results and the
*pending steps* of the pairs this worker owns; the shell (``services/arbiter/service.py``) feeds it
the messages it receives, the live arbiter workers and a clock tick, and it publishes verdicts
through the callable it was given. Nothing here touches the network: tests drive it with plain
messages and a fake clock.

* A frame makes one pending step per pair of the run's pair list whose two tracks it contains and
  whose virtual shard (crc32 of ``keys.pair_key``) this worker owns (rendezvous over the live
  workers, ``keys.owned_shards``). Frames that come before the run's pair list wait (``early``).
* A step is *ready* when its prediction and negotiation result are there, or when their deadlines
  pass: ``timeouts.prediction_ms`` from the frame's arrival, ``timeouts.negotiation_ms`` from the
  prediction's. A stage that is behind this step but still progressing extends the deadline; a stage
  with no live worker is not waited for. The fail-safe rules (``logic.Arbiter``) then degrade what is
  missing. Ready steps are decided in batches (at most ``service.max_batch // 3`` steps), with one
  lookup call.
* Pacing (``RunControl.pacing``, per run and log): ``realtime`` as above; ``offline`` (a replay at
  ``--speed max``, paced by the replay's window instead of the clock) has no deadlines while the
  stage has a live worker, so a slow stage never turns into a fail-safe verdict and the same log
  gives the same verdicts at any load. The safety nets stay: a stage with no live worker is not
  waited for (degrades at once), the replay resends what gets no verdict and gives up after
  ``max_resends``, and a failed lookup is retried ``OFFLINE_LOOKUP_TRIES`` times before its steps
  fail safe.
* Handover: when the live set changes, the unverified buffered steps of newly owned shards are
  recomputed; pending steps of lost shards are watched until someone's verdict is seen, and decided
  here if none comes within the grace (prediction + negotiation + lookup timeouts).
* Pruning: frames older than ``service.frame_buffer_s`` (beyond the newest 512) are dropped with
  their inputs, unless some of their steps are still unverified (up to 50 000 frames per log).
* Bad input (time going backwards, stale frames, unknown pairs or tracks) raises :class:`Rejected`
  and is counted; it never affects other pairs.
"""

from __future__ import annotations

import heapq
import logging
import threading
import time
from collections import OrderedDict
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any, Protocol

from nabrt.common import keys
from nabrt.common.config import Config
from nabrt.common.identity import pair_id
from nabrt.common.messages import (
    Frame,
    MessageError,
    NegotiationResult,
    PlanBatch,
    Prediction,
    RunControl,
    Verdict,
)
from nabrt.services.arbiter.logic import Arbiter, LookupFn, PairStep, step_inputs, to_verdict

__all__ = ["ArbiterCore", "PendingStep", "Publish", "Rejected", "RunState", "StatsSink"]

_log = logging.getLogger("nabrt.arbiter")

_MIN_FRAMES_KEPT = 512
_MAX_FRAMES_KEPT = 50_000  # per log: beyond this even frames with unverified steps are dropped
#: offline pacing: a batch whose lookup failed is tried this many times in all before failing safe
OFFLINE_LOOKUP_TRIES = 5
#: offline pacing: seconds between two tries of a failed lookup
OFFLINE_LOOKUP_RETRY_S = 0.5

#: ``publish(run, shard, verdict)``: send one verdict (the shell puts it on ``keys.verdict``).
Publish = Callable[[str, int, Verdict], None]


class StatsSink(Protocol):
    """What the core counts into (``zenoh_runtime.Stats`` in the service)."""

    def incr(self, name: str, n: float = 1) -> None: ...

    def set(self, name: str, value: float) -> None: ...

    def record(self, endpoint: str, elapsed_s: float, error: str | None = None) -> None: ...


class Rejected(MessageError):
    """Input that decodes but cannot be used (stale, time going backwards, unknown pair)."""


@dataclass
class PendingStep:
    log: str
    ego: int
    other: int
    seq: int
    arrived_s: float
    pred_deadline_s: float
    nego_deadline_s: float | None = None  # set once the prediction arrived
    pred_at_s: float | None = None
    nego_at_s: float | None = None
    offline: bool = False  # the log's pacing is offline: no deadlines while the stage is alive
    lookup_tries: int = 0  # failed lookups so far (offline retries)
    retry_at_s: float = 0.0  # offline: not before this time (after a failed lookup)


@dataclass
class RunState:
    pairs: dict[str, tuple[tuple[int, int], ...]] = field(default_factory=dict)
    frames: dict[str, OrderedDict[int, Frame]] = field(default_factory=dict)
    arrived: dict[tuple[str, int], float] = field(default_factory=dict)
    last_t_ms: dict[str, int] = field(default_factory=dict)
    preds: dict[tuple[str, int, int], Prediction] = field(default_factory=dict)  # (log, track, seq)
    # (log, ego, other, seq)
    negos: dict[tuple[str, int, int, int], NegotiationResult] = field(default_factory=dict)
    verified: set[tuple[str, int, int, int]] = field(default_factory=set)
    unverified: dict[tuple[str, int], int] = field(default_factory=dict)  # (log, seq) → steps left
    early: dict[str, list[Any]] = field(default_factory=dict)  # frames / plan batches before the pair list
    # from plan batches (each carries one shard's pairs and cars): (log, seq) → the shards seen and
    # their present pairs (the frame kept holds the cars of those shards only)
    shards_at: dict[tuple[str, int], set[int]] = field(default_factory=dict)
    step_pairs: dict[tuple[str, int], set[tuple[int, int]]] = field(default_factory=dict)
    by_ego: dict[str, dict[int, tuple[int, ...]]] = field(default_factory=dict)  # log → ego → others
    by_other: dict[str, dict[int, tuple[int, ...]]] = field(default_factory=dict)  # log → other → egos
    pairset: dict[str, frozenset[tuple[int, int]]] = field(default_factory=dict)
    offline: set[str] = field(default_factory=set)  # logs whose pacing is offline
    # log → seq → the keys of preds, negos and verified at that seq, and log → a heap of those seqs:
    # pruning a log's old frames then touches only their keys, not every key of every log of the run
    seq_keys: dict[str, dict[int, list[tuple[int, tuple]]]] = field(default_factory=dict)
    seq_heap: dict[str, list[int]] = field(default_factory=dict)

    def _index(self, log: str, seq: int, kind: int, key: tuple) -> None:
        by_seq = self.seq_keys.get(log)
        if by_seq is None:
            by_seq = self.seq_keys[log] = {}
        bucket = by_seq.get(seq)
        if bucket is None:
            bucket = by_seq[seq] = []
            heapq.heappush(self.seq_heap.setdefault(log, []), seq)
        bucket.append((kind, key))

    def add_pred(self, msg: Prediction) -> None:
        key = (msg.log, msg.track_id, msg.seq)
        if key not in self.preds:
            self._index(msg.log, msg.seq, 0, key)
        self.preds[key] = msg

    def add_nego(self, msg: NegotiationResult) -> None:
        key = (msg.log, msg.ego, msg.other, msg.seq)
        if key not in self.negos:
            self._index(msg.log, msg.seq, 1, key)
        self.negos[key] = msg

    def add_verified(self, key: tuple[str, int, int, int]) -> None:
        self.verified.add(key)
        self._index(key[0], key[3], 2, key)

    def drop_upto(self, log: str, cut: int) -> None:
        """Forget the predictions, negotiation results and verified marks of ``log`` at seqs <= ``cut``."""
        heap = self.seq_heap.get(log)
        by_seq = self.seq_keys.get(log)
        if not heap or by_seq is None:
            return
        while heap and heap[0] <= cut:
            bucket = by_seq.pop(heapq.heappop(heap), None)
            for kind, key in bucket or ():
                if kind == 0:
                    self.preds.pop(key, None)
                elif kind == 1:
                    self.negos.pop(key, None)
                else:
                    self.verified.discard(key)

    def set_pairs(self, log: str, pairs: tuple[tuple[int, int], ...]) -> None:
        self.pairs[log] = pairs
        be: dict[int, list[int]] = {}
        bo: dict[int, list[int]] = {}
        for e, o in pairs:
            be.setdefault(e, []).append(o)
            bo.setdefault(o, []).append(e)
        self.by_ego[log] = {k: tuple(v) for k, v in be.items()}
        self.by_other[log] = {k: tuple(v) for k, v in bo.items()}
        self.pairset[log] = frozenset(pairs)

    def frame(self, log: str, seq: int) -> Frame | None:
        """The frame ``seq`` of ``log`` if it is still kept."""
        frames = self.frames.get(log)
        return frames.get(seq) if frames is not None else None

    def present_at(self, frame: Frame) -> list[tuple[int, int]]:
        """The pairs of a kept frame: those its plan batches carried, else those of the pair list whose
        two tracks it holds."""
        sp = self.step_pairs.get((frame.log, frame.seq))
        if sp is not None:
            return list(sp)
        return self.present(frame.log, {a.track_id for a in frame.agents})

    def present(self, log: str, ids: set[int]) -> list[tuple[int, int]]:
        """The run's pairs of ``log`` whose two tracks are both in ``ids`` (pair list order not kept)."""
        be = self.by_ego.get(log)
        if not be:
            return []
        return [(e, o) for e in ids if e in be for o in be[e] if o in ids]


class ArbiterCore:
    """All of the arbiter's state and decisions, driven by the shell's callbacks (or by tests).

    ``lookup`` is the BRT lookup callable (``BRTSet.lookup``'s contract), ``publish(run, shard,
    verdict)`` sends a verdict, ``stats`` counts what happens. ``stage_alive`` maps "predictor" and
    "negotiation" to a callable telling whether any worker of that stage is alive (absent: alive).
    ``clock`` gives monotonic seconds (deadlines, arrival times, the latencies in the verdicts).
    """

    def __init__(
        self,
        cfg: Config,
        worker: str,
        lookup: LookupFn,
        publish: Publish,
        stats: StatsSink,
        arbiter: Arbiter | None = None,
        stage_alive: Mapping[str, Callable[[], bool]] | None = None,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.cfg = cfg
        self.worker = worker
        self.lookup = lookup
        self.publish = publish  # publish(run, shard, verdict) -> None
        self.stats = stats
        self.clock = clock
        self.arbiter = arbiter or Arbiter(cfg)
        self.n_shards = int(cfg.service.n_shards)
        self.pred_timeout_s = cfg.timeouts.prediction_ms / 1000.0
        self.nego_timeout_s = cfg.timeouts.negotiation_ms / 1000.0
        self.runs: OrderedDict[str, RunState] = OrderedDict()
        self.pending: dict[tuple[str, str, int, int, int], PendingStep] = {}
        self._ready_keys: set[tuple] = set()
        # "predictor"/"negotiation" → callable telling whether any worker of that stage is alive:
        # with none alive there is nothing to wait for, and the step degrades at once.
        self.stage_alive: Mapping[str, Callable[[], bool]] = stage_alive or {}
        self._next_scan_s = 0.0
        # (run, log) → (monotonic time of the latest arrival, highest seq seen): a stage that is
        # behind but progressing is waited for; one that stopped is not (its deadline runs out).
        self._pred_progress: dict[tuple[str, str], tuple[float, int]] = {}
        self._nego_progress: dict[tuple[str, str], tuple[float, int]] = {}
        self.workers: frozenset[str] = frozenset({worker})
        self.owned: frozenset[int] = self._owned(self.workers)
        self.lock = threading.RLock()
        self.wake = threading.Event()
        self.max_steps_per_batch = max(1, int(cfg.service.max_batch) // 3)
        self._shard_cache: dict[tuple[str, int, int], int] = {}
        # Steps of shards this worker lost while they were pending: the new owner may lack their
        # frame (it was disconnected when the frame went out, which is why its shards had moved
        # here), so they are watched until a verdict is seen, and decided here if none comes
        # within the handover grace. key -> (pending step, monotonic deadline)
        self.handed_over: dict[tuple[str, str, int, int, int], tuple[PendingStep, float]] = {}
        self.handover_s = (
            cfg.timeouts.prediction_ms + cfg.timeouts.negotiation_ms + cfg.timeouts.lookup_ms
        ) / 1000.0

    def _alive(self, stage: str) -> bool:
        """Whether any worker of ``stage`` is alive (a stage nobody reports on counts as alive)."""
        probe = self.stage_alive.get(stage)
        return True if probe is None else bool(probe())

    @staticmethod
    def _mark_verified(rs: RunState, log: str, ego: int, other: int, seq: int) -> None:
        key = (log, ego, other, seq)
        if key not in rs.verified:
            rs.add_verified(key)
            if (log, seq) in rs.unverified:
                rs.unverified[(log, seq)] -= 1

    # -- ownership ----------------------------------------------------------------------------
    def _owned(self, workers: frozenset[str]) -> frozenset[int]:
        return keys.owned_shards(self.worker, workers, self.n_shards)

    def shard(self, log: str, ego: int, other: int) -> int:
        k = (log, ego, other)
        s = self._shard_cache.get(k)
        if s is None:
            s = self._shard_cache[k] = keys.pair_shard(log, ego, other, self.n_shards)
        return s

    def on_workers(self, workers: frozenset[str]) -> None:
        """Live set changed: recompute ownership; take over unverified buffered steps of new shards."""
        workers = frozenset(workers) | {self.worker}
        with self.lock:
            old = self.owned
            self.workers = workers
            self.owned = self._owned(workers)
            gained = self.owned - old
            lost = old - self.owned
            now = self.clock()
            moved = [k for k, p in self.pending.items() if self.shard(p.log, p.ego, p.other) in lost]
            for key in moved:
                p = self.pending.pop(key)
                # the new owner has until the step's own deadlines (from its arrival) plus the
                # grace; a verdict from anyone before then ends the watch
                self.handed_over[key] = (p, max(now, p.arrived_s) + self.handover_s)
            back = [k for k in self.handed_over if self.shard(k[1], k[2], k[3]) in gained]
            for key in back:
                p, _ = self.handed_over.pop(key)
                self.pending.setdefault(key, p)
            if moved:
                self.stats.incr("pending_handed_over", len(moved))
                _log.info(
                    "%s lost %d shards: watching %d pending steps until their verdicts are seen",
                    self.worker,
                    len(lost),
                    len(moved),
                )
            self.stats.incr("workers_changes")
            n = 0
            if gained:
                for run, rs in self.runs.items():
                    for frames in rs.frames.values():
                        for frame in frames.values():
                            n += self._add_pending(run, rs, frame, now, only=gained)
            self.stats.set("arbiter_workers", len(workers))
            self.stats.set("owned_shards", len(self.owned))
            if n:
                self.stats.incr("takeover_steps", n)
                _log.info(
                    "%s took over %d shards, recomputing %d unverified steps", self.worker, len(gained), n
                )
        self.wake.set()

    # -- inputs -------------------------------------------------------------------------------
    def _run(self, run: str) -> RunState:
        rs = self.runs.get(run)
        if rs is None:
            rs = self.runs[run] = RunState()
            while len(self.runs) > 32:
                self.runs.popitem(last=False)
        return rs

    def on_control(self, msg: RunControl) -> None:
        with self.lock:
            rs = self._run(msg.run)
            # start and end markers of one replay carry the same pacing
            if getattr(msg, "pacing", "realtime") == "offline":
                rs.offline.add(msg.log)
            else:
                rs.offline.discard(msg.log)
            for k, p in self.pending.items():
                if k[0] == msg.run and k[1] == msg.log:
                    p.offline = msg.log in rs.offline
            if msg.kind == "start" or (msg.pairs and msg.log not in rs.pairs):
                rs.set_pairs(msg.log, tuple((int(e), int(o)) for e, o in msg.pairs))
                early = rs.early.pop(msg.log, [])
            else:
                early = []
        for f in early:
            if isinstance(f, PlanBatch):
                self.on_plan_batch(f)
            else:
                self.on_frame(f)

    def on_plan_batch(self, batch: PlanBatch) -> None:
        """One shard's view of a frame (what the shell receives instead of frames): its present
        pairs become pending steps here (those of owned shards), with the states of their cars. A
        shard's batch seen before is a resend: its steps are recomputed even if thought done."""
        now = self.clock()
        with self.lock:
            rs = self._run(batch.run)
            log, seq = batch.log, batch.seq
            if log not in rs.pairs:
                early = rs.early.setdefault(log, [])
                if len(early) < 10_000:
                    early.append(batch)
                self.stats.incr("frames_before_pairs")
                return
            frames = rs.frames.setdefault(log, OrderedDict())
            shards = rs.shards_at.get((log, seq))
            kept = frames.get(seq)
            if kept is not None and shards is not None and batch.shard in shards:
                self.stats.incr("repeated_batches")
                for ego, other in batch.pairs:
                    if (log, ego, other, seq) in rs.verified:
                        rs.verified.discard((log, ego, other, seq))
                        rs.unverified[(log, seq)] = rs.unverified.get((log, seq), 0) + 1
                self._add_pending(batch.run, rs, kept, now, pairs=batch.pairs)
                self.wake.set()
                return
            if kept is None:
                self._check_new(rs, log, seq, batch.timestamp_ms, frames)
                frame = Frame(
                    run=batch.run, log=log, seq=seq, timestamp_ms=batch.timestamp_ms, agents=batch.agents
                )
                self._keep(rs, frames, frame, now)
                rs.unverified[(log, seq)] = 0
            else:
                if kept.timestamp_ms != batch.timestamp_ms:
                    self.stats.incr("batches_inconsistent")
                    raise Rejected(
                        f"plan batch of {log} seq {seq} at {batch.timestamp_ms} ms, the frame kept is at "
                        f"{kept.timestamp_ms} ms"
                    )
                cars = {a.track_id: a for a in kept.agents}
                for a in batch.agents:
                    cars.setdefault(a.track_id, a)
                frame = Frame(
                    run=batch.run,
                    log=log,
                    seq=seq,
                    timestamp_ms=kept.timestamp_ms,
                    agents=tuple(cars.values()),
                )
                frames[seq] = frame  # an existing key keeps its place
            rs.shards_at.setdefault((log, seq), set()).add(batch.shard)
            rs.step_pairs.setdefault((log, seq), set()).update(batch.pairs)
            rs.unverified[(log, seq)] += sum(1 for e, o in batch.pairs if (log, e, o, seq) not in rs.verified)
            self._add_pending(batch.run, rs, frame, now, pairs=batch.pairs)
            self._prune(rs, log)
        self.wake.set()

    def _check_new(self, rs: RunState, log: str, seq: int, timestamp_ms: int, frames: OrderedDict) -> None:
        """Refuse a new frame (or first plan batch of a frame) that is stale or goes back in time."""
        last_seq = next(reversed(frames)) if frames else -1
        if frames and seq < next(iter(frames)):
            # Older than the buffer: a resend of a pruned frame is fine if its time fits the
            # sequence; one whose time does not is stale or forged.
            first = frames[next(iter(frames))]
            if timestamp_ms >= first.timestamp_ms:
                self.stats.incr("frames_stale")
                raise Rejected(
                    f"stale frame seq {seq} of {log} at {timestamp_ms} ms: "
                    f"the buffer starts at seq {first.seq}, {first.timestamp_ms} ms"
                )
            self.stats.incr("frames_older_than_buffer")
        last_t = rs.last_t_ms.get(log, timestamp_ms)
        if frames and seq > last_seq and timestamp_ms < last_t:
            self.stats.incr("frames_time_backwards")
            raise Rejected(
                f"time goes backwards in {log}: seq {seq} at {timestamp_ms} ms after {rs.last_t_ms[log]} ms"
            )

    def _keep(self, rs: RunState, frames: OrderedDict, frame: Frame, now: float) -> None:
        """Keep a new frame in seq order and note its arrival."""
        last_seq = next(reversed(frames)) if frames else -1
        frames[frame.seq] = frame
        if frame.seq >= last_seq:
            rs.last_t_ms[frame.log] = frame.timestamp_ms
        else:
            # out of order but inside the buffer: keep seq order
            items = sorted(frames.items())
            frames.clear()
            frames.update(items)
        rs.arrived[(frame.log, frame.seq)] = now

    def on_frame(self, frame: Frame) -> None:
        now = self.clock()
        with self.lock:
            rs = self._run(frame.run)
            if frame.log not in rs.pairs:
                early = rs.early.setdefault(frame.log, [])
                if len(early) < 10_000:
                    early.append(frame)
                self.stats.incr("frames_before_pairs")
                return
            frames = rs.frames.setdefault(frame.log, OrderedDict())
            if frame.seq in frames:
                # a resend (replay after a router outage): recompute what is not verified yet
                # The replay resends only frames whose verdicts it has not seen (e.g. lost while the
                # router was down), so recompute even the steps this worker thinks are done.
                self.stats.incr("repeated_frames")
                for ego, other in rs.present(frame.log, {a.track_id for a in frame.agents}):
                    if (frame.log, ego, other, frame.seq) in rs.verified:
                        rs.verified.discard((frame.log, ego, other, frame.seq))
                        fk = (frame.log, frame.seq)
                        rs.unverified[fk] = rs.unverified.get(fk, 0) + 1
                self._add_pending(frame.run, rs, frames[frame.seq], now)
                self.wake.set()
                return
            self._check_new(rs, frame.log, frame.seq, frame.timestamp_ms, frames)
            self._keep(rs, frames, frame, now)
            ids = {a.track_id for a in frame.agents}
            rs.unverified[(frame.log, frame.seq)] = sum(
                1 for e, o in rs.present(frame.log, ids) if (frame.log, e, o, frame.seq) not in rs.verified
            )
            self._add_pending(frame.run, rs, frame, now)
            self._prune(rs, frame.log)
        self.wake.set()

    def _add_pending(
        self,
        run: str,
        rs: RunState,
        frame: Frame,
        now: float,
        only: frozenset[int] | None = None,
        pairs: Any = None,
    ) -> int:
        """Pending steps for the owned (or ``only``) shards' pairs of ``frame`` (``pairs``: those of
        one plan batch; default: the frame's, ``RunState.present_at``)."""
        n = 0
        for ego, other in sorted(rs.present_at(frame) if pairs is None else pairs):
            sh = self.shard(frame.log, ego, other)
            if sh not in self.owned or (only is not None and sh not in only):
                continue
            key = (run, frame.log, ego, other, frame.seq)
            if key[1:] in rs.verified or key in self.pending:
                continue
            p = PendingStep(
                frame.log,
                ego,
                other,
                frame.seq,
                now,
                now + self.pred_timeout_s,
                offline=frame.log in rs.offline,
            )
            pred = rs.preds.get((frame.log, other, frame.seq))
            if pred is not None:
                p.pred_at_s = now
                p.nego_deadline_s = now + self.nego_timeout_s
            self.pending[key] = p
            self._next_scan_s = 0.0  # a stage that is down makes it ready at once: scan on the next turn
            if pred is not None and (frame.log, ego, other, frame.seq) in rs.negos:
                p.nego_at_s = now
                self._ready_keys.add(key)
            n += 1
        return n

    def on_prediction(self, msg: Prediction) -> None:
        now = self.clock()
        with self.lock:
            rs = self._run(msg.run)
            pairs = rs.pairs.get(msg.log)
            if pairs is not None and msg.track_id not in rs.by_other.get(msg.log, {}):
                self.stats.incr("predictions_unknown_track")
                raise Rejected(
                    f"prediction for track {msg.track_id} of {msg.log}, which is no pair's other car"
                )
            rs.add_pred(msg)
            other = msg.track_id
            for ego in rs.by_other.get(msg.log, {}).get(other, ()):
                p = self.pending.get((msg.run, msg.log, ego, other, msg.seq))
                if p is not None and p.pred_at_s is None:
                    p.pred_at_s = now
                    p.nego_deadline_s = now + self.nego_timeout_s
                    if (msg.log, ego, other, msg.seq) in rs.negos:
                        self._ready_keys.add((msg.run, msg.log, ego, other, msg.seq))
            prog = self._pred_progress.get((msg.run, msg.log))
            self._pred_progress[(msg.run, msg.log)] = (now, max(msg.seq, prog[1] if prog else -1))
        self.wake.set()

    def on_negotiation(self, msg: NegotiationResult) -> None:
        now = self.clock()
        with self.lock:
            rs = self._run(msg.run)
            pairs = rs.pairs.get(msg.log)
            if pairs is not None and (msg.ego, msg.other) not in rs.pairset.get(msg.log, ()):
                self.stats.incr("negotiations_unknown_pair")
                raise Rejected(f"negotiation result for unknown pair {pair_id(msg.log, msg.ego, msg.other)}")
            rs.add_nego(msg)
            key = (msg.run, msg.log, msg.ego, msg.other, msg.seq)
            p = self.pending.get(key)
            if p is not None:
                p.nego_at_s = now
                if (msg.log, msg.other, msg.seq) in rs.preds:
                    self._ready_keys.add(key)
            prog = self._nego_progress.get((msg.run, msg.log))
            self._nego_progress[(msg.run, msg.log)] = (now, max(msg.seq, prog[1] if prog else -1))
        self.wake.set()

    def on_verdict(self, msg: Verdict) -> None:
        """Another worker's (or our own) verdict: the step needs no recomputation."""
        with self.lock:
            rs = self._run(msg.run)
            self._mark_verified(rs, msg.log, msg.ego, msg.other, msg.seq)
            key = (msg.run, msg.log, msg.ego, msg.other, msg.seq)
            self.handed_over.pop(key, None)
            if msg.worker != self.worker:
                self.pending.pop(key, None)

    def _prune(self, rs: RunState, log: str) -> None:
        frames = rs.frames[log]
        keep_ms = self.cfg.service.frame_buffer_s * 1000.0
        last_t = rs.last_t_ms.get(log, 0)
        dropped = []
        while len(frames) > _MIN_FRAMES_KEPT:
            seq, f = next(iter(frames.items()))
            if last_t - f.timestamp_ms <= keep_ms:
                break
            if rs.unverified.get((log, seq), 0) > 0 and len(frames) <= _MAX_FRAMES_KEPT:
                break  # its steps may still have to be taken over: keep it
            frames.popitem(last=False)
            dropped.append(seq)
        if dropped:
            rs.drop_upto(log, dropped[-1])  # the log's inputs and marks at seqs <= the last dropped
            for s in dropped:
                rs.arrived.pop((log, s), None)
                rs.unverified.pop((log, s), None)
                rs.shards_at.pop((log, s), None)
                rs.step_pairs.pop((log, s), None)

    # -- decisions ----------------------------------------------------------------------------
    def _deadlines(
        self, key: tuple, p: PendingStep, alive: tuple[bool, bool] | None = None
    ) -> tuple[float, float | None]:
        """Effective deadlines: extended while the stage is behind this step but still progressing.
        ``alive``: whether the predictor and the negotiation have live workers (default: asked now)."""
        pred_alive, nego_alive = alive or (self._alive("predictor"), self._alive("negotiation"))
        if not pred_alive:
            return p.arrived_s, p.pred_at_s if p.pred_at_s is not None else p.arrived_s
        if p.offline:
            # paced by the replay's window, not the clock: wait for a live stage however slow
            return _NEVER, (p.pred_at_s if not nego_alive else _NEVER) if p.pred_at_s is not None else None
        pd = p.pred_deadline_s
        prog = self._pred_progress.get((key[0], key[1]))
        if prog is not None and prog[1] < p.seq:
            pd = max(pd, prog[0] + self.pred_timeout_s)
        nd = p.nego_deadline_s
        if nd is not None and not nego_alive:
            return pd, p.pred_at_s
        if nd is not None:
            prog = self._nego_progress.get((key[0], key[1]))
            if prog is not None and prog[1] < p.seq:
                nd = max(nd, prog[0] + self.nego_timeout_s)
        return pd, nd

    def _ready(self, now: float) -> list[tuple]:
        """Steps with all inputs, plus (on a scan) those whose deadlines passed; oldest first."""
        ready = [k for k in self._ready_keys if k in self.pending]
        self._ready_keys.clear()
        if now >= self._next_scan_s:
            nxt = now + 0.05
            if self.handed_over:
                self._reclaim_handed_over(now)
            alive = (self._alive("predictor"), self._alive("negotiation"))  # once per scan, not per step
            for key, p in self.pending.items():
                rs = self.runs.get(key[0])
                if rs is None:
                    continue
                have_pred = (p.log, p.other, p.seq) in rs.preds
                have_nego = (p.log, p.ego, p.other, p.seq) in rs.negos
                pd, nd = self._deadlines(key, p, alive)
                if have_pred and have_nego:
                    ready.append(key)
                elif not have_pred:
                    if now >= pd:
                        ready.append(key)
                    else:
                        nxt = min(nxt, pd)
                elif nd is not None:
                    if now >= nd:
                        ready.append(key)
                    else:
                        nxt = min(nxt, nd)
            self._next_scan_s = nxt
        later = [k for k in ready if self.pending[k].retry_at_s > now]
        if later:  # offline steps whose lookup failed: not before their retry time
            ready = [k for k in ready if self.pending[k].retry_at_s <= now]
            self._next_scan_s = min(self._next_scan_s, min(self.pending[k].retry_at_s for k in later))
        ready = sorted(set(ready), key=lambda k: (k[0], k[1], k[4], k[2], k[3]))
        if len(ready) > self.max_steps_per_batch:
            self._ready_keys.update(ready[self.max_steps_per_batch :])
            ready = ready[: self.max_steps_per_batch]
        return ready

    def _reclaim_handed_over(self, now: float) -> None:
        """Decide here the handed-over steps that got no verdict from their new owner in time."""
        expired = [k for k, (_, dl) in self.handed_over.items() if now >= dl]
        n = 0
        for key in expired:
            p, _ = self.handed_over.pop(key)
            rs = self.runs.get(key[0])
            if rs is None or key[1:] in rs.verified or key in self.pending:
                continue
            if rs.frame(p.log, p.seq) is None:
                self.stats.incr("handover_no_frame")
                continue
            # inputs that came while it was watched did not touch it: its deadlines are over
            p.pred_deadline_s = min(p.pred_deadline_s, now)
            if p.pred_at_s is None and (p.log, p.other, p.seq) in rs.preds:
                p.pred_at_s = now
            if p.pred_at_s is not None:
                p.nego_deadline_s = min(p.nego_deadline_s if p.nego_deadline_s is not None else now, now)
            if p.nego_at_s is None and (p.log, p.ego, p.other, p.seq) in rs.negos:
                p.nego_at_s = now
            self.pending[key] = p
            n += 1
        if n:
            self.stats.incr("handover_reclaimed", n)
            _log.warning(
                "%s: %d handed-over steps got no verdict within %.1f s: deciding them here",
                self.worker,
                n,
                self.handover_s,
            )

    def step_once(self) -> int:
        """Decide and publish every step that is ready now; returns how many."""
        now = self.clock()
        with self.lock:
            keys_ready = self._ready(now)
            if not keys_ready:
                return 0
            groups: dict[tuple[str, str, int], list[tuple]] = {}
            for k in keys_ready:
                groups.setdefault((k[0], k[1], k[4]), []).append(k)
            work = []
            for (run, log, seq), ks in groups.items():
                rs = self.runs[run]
                frame = rs.frame(log, seq)
                if frame is None:
                    for k in ks:
                        self.pending.pop(k, None)
                    self.stats.incr("steps_dropped_no_frame", len(ks))
                    continue
                pairs = [(k[2], k[3]) for k in ks]
                preds = {o: rs.preds.get((log, o, seq)) for _, o in pairs}
                preds = {o: p for o, p in preds.items() if p is not None}
                negos = {(e, o): rs.negos.get((log, e, o, seq)) for e, o in pairs}
                negos = {k2: v for k2, v in negos.items() if v is not None}
                pend = [self.pending.pop(k) for k in ks]
                pred_note = (
                    f"not received within {self.cfg.timeouts.prediction_ms} ms"
                    if self._alive("predictor")
                    else "predictor not running"
                )
                nego_note = (
                    f"not received within {self.cfg.timeouts.negotiation_ms} ms"
                    if self._alive("negotiation")
                    else "negotiation not running"
                )
                work.append((run, frame, pairs, preds, negos, pend, pred_note, nego_note))
        steps: list[PairStep] = []
        meta: list[tuple[str, PendingStep]] = []
        for run, frame, pairs, preds, negos, pend, pn, nn in work:
            ss = step_inputs(frame, pairs, preds, negos, pn, nn)
            steps.extend(ss)
            meta.extend((run, p) for p in pend)
        if not steps:
            return 0
        t0 = time.perf_counter()
        timed = _TimedLookup(self.lookup)
        decisions = self.arbiter.decide(steps, timed)
        t1 = time.perf_counter()
        per_lookup_ms = timed.ms
        decide_ms = (t1 - t0) * 1000.0 - per_lookup_ms
        if timed.error is not None:
            decisions, meta = self._retry_offline(decisions, meta, timed.error)
        for d, (run, p) in zip(decisions, meta):
            done = self.clock()
            lat = {
                "lookup": per_lookup_ms,
                "arbiter": max(0.0, decide_ms),
                "wait": max(0.0, (done - p.arrived_s) * 1000.0 - (t1 - t0) * 1000.0),
                "total": (done - p.arrived_s) * 1000.0,
            }
            if p.pred_at_s is not None:
                lat["prediction"] = max(0.0, (p.pred_at_s - p.arrived_s) * 1000.0)
            if p.nego_at_s is not None:
                lat["negotiation"] = max(0.0, (p.nego_at_s - p.arrived_s) * 1000.0)
            try:
                v = to_verdict(d, run, lat, self.worker)
                self.publish(run, self.shard(p.log, p.ego, p.other), v)
                with self.lock:
                    live = self.runs.get(run)
                    if live is not None:
                        self._mark_verified(live, p.log, p.ego, p.other, p.seq)
                self.stats.incr("verdicts_published")
            except Exception as exc:
                self.stats.record("publish", 0.0, f"cannot publish verdict: {type(exc).__name__}: {exc}")
        return len(steps)

    def _retry_offline(
        self, decisions: list[Any], meta: list[tuple[str, PendingStep]], error: str
    ) -> tuple[list[Any], list[tuple[str, PendingStep]]]:
        """After a failed lookup: offline steps with tries left go back to pending (retried after
        ``OFFLINE_LOOKUP_RETRY_S``) instead of failing safe; the rest are published as decided."""
        keep_d: list[Any] = []
        keep_m: list[tuple[str, PendingStep]] = []
        retry_at = self.clock() + OFFLINE_LOOKUP_RETRY_S
        n = 0
        with self.lock:
            for d, (run, p) in zip(decisions, meta):
                if p.offline and p.lookup_tries + 1 < OFFLINE_LOOKUP_TRIES:
                    p.lookup_tries += 1
                    p.retry_at_s = retry_at
                    self.pending.setdefault((run, p.log, p.ego, p.other, p.seq), p)
                    n += 1
                else:
                    keep_d.append(d)
                    keep_m.append((run, p))
            if n:
                self._next_scan_s = min(self._next_scan_s, retry_at)
        if n:
            self.stats.incr("offline_lookup_retries", n)
            _log.warning("%s: lookup failed (%s): %d offline steps retried later", self.worker, error, n)
        return keep_d, keep_m

    def next_deadline(self) -> float | None:
        """When the next deadline scan is due (monotonic seconds)."""
        with self.lock:
            if self._ready_keys:
                return self.clock()
            return self._next_scan_s if self.pending else None


_NEVER = float("inf")


class _TimedLookup:
    def __init__(self, inner: LookupFn) -> None:
        self.inner = inner
        self.ms = 0.0
        self.error: str | None = None  # the lookup raised (the arbiter then fails the steps safe)

    def __call__(self, *a: Any) -> Any:
        t0 = time.perf_counter()
        try:
            return self.inner(*a)
        except Exception as exc:
            self.error = f"{type(exc).__name__}: {exc}"[:200]
            raise
        finally:
            self.ms += (time.perf_counter() - t0) * 1000.0
