"""Publishing a frame and its plans, and the consumers' side: one decode per (run, log, seq).

The replay puts one ``PlanBatch`` per shard with present pairs (routed: only the owner receives it)
and the frame once on ``nabrt/<run>/frames/<log>`` for every worker (each needs nearly every frame).
Optionally (``route_frames``) a full copy goes to each *active* shard (``keys.frame_shards``) at
``nabrt/<run>/frames/<shard>/<log>/<seq>``; a worker owning several active shards then gets several
copies, and :class:`FrameFilter` keeps the first by its key, before any decoding, and passes a copy
on a shard already seen as a resend (the replay resends frames whose steps are unverified).
"""

from __future__ import annotations

import threading
import time
from collections import OrderedDict
from collections.abc import Iterable, Sequence
from typing import TYPE_CHECKING, Any

from nabrt.common import keys
from nabrt.common.messages import Frame, Plan, PlanBatch
from nabrt.common.zenoh_runtime.qos import QOS_OUTPUT, QOS_STREAM
from nabrt.common.zenoh_runtime.queries import put

if TYPE_CHECKING:
    import zenoh

__all__ = ["FrameFilter", "publish_frame"]


def publish_frame(
    session: zenoh.Session,
    run: str,
    frame: Frame,
    plans: Iterable[Plan | PlanBatch],
    pairs: Sequence[tuple[int, int]],
    n_shards: int,
    *,
    route_frames: bool = False,
) -> frozenset[int]:
    """Put the plan batches (before the frame), then the frame: once on ``keys.frames(run, log)``
    (default), or with ``route_frames`` one copy per active shard on ``keys.frame_shard``. Returns the
    frame's active shards.

    ``plans`` holds prebuilt ``PlanBatch`` messages (what the replay sends: each carries its shard's
    present pairs, their cars and their histories), each put on ``keys.batch("plan", ...)`` as it is
    (its run, log and seq must be the frame's, else ``ValueError``); or plain ``Plan`` items, grouped
    into one ``PlanBatch(plans=...)`` per shard where the batch type can be built from plans alone
    (``TypeError`` where it needs more).

    Why one copy by default: every worker of a stage needs nearly every frame of a log (the histories
    of its pairs' tracks, and the frames a takeover recomputes), so routing copies per shard only
    multiplied the frame traffic by the active shards (6.8 copies per frame on k729 file 004: the
    predictor received 1,862 messages instead of 274, and the stack ran slower)."""
    ids = [a.track_id for a in frame.agents]
    shards = keys.frame_shards(frame.log, ids, pairs, n_shards)
    batches: list[PlanBatch] = []
    by_shard: dict[int, list[Plan]] = {}
    for p in plans:
        if isinstance(p, PlanBatch):
            if (p.run, p.log, p.seq) != (run, frame.log, frame.seq):
                raise ValueError(
                    f"PlanBatch of {p.run}/{p.log}/{p.seq} given with frame {run}/{frame.log}/{frame.seq}"
                )
            batches.append(p)
        else:
            by_shard.setdefault(keys.ego_shard(frame.log, p.track_id, n_shards), []).append(p)
    for shard, ps in sorted(by_shard.items()):
        fields: dict[str, Any] = {  # plans only: where the batch type allows it (TypeError else)
            "run": run,
            "log": frame.log,
            "seq": frame.seq,
            "timestamp_ms": frame.timestamp_ms,
            "shard": shard,
            "n_shards": n_shards,
            "plans": tuple(ps),
        }
        batches.append(PlanBatch(**fields))
    for batch in batches:
        put(session, keys.batch("plan", run, batch.shard, frame.log, frame.seq), batch, QOS_OUTPUT)
    if not route_frames:
        put(session, keys.frames(run, frame.log), frame, QOS_STREAM)
        return shards
    wire = frame.to_wire()
    for shard in sorted(shards):
        put(session, keys.frame_shard(run, shard, frame.log, frame.seq), wire, QOS_STREAM)
    return shards


class FrameFilter:
    """Decides, from a routed frame key alone, whether a copy is new, a resend, or a duplicate.

    ``check(key)`` → ``"new"`` (first copy of this (run, log, seq) here), ``"resend"`` (a copy on a
    shard that already delivered this frame: the replay sent it again; at most one per
    ``resend_gap_s`` is passed on, since a resend comes on every active shard), or ``None`` (another
    shard's copy of a frame already taken: drop it undecoded). Old keys (``frames/<log>``) are always
    ``"new"``. Keeps ``max_seqs`` frames per log and ``max_logs`` logs."""

    def __init__(self, max_seqs: int = 4096, max_logs: int = 256, resend_gap_s: float = 0.5) -> None:
        self.max_seqs, self.max_logs, self.resend_gap_s = max_seqs, max_logs, resend_gap_s
        self._seen: OrderedDict[tuple[str, str], OrderedDict[int, tuple[set[int], float]]] = OrderedDict()
        self._lock = threading.Lock()

    def check(self, key: str) -> str | None:
        parts = key.split("/")
        if len(parts) != 6 or not parts[3].isdigit() or not parts[5].isdigit():
            return "new"  # not a routed copy: the caller decodes it (and rejects what is malformed)
        rl, shard, seq = (parts[1], parts[4]), int(parts[3]), int(parts[5])
        now = time.monotonic()
        with self._lock:
            seqs = self._seen.get(rl)
            if seqs is None:
                seqs = self._seen[rl] = OrderedDict()
                while len(self._seen) > self.max_logs:
                    self._seen.popitem(last=False)
            else:
                self._seen.move_to_end(rl)
            entry = seqs.get(seq)
            if entry is None:
                seqs[seq] = ({shard}, 0.0)
                while len(seqs) > self.max_seqs:
                    seqs.popitem(last=False)
                return "new"
            shards, last_resend = entry
            if shard not in shards:
                shards.add(shard)
                return None
            if now - last_resend < self.resend_gap_s:
                return None
            seqs[seq] = (shards, now)
            return "resend"

    def forget(self, run: str, log: str) -> None:
        """Drop what is known of a log (its end marker came)."""
        with self._lock:
            self._seen.pop((run, log), None)
