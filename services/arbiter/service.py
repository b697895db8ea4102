"""``nabrt serve arbiter``: per owned pair and step, gather inputs, look up, decide, publish.

Subscribes to every run's control markers, frames, predictions, negotiation results and verdicts
(``nabrt/*/...``). A frame makes one *pending step* per pair of the run's pair list whose two
tracks it contains and whose virtual shard (crc32 of ``pair_key``) this worker owns (rendezvous over
the live arbiter workers' liveliness tokens). A pending step is decided when its prediction and
negotiation result have arrived, or when their deadlines pass (``timeouts.prediction_ms`` from the
frame's arrival; ``timeouts.negotiation_ms`` from the prediction's): the fail-safe rules then
degrade it (``services/arbiter/logic.py``). Ready steps are decided in batches with one lookup query
to the reachability service (``w=<worker>`` routing over its live workers, failover on loss).

Takeover: every worker buffers the recent frames, predictions and negotiation results of all pairs
and sees every verdict; when the live set changes, the steps of newly owned shards that have no
verdict yet are recomputed from the buffer, so a killed worker leaves no pair-step without its
verdict.

Bad input (undecodable payloads, NaN, unknown pairs, time going backwards, stale steps) is counted
in the stats (``@nabrt/svc/arbiter/<worker>/stats``) and dropped; it never affects other pairs.
"""

from __future__ import annotations

import logging
import threading
import time
from collections import OrderedDict
from dataclasses import dataclass, field
from types import SimpleNamespace
from typing import Any, Sequence

import numpy as np

from nabrt.services.arbiter.logic import Arbiter, to_verdict
from nabrt.services.pipeline import step_inputs

__all__ = ["RemoteLookup", "ArbiterCore", "Rejected", "serve", "create_service"]

_log = logging.getLogger("nabrt.arbiter")

_MIN_FRAMES_KEPT = 512
_MAX_FRAMES_KEPT = 50_000   # per log: beyond this even frames with unverified steps are dropped


def _rejected(message: str) -> Exception:
    """Bad input the core refuses: a MessageError, so the safe subscriber counts it as an error."""
    from nabrt.common.messages import MessageError

    return Rejected(message) if Rejected is not None else MessageError(message)


try:
    from nabrt.common.messages import MessageError as _ME

    class Rejected(_ME):
        """Input that decodes but cannot be used (stale, time going backwards, unknown pair)."""
except ImportError:  # pragma: no cover
    Rejected = None  # type: ignore[assignment,misc]


class RemoteLookup:
    """The arbiter's lookup callable over the reachability queryable (same contract as BRTSet.lookup).

    Batches above ``max_batch`` are split. Each query is addressed to one live reachability worker
    (round robin); if it is gone, the query is repeated unaddressed. Any failure raises, and the
    arbiter turns it into unsafe verdicts.
    """

    def __init__(self, session: Any, cfg: Any, cache_id: str | None = None) -> None:
        self.session = session
        self.cfg = cfg
        self.cache_id = cache_id
        self.timeout_s = cfg.timeouts.lookup_ms / 1000.0
        self.max_batch = int(cfg.service.max_batch)
        self.entries: list[str] | None = None
        from nabrt.common.zenoh_runtime import LivenessTracker

        self.live = LivenessTracker(session, "reachability")
        self._rr = 0

    def discover(self) -> str:
        """The cache id served by the reachability workers (``?info``)."""
        import json

        from nabrt.common import keys
        from nabrt.common.zenoh_runtime import NoWorker, get_all

        replies, errors = get_all(self.session, keys.selector(keys.lookup(keys.ANY), info=None), None,
                                  self.timeout_s)
        if not replies:
            raise errors[0] if errors else NoWorker("no reachability worker answers")
        infos = [json.loads(r.decode()) for _, r in replies]
        self.cache_id = str(infos[0]["cache_id"])
        self.entries = list(infos[0]["entries"])
        self.max_batch = min(self.max_batch, int(infos[0].get("max_batch", self.max_batch)))
        return self.cache_id

    def __call__(self, states: np.ndarray, entry_sets: Sequence[tuple[str, ...]], set_index: np.ndarray):
        from nabrt.common import keys
        from nabrt.common.messages import LookupReply, LookupRequest
        from nabrt.common.zenoh_runtime import NoWorker, get_one

        if self.cache_id is None:
            self.discover()
        n = len(states)
        parts = []
        for lo in range(0, n, self.max_batch):
            hi = min(n, lo + self.max_batch)
            req = LookupRequest(cache_id=self.cache_id, states=np.asarray(states[lo:hi], dtype=np.float32),
                                entry_sets=tuple(tuple(s) for s in entry_sets),
                                set_index=np.asarray(set_index[lo:hi], dtype=np.int32)).to_wire()
            workers = sorted(self.live.workers())
            key = keys.lookup(self.cache_id)
            data = None
            if workers:
                self._rr = (self._rr + 1) % len(workers)
                try:
                    data = get_one(self.session, keys.selector(key, w=workers[self._rr]), req, self.timeout_s)
                except (NoWorker, keys.KeyPartError):  # gone, or a name no selector can carry
                    data = None
            if data is None:
                data = get_one(self.session, key, req, self.timeout_s)
            rep = LookupReply.from_wire(data)
            if rep.values.shape[0] != hi - lo:
                raise ValueError("lookup reply has the wrong number of rows")
            parts.append(rep)
        if not parts:
            return SimpleNamespace(values=np.zeros(0), gradients=np.zeros((0, 5)), in_grid=np.zeros(0, bool),
                                   entry_used=np.zeros(0, np.int64))
        return SimpleNamespace(values=np.concatenate([p.values for p in parts]),
                               gradients=np.concatenate([p.gradients for p in parts]),
                               in_grid=np.concatenate([p.in_grid for p in parts]),
                               entry_used=np.concatenate([p.entry_used for p in parts]))


@dataclass
class _Pending:
    log: str
    ego: int
    other: int
    seq: int
    arrived_s: float
    pred_deadline_s: float
    nego_deadline_s: float | None = None   # set once the prediction arrived
    pred_at_s: float | None = None
    nego_at_s: float | None = None


@dataclass
class _RunState:
    pairs: dict[str, tuple[tuple[int, int], ...]] = field(default_factory=dict)
    frames: dict[str, "OrderedDict[int, Any]"] = field(default_factory=dict)
    arrived: dict[tuple[str, int], float] = field(default_factory=dict)
    last_t_ms: dict[str, int] = field(default_factory=dict)
    preds: dict[tuple[str, int, int], Any] = field(default_factory=dict)       # (log, track, seq)
    negos: dict[tuple[str, int, int, int], Any] = field(default_factory=dict)  # (log, ego, other, seq)
    verified: set[tuple[str, int, int, int]] = field(default_factory=set)
    unverified: dict[tuple[str, int], int] = field(default_factory=dict)        # (log, seq) → steps left
    early: dict[str, list[Any]] = field(default_factory=dict)                  # frames before the pair list
    by_ego: dict[str, dict[int, tuple[int, ...]]] = field(default_factory=dict)  # log → ego → others
    by_other: dict[str, dict[int, tuple[int, ...]]] = field(default_factory=dict)  # log → other → egos
    pairset: dict[str, frozenset[tuple[int, int]]] = field(default_factory=dict)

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

    def present(self, log: str, ids: set[int]) -> list[tuple[int, int]]:
        """The run's pairs of ``log`` whose two tracks are both in ``ids`` (pair list order not kept)."""
        be = self.by_ego.get(log)
        if not be:
            return []
        return [(e, o) for e in ids if e in be for o in be[e] if o in ids]


class ArbiterCore:
    """All of the arbiter's state and decisions, driven by the Zenoh callbacks (or by tests)."""

    def __init__(self, cfg: Any, worker: str, lookup: Any, publish: Any, stats: Any,
                 arbiter: Arbiter | None = None, stage_alive: dict[str, Any] | None = None) -> None:
        self.cfg = cfg
        self.worker = worker
        self.lookup = lookup
        self.publish = publish          # publish(run, shard, verdict) -> None
        self.stats = stats
        self.arbiter = arbiter or Arbiter(cfg)
        self.n_shards = int(cfg.service.n_shards)
        self.pred_timeout_s = cfg.timeouts.prediction_ms / 1000.0
        self.nego_timeout_s = cfg.timeouts.negotiation_ms / 1000.0
        self.runs: OrderedDict[str, _RunState] = OrderedDict()
        self.pending: dict[tuple[str, str, int, int, int], _Pending] = {}
        self._ready_keys: set[tuple] = set()
        # "predictor"/"negotiation" → callable telling whether any worker of that stage is alive:
        # with none alive there is nothing to wait for, and the step degrades at once.
        self.stage_alive = stage_alive or {}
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
        self.handed_over: dict[tuple[str, str, int, int, int], tuple[_Pending, float]] = {}
        self.handover_s = (cfg.timeouts.prediction_ms + cfg.timeouts.negotiation_ms
                           + cfg.timeouts.lookup_ms) / 1000.0

    @staticmethod
    def _mark_verified(rs: _RunState, log: str, ego: int, other: int, seq: int) -> None:
        key = (log, ego, other, seq)
        if key not in rs.verified:
            rs.verified.add(key)
            if (log, seq) in rs.unverified:
                rs.unverified[(log, seq)] -= 1

    # -- ownership ----------------------------------------------------------------------------
    def _owned(self, workers: frozenset[str]) -> frozenset[int]:
        from nabrt.common import keys

        return keys.owned_shards(self.worker, workers, self.n_shards)

    def shard(self, log: str, ego: int, other: int) -> int:
        k = (log, ego, other)
        s = self._shard_cache.get(k)
        if s is None:
            from nabrt.common import keys

            s = self._shard_cache[k] = keys.shard_of(keys.pair_key(log, ego, other), self.n_shards)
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
            now = time.monotonic()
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
                _log.info("%s lost %d shards: watching %d pending steps until their verdicts are seen",
                          self.worker, len(lost), len(moved))
            self.stats.incr("workers_changes")
            n = 0
            if gained:
                for run, rs in self.runs.items():
                    for log, frames in rs.frames.items():
                        for seq, frame in frames.items():
                            n += self._add_pending(run, rs, frame, now, only=gained)
            self.stats.set("arbiter_workers", len(workers))
            self.stats.set("owned_shards", len(self.owned))
            if n:
                self.stats.incr("takeover_steps", n)
                _log.info("%s took over %d shards, recomputing %d unverified steps", self.worker, len(gained), n)
        self.wake.set()

    # -- inputs -------------------------------------------------------------------------------
    def _run(self, run: str) -> _RunState:
        rs = self.runs.get(run)
        if rs is None:
            rs = self.runs[run] = _RunState()
            while len(self.runs) > 32:
                self.runs.popitem(last=False)
        return rs

    def on_control(self, msg: Any) -> None:
        with self.lock:
            rs = self._run(msg.run)
            if msg.kind == "start" or (msg.pairs and msg.log not in rs.pairs):
                rs.set_pairs(msg.log, tuple((int(e), int(o)) for e, o in msg.pairs))
                early = rs.early.pop(msg.log, [])
            else:
                early = []
        for f in early:
            self.on_frame(f)

    def on_frame(self, frame: Any) -> None:
        now = time.monotonic()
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
                        rs.unverified[(frame.log, frame.seq)] = rs.unverified.get((frame.log, frame.seq), 0) + 1
                self._add_pending(frame.run, rs, frames[frame.seq], now)
                self.wake.set()
                return
            last_seq = next(reversed(frames)) if frames else -1
            if frames and frame.seq < next(iter(frames)):
                # Older than the buffer: a resend of a pruned frame is fine if its time fits the
                # sequence; one whose time does not is stale or forged.
                first = frames[next(iter(frames))]
                if frame.timestamp_ms >= first.timestamp_ms:
                    self.stats.incr("frames_stale")
                    raise _rejected(f"stale frame seq {frame.seq} of {frame.log} at {frame.timestamp_ms} ms: the "
                                    f"buffer starts at seq {first.seq}, {first.timestamp_ms} ms")
                self.stats.incr("frames_older_than_buffer")
            if frames and frame.seq > last_seq and frame.timestamp_ms < rs.last_t_ms.get(frame.log, frame.timestamp_ms):
                self.stats.incr("frames_time_backwards")
                raise _rejected(f"time goes backwards in {frame.log}: seq {frame.seq} at "
                                f"{frame.timestamp_ms} ms after {rs.last_t_ms[frame.log]} ms")
            frames[frame.seq] = frame
            if frame.seq >= last_seq:
                rs.last_t_ms[frame.log] = frame.timestamp_ms
            else:
                # out of order but inside the buffer: keep seq order
                items = sorted(frames.items())
                frames.clear()
                frames.update(items)
            rs.arrived[(frame.log, frame.seq)] = now
            ids = {a.track_id for a in frame.agents}
            rs.unverified[(frame.log, frame.seq)] = sum(
                1 for e, o in rs.present(frame.log, ids) if (frame.log, e, o, frame.seq) not in rs.verified)
            self._add_pending(frame.run, rs, frame, now)
            self._prune(rs, frame.log)
        self.wake.set()

    def _add_pending(self, run: str, rs: _RunState, frame: Any, now: float, only: frozenset[int] | None = None) -> int:
        ids = {a.track_id for a in frame.agents}
        n = 0
        for ego, other in sorted(rs.present(frame.log, ids)):
            sh = self.shard(frame.log, ego, other)
            if sh not in self.owned or (only is not None and sh not in only):
                continue
            key = (run, frame.log, ego, other, frame.seq)
            if key[1:] in rs.verified or key in self.pending:
                continue
            p = _Pending(frame.log, ego, other, frame.seq, now, now + self.pred_timeout_s)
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

    def on_prediction(self, msg: Any) -> None:
        now = time.monotonic()
        with self.lock:
            rs = self._run(msg.run)
            pairs = rs.pairs.get(msg.log)
            if pairs is not None and msg.track_id not in rs.by_other.get(msg.log, {}):
                self.stats.incr("predictions_unknown_track")
                raise _rejected(f"prediction for track {msg.track_id} of {msg.log}, which is no pair's other car")
            rs.preds[(msg.log, msg.track_id, msg.seq)] = msg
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

    def on_negotiation(self, msg: Any) -> None:
        now = time.monotonic()
        with self.lock:
            rs = self._run(msg.run)
            pairs = rs.pairs.get(msg.log)
            if pairs is not None and (msg.ego, msg.other) not in rs.pairset.get(msg.log, ()):
                self.stats.incr("negotiations_unknown_pair")
                raise _rejected(f"negotiation result for unknown pair {msg.log}/{msg.ego}/{msg.other}")
            rs.negos[(msg.log, msg.ego, msg.other, msg.seq)] = msg
            key = (msg.run, msg.log, msg.ego, msg.other, msg.seq)
            p = self.pending.get(key)
            if p is not None:
                p.nego_at_s = now
                if (msg.log, msg.other, msg.seq) in rs.preds:
                    self._ready_keys.add(key)
            prog = self._nego_progress.get((msg.run, msg.log))
            self._nego_progress[(msg.run, msg.log)] = (now, max(msg.seq, prog[1] if prog else -1))
        self.wake.set()

    def on_verdict(self, msg: Any) -> None:
        """Another worker's (or our own) verdict: the step needs no recomputation."""
        with self.lock:
            rs = self._run(msg.run)
            self._mark_verified(rs, msg.log, msg.ego, msg.other, msg.seq)
            key = (msg.run, msg.log, msg.ego, msg.other, msg.seq)
            self.handed_over.pop(key, None)
            if msg.worker != self.worker:
                self.pending.pop(key, None)

    def _prune(self, rs: _RunState, log: str) -> None:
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
            cut = dropped[-1]
            for d in (rs.preds, rs.negos):
                for k in [k for k in d if k[0] == log and k[-1] <= cut]:
                    del d[k]
            rs.verified = {k for k in rs.verified if not (k[0] == log and k[3] <= cut)}
            for s in dropped:
                rs.arrived.pop((log, s), None)
                rs.unverified.pop((log, s), None)

    # -- decisions ----------------------------------------------------------------------------
    def _deadlines(self, key: tuple, p: _Pending) -> tuple[float, float | None]:
        """Effective deadlines: extended while the stage is behind this step but still progressing."""
        pred_alive = self.stage_alive.get("predictor", lambda: True)()
        nego_alive = self.stage_alive.get("negotiation", lambda: True)()
        if not pred_alive:
            return p.arrived_s, p.pred_at_s if p.pred_at_s is not None else p.arrived_s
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
            for key, p in self.pending.items():
                rs = self.runs.get(key[0])
                if rs is None:
                    continue
                have_pred = (p.log, p.other, p.seq) in rs.preds
                have_nego = (p.log, p.ego, p.other, p.seq) in rs.negos
                pd, nd = self._deadlines(key, p)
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
        ready = sorted(set(ready), key=lambda k: (k[0], k[1], k[4], k[2], k[3]))
        if len(ready) > self.max_steps_per_batch:
            self._ready_keys.update(ready[self.max_steps_per_batch:])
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
            if rs.frames.get(p.log, {}).get(p.seq) is None:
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
            _log.warning("%s: %d handed-over steps got no verdict within %.1f s: deciding them here",
                         self.worker, n, self.handover_s)

    def step_once(self) -> int:
        """Decide and publish every step that is ready now; returns how many."""
        now = time.monotonic()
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
                frame = rs.frames.get(log, {}).get(seq)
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
                pred_note = (f"not received within {self.cfg.timeouts.prediction_ms} ms"
                             if self.stage_alive.get("predictor", lambda: True)() else "predictor not running")
                nego_note = (f"not received within {self.cfg.timeouts.negotiation_ms} ms"
                             if self.stage_alive.get("negotiation", lambda: True)() else "negotiation not running")
                work.append((run, frame, pairs, preds, negos, pend, pred_note, nego_note))
        steps, meta = [], []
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
        for d, (run, p) in zip(decisions, meta):
            done = time.monotonic()
            lat = {"lookup": per_lookup_ms, "arbiter": max(0.0, decide_ms),
                   "wait": max(0.0, (done - p.arrived_s) * 1000.0 - (t1 - t0) * 1000.0),
                   "total": (done - p.arrived_s) * 1000.0}
            if p.pred_at_s is not None:
                lat["prediction"] = max(0.0, (p.pred_at_s - p.arrived_s) * 1000.0)
            if p.nego_at_s is not None:
                lat["negotiation"] = max(0.0, (p.nego_at_s - p.arrived_s) * 1000.0)
            try:
                v = to_verdict(d, run, lat, self.worker)
                self.publish(run, self.shard(p.log, p.ego, p.other), v)
                with self.lock:
                    rs = self.runs.get(run)
                    if rs is not None:
                        self._mark_verified(rs, p.log, p.ego, p.other, p.seq)
                self.stats.incr("verdicts_published")
            except Exception as exc:
                self.stats.record("publish", 0.0, f"cannot publish verdict: {type(exc).__name__}: {exc}")
        return len(steps)

    def next_deadline(self) -> float | None:
        """When the next deadline scan is due (monotonic seconds)."""
        with self.lock:
            if self._ready_keys:
                return time.monotonic()
            return self._next_scan_s if self.pending else None


class _TimedLookup:
    def __init__(self, inner: Any) -> None:
        self.inner = inner
        self.ms = 0.0

    def __call__(self, *a: Any) -> Any:
        t0 = time.perf_counter()
        try:
            return self.inner(*a)
        finally:
            self.ms += (time.perf_counter() - t0) * 1000.0


def create_service(cfg: Any, worker: str | None = None, session: Any = None) -> Any:
    """The arbiter as a ``common.service.Service`` (start/stop, or ``run_forever``)."""
    from nabrt.common import keys, messages
    from nabrt.common import zenoh_runtime as zr
    from nabrt.common.service import Service

    class _Svc(Service):
        core: ArbiterCore

        def setup(self) -> None:
            self.lookup = RemoteLookup(self.session, self.cfg)
            self.stage_live = {name: zr.LivenessTracker(self.session, name) for name in ("predictor", "negotiation")}
            alive = {name: (lambda t=t: bool(t.workers())) for name, t in self.stage_live.items()}
            self.core = ArbiterCore(self.cfg, self.worker, self.lookup, self._publish, self.stats, stage_alive=alive)
            dec = lambda cls, fn: (lambda key, payload: fn(cls.from_wire(payload)))  # noqa: E731
            self.subscribe(keys.all_runs("control"), dec(messages.RunControl, self.core.on_control), name="control")
            self.subscribe(keys.all_runs("frames"), dec(messages.Frame, self.core.on_frame), name="frames")
            self.subscribe(keys.all_runs("pred"), dec(messages.Prediction, self.core.on_prediction),
                           name="predictions")
            self.subscribe(keys.all_runs("nego"), dec(messages.NegotiationResult, self.core.on_negotiation),
                           name="negotiations")
            self.subscribe(keys.all_runs("verdict"), dec(messages.Verdict, self.core.on_verdict),
                           name="verdicts_seen")
            self.core.on_workers(self.live_workers())
            self._thread = threading.Thread(target=self._loop, name="arbiter-decide", daemon=True)
            self._thread.start()

        def _publish(self, run: str, shard: int, verdict: Any) -> None:
            zr.put(self.session, keys.verdict(run, shard, verdict.log, verdict.ego, verdict.other), verdict,
                   zr.QOS_VERDICT)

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
                except Exception:  # noqa: BLE001 - best effort; the frames stay buffered
                    continue
                for _, payload in ok:
                    try:
                        self.core.on_control(messages.RunControl.from_wire(payload))
                    except messages.MessageError:
                        self.stats.incr("control_replies_rejected")

        def _loop(self) -> None:
            core = self.core
            last_fetch = 0.0
            while not self.stopping:
                if time.monotonic() - last_fetch > 0.5:
                    last_fetch = time.monotonic()
                    if any(rs.early for rs in list(core.runs.values())):
                        self._fetch_missing_pairs()
                try:
                    n = core.step_once()
                except Exception:  # noqa: BLE001 - keep deciding the other pairs
                    _log.exception("arbiter step failed")
                    n = 0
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
                return {"pending": len(core.pending), "runs": list(core.runs)}

    return _Svc(cfg, "arbiter", worker, session=session)


def serve(cfg: Any, worker: str | None = None) -> int:
    """Run one arbiter worker until SIGINT/SIGTERM."""
    return create_service(cfg, worker).run_forever()
