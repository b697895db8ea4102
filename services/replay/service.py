"""``nabrt replay``: publish a log as a stream of frames (with sequence numbers), plans and markers.

Order on the wire: ``RunControl(start)`` with the pair list on ``nabrt/<run>/control`` (also
answered to late-joining services by a queryable on the same key), then per frame one ``PlanBatch``
per shard with present pairs (``services/replay/history.py``: the shard's pairs, their cars' states
and history windows, the egos' plans; all a stage worker reads) and the ``Frame`` once for observers
(congestion control BLOCK), then ``RunControl(end)``.

Nothing is dropped: at any speed a :class:`~services.replay.logic.Window` bounds the pair-steps
published but not yet verified (the replay listens to the run's verdicts), and ``frames_ahead``
bounds the frames with unverified steps, so a slow pipeline slows the replay. When the router goes away, puts are lost without an error (NOTES.md): the replay
notices (no router connected, or no verdict progress for ``stall_s``) and republishes every frame
that still has unverified pair-steps once the router is back; the services treat a repeated frame
as a request to finish what is missing. With ``wait`` it returns when every pair-step has its three
verdicts, or reports exactly which are missing after ``max_resends`` fruitless resends.

Before anything is published the replay claims its log at the verdict store
(``services.verdicts.client.claim_run`` with ``mode`` new, overwrite or append): a run id the store
already holds is refused (``RunClaimRefused``) unless ``mode`` says otherwise.
"""

from __future__ import annotations

import logging
import math
import threading
import time
import uuid
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np

from nabrt.common.config import Config
from nabrt.common.identity import pair_steps_of_frame
from nabrt.common.messages import PACINGS
from nabrt.common.run_store import RunStore
from nabrt.services.replay.history import TrackWindows, history_ms_for, plan_batches
from nabrt.services.replay.logic import Pacer, Window, frames_of, plans_for_frame

if TYPE_CHECKING:
    import zenoh

    from nabrt.common.logs import Log
    from nabrt.common.messages import Verdict

__all__ = ["Activity", "FleetReplay", "FleetResult", "ReplayResult", "Replayer", "merge_summaries"]

_log = logging.getLogger("nabrt.replay")


class Activity:
    """When a verdict last arrived (monotonic s), shared by the replayers of a fleet.

    A stall is judged on the whole run: while any log's verdicts come, the stages are alive and a log
    that waits for room in the shared window or behind other logs' steps is not resent."""

    def __init__(self) -> None:
        self.t = time.monotonic()

    def touch(self, now: float | None = None) -> None:
        self.t = time.monotonic() if now is None else now

    def idle_s(self) -> float:
        return time.monotonic() - self.t


class Membership:
    """Changes of the live workers of the services that hold per-shard state, shared by a fleet's
    replayers. Each worker receives only its shards' batches, so what was in flight to a worker that
    left (or hung past its lease) is lost: after a change (and ``settle_s`` for the new owners'
    subscriptions), a replayer resends its frames that still have unverified steps, instead of
    waiting for a stall."""

    SERVICES = ("predictor", "negotiation", "arbiter", "verdicts")

    def __init__(self, session: zenoh.Session, settle_s: float = 0.5, baseline_s: float = 2.0) -> None:
        from nabrt.common.zenoh_runtime import LivenessTracker

        self.settle_s = float(settle_s)
        self.generation = 0
        self.changed_at: float | None = None
        self._lock = threading.Lock()
        self._trackers = [LivenessTracker(session, name, self._changed) for name in self.SERVICES]
        self._baseline(session, float(baseline_s))

    def _baseline(self, session: zenoh.Session, timeout_s: float) -> None:
        """Start counting from the workers live now. The trackers learn them from the liveliness
        history, asynchronously: under load that can come after a fleet's first frames are out, and
        counted as a change it would make every replayer resend every unverified frame it had
        published (tests/test_replay_membership_start.py). So wait (at most ``timeout_s`` in all) until each tracker holds the workers a liveliness query
        finds, then reset the count."""
        from nabrt.common.zenoh_runtime import live_workers

        deadline = time.monotonic() + timeout_s
        for name, tracker in zip(self.SERVICES, self._trackers, strict=True):
            left = deadline - time.monotonic()
            if left <= 0:
                break
            live = live_workers(session, name, left)
            if live is None:
                _log.debug("membership: no liveliness answer for %s", name)
                continue
            tracker.wait_for(live.issubset, max(0.0, deadline - time.monotonic()))
        with self._lock:
            self.generation = 0
            self.changed_at = None

    def _changed(self, workers: frozenset[str]) -> None:
        with self._lock:
            self.generation += 1
            self.changed_at = time.monotonic()

    def latest(self) -> tuple[int, float | None]:
        """(how many changes so far, when the last one was seen)."""
        with self._lock:
            return self.generation, self.changed_at

    def close(self) -> None:
        for t in self._trackers:
            t.close()


class _Stalled(Exception):
    """The stages stopped answering while frames were still to be published (see ``_heal_if_stalled``)."""


@dataclass
class ReplayResult:
    """What happened: the summary (the store's if reachable, else the replay's own), latencies."""

    summary: dict[str, Any]
    complete: bool
    resent_frames: int
    frame_to_verdict_ms: list[float] = field(default_factory=list)
    # real-time pacing: from the frame's due time (the pacer's schedule) to its verdicts, which also
    # counts the time a frame waited for room in the window (what a car would see); empty at max speed
    schedule_to_verdict_ms: list[float] = field(default_factory=list)
    missing: list[tuple[str, int, int, int]] = field(default_factory=list)
    wall_s: float = 0.0
    reason: str = ""  # why the wait ended without every verdict ("" when complete)


class Replayer:
    """Publishes one log into one run over an open session."""

    def __init__(
        self,
        session: zenoh.Session,
        cfg: Config,
        log: Log,
        run: str,
        pairs: Sequence[tuple[int, int]],
        *,
        speed: float = float("inf"),
        window: int | Window = 2048,
        frames_ahead: int = 20,
        log_name: str | None = None,
        stall_s: float | None = None,
        max_resends: int = 5,
        t_range_ms: tuple[int, int] | None = None,
        progress: Callable[[int, int, int], None] | None = None,
        mode: str = "new",
        pacing: str | None = None,
        claim_id: str | None = None,
        own_verdict_subscriber: bool = True,
        activity: Activity | None = None,
        max_lead_s: float | None = None,
        membership: Membership | None = None,
        follow_workers: bool = True,
    ) -> None:
        from nabrt.common import keys

        self.session = session
        self.cfg = cfg
        self.log = log
        self.run = keys.check_part(run, "run")
        if mode not in ("new", "overwrite", "append"):
            raise ValueError(f"mode must be new, overwrite or append, got {mode!r}")
        self.mode = mode  # the verdict store's claim (services/verdicts/client.claim_run)
        # a fleet's replayers share one claim id, so a "new" run is granted to all of its logs
        self.claim_id = claim_id or uuid.uuid4().hex[:16]
        self.pairs = [(int(e), int(o)) for e, o in pairs]
        self._pairset = set(self.pairs)
        self.speed = speed
        # offline (max speed): paced by the window alone, so the arbiter waits for live stages
        # instead of timing steps out; realtime (any finite speed): the deadlines apply
        self.pacing = pacing or ("offline" if math.isinf(speed) else "realtime")
        if self.pacing not in PACINGS:
            raise ValueError(f"pacing must be one of {', '.join(PACINGS)}, got {self.pacing!r}")
        # False: a FleetReplay decodes the run's verdicts once and hands this log's to accept()
        self.own_verdict_subscriber = own_verdict_subscriber
        self.activity = activity if activity is not None else Activity()
        # the stages' live workers (a fleet shares one and sets it, follow_workers=False; else the
        # replayer follows them itself while it runs)
        self.membership = membership
        self._own_membership = membership is None and follow_workers
        self._membership_seen = 0
        self.frames = frames_of(log, run, log_name=log_name, t_range_ms=t_range_ms)
        self.log_name = self.frames[0].log if self.frames else (log_name or "log")
        # every track's samples, for the history window each PlanBatch carries
        self.windows = TrackWindows(self.frames)
        self.history_ms = history_ms_for(cfg)
        self.window = window if isinstance(window, Window) else Window(max(1, int(window)))
        # Frames whose pair-steps are not all verified yet, at most ``frames_ahead`` (log time runs
        # at most that many frames ahead of the slowest stage, whose buffers are in log time).
        self.frames_ahead = max(1, int(frames_ahead))
        # No frame (with pair-steps or not) goes out more than this much log time after the oldest
        # frame still unverified: the negotiation keeps horizon + 1 s of frames, and a log whose last
        # pair-steps are followed by step-less frames would otherwise run ahead and push the frames
        # still waiting for their predictions out of its buffer (they then never get a result)
        lead = 0.5 * (cfg.negotiation.horizon_s + 1.0) if max_lead_s is None else float(max_lead_s)
        if not lead > 0:
            raise ValueError(f"max_lead_s must be > 0, got {max_lead_s!r}")
        self.max_lead_ms = 1000.0 * lead
        self._ts_of = {f.seq: int(f.timestamp_ms) for f in self.frames}
        self._remaining: dict[int, int] = {}
        self._cv = threading.Condition(threading.Lock())
        self.store = RunStore(run)
        self.store.on_control(self.log_name, "start", self.pairs)
        self.stall_s = (
            stall_s
            if stall_s is not None
            else max(
                5.0,
                3.0
                * (cfg.timeouts.prediction_ms + cfg.timeouts.negotiation_ms + cfg.timeouts.lookup_ms)
                / 1000.0,
            )
        )
        self.max_resends = max_resends
        self.progress = progress
        self._lock = threading.Lock()
        self._published_at: dict[int, float] = {}
        self._due_at: dict[int, float] = {}  # real-time pacing: when the pacer scheduled the frame
        self._latencies: list[float] = []
        self._sched_latencies: list[float] = []
        self._verified = 0
        self._resent = 0
        self._n_steps_of: dict[int, int] = {}
        self._subs: list[Any] = []
        self._reason = ""
        self._publish_resends = 0  # fruitless resends in a row while publishing waits for room
        self._verified_at_resend = 0

    # -- wire ---------------------------------------------------------------------------------
    def _control(self, kind: str) -> Any:
        from nabrt.common.messages import RunControl

        return RunControl(
            run=self.run,
            log=self.log_name,
            kind=kind,
            pairs=tuple(self.pairs),
            n_frames=len(self.frames),
            last_seq=len(self.frames) - 1,
            pacing=self.pacing,
        )

    def _on_verdict(self, sample: Any) -> None:
        from nabrt.common.messages import MessageError, verdicts_of

        try:
            vs = verdicts_of(sample.payload.to_bytes())  # a VerdictBatch (H3) or a single Verdict
        except MessageError:
            return
        for v in vs:
            self.accept(v)

    def accept(self, v: Verdict) -> None:
        """A verdict of the run: counted when it is one of this log's published pair-steps."""
        if v.log != self.log_name:
            return
        now = time.monotonic()
        with self._lock:
            expected = v.seq in self._published_at and (v.ego, v.other) in self._pairset
            if not expected:
                return
            new = self.store.on_verdict(v)
            if new:
                self._verified += 1
                self.activity.touch(now)
                self._latencies.append((now - self._published_at[v.seq]) * 1000.0)
                due = self._due_at.get(v.seq)
                if due is not None:
                    self._sched_latencies.append((now - due) * 1000.0)
        if new:
            with self._cv:
                left = self._remaining.get(v.seq, 0) - 1
                if left <= 0:
                    self._remaining.pop(v.seq, None)
                else:
                    self._remaining[v.seq] = left
                self._cv.notify_all()
            self.window.done(1)

    def _router_connected(self) -> bool:
        try:
            return bool(list(self.session.info.routers_zid())) or bool(list(self.session.info.peers_zid()))
        except Exception:
            return True

    def _publish_frame(self, frame: Any) -> None:
        from nabrt.common import keys
        from nabrt.common import zenoh_runtime as zr

        present = pair_steps_of_frame((a.track_id for a in frame.agents), self.pairs)
        plans = plans_for_frame(self.log, frame, present, self.cfg)
        # routed: one PlanBatch per shard with present pairs (its pairs, their cars' states and
        # histories, the egos' plans): the stages' workers read nothing else; then the frame, once,
        # for observers
        n_shards = self.cfg.service.n_shards
        for b in plan_batches(frame, plans, present, n_shards, self.windows, self.history_ms, run=self.run):
            zr.put(self.session, keys.batch("plan", self.run, b.shard, b.log, b.seq), b, zr.QOS_OUTPUT)
        zr.put(self.session, keys.frames(self.run, frame.log), frame, zr.QOS_STREAM)

    # -- the replay ---------------------------------------------------------------------------
    def run_replay(self, wait: bool = False, wait_timeout_s: float | None = None) -> ReplayResult:
        from nabrt.common import keys
        from nabrt.common import zenoh_runtime as zr
        from nabrt.services.verdicts.client import claim_run

        t_start = time.monotonic()
        # refused (RunClaimRefused) when the store holds the run and mode does not allow adding to it
        if claim_run(self.session, self.cfg, self.run, self.log_name, self.mode, self.claim_id) is None:
            _log.warning("no verdict store answered the claim of run %s: the run id is not checked", self.run)
        start_msg = self._control("start")
        if self._own_membership:
            self.membership = Membership(self.session)
        if self.own_verdict_subscriber:
            self._subs.append(self.session.declare_subscriber(keys.verdict_all(self.run), self._on_verdict))
        self._subs.append(
            zr.declare_safe_queryable(
                self.session, keys.control(self.run), lambda req: start_msg, None, name="control"
            )
        )
        try:
            time.sleep(0.05)  # let the subscriber declarations reach the router
            zr.put(self.session, keys.control(self.run), start_msg, zr.QOS_CONTROL)
            pacer = Pacer(self.speed)
            total = len(self.frames)
            for i, frame in enumerate(self.frames):
                n = len(pair_steps_of_frame((a.track_id for a in frame.agents), self.pairs))
                self._n_steps_of[frame.seq] = n
                pacer.wait(frame.timestamp_ms)
                if math.isfinite(self.speed):
                    self._due_at[frame.seq] = _due(pacer, frame.timestamp_ms, self.speed)
                self._wait_for_lead(frame)
                if n:
                    while not self.window.add(n, timeout_s=0.25):
                        self._heal_if_stalled()
                    while True:
                        with self._cv:
                            if len(self._remaining) < self.frames_ahead:
                                self._remaining[frame.seq] = n
                                break
                            self._cv.wait(0.25)
                        self._heal_if_stalled()
                with self._lock:
                    self.store.on_frame(frame.log, frame.seq, (a.track_id for a in frame.agents))
                    self._published_at[frame.seq] = time.monotonic()
                    if n and self._verified == 0 and i == 0:
                        self.activity.touch()
                self._heal_after_membership_change()
                self._publish_with_router(frame)
                if self.progress is not None:
                    self.progress(i + 1, total, self._verified)
            # The end marker follows the run's last verdicts when they come within stall_s: services
            # may release a log's state on it while earlier frames still sit in their queues.
            # (this log's own frames: a fleet's window is shared with other logs, and its verdicts may
            # come late behind theirs; waiting lasts while any verdict of the run keeps coming)
            drain_until = time.monotonic() + self.stall_s
            while time.monotonic() < drain_until or self.activity.idle_s() < self.stall_s:
                with self._cv:
                    if not self._remaining:
                        break
                    self._cv.wait(0.05)
                self._heal_after_membership_change()
            zr.put(self.session, keys.control(self.run), self._control("end"), zr.QOS_CONTROL)
            with self._lock:
                self.store.on_control(
                    self.log_name, "end", self.pairs, len(self.frames), len(self.frames) - 1
                )
            complete = True
            if wait:
                complete = self._wait_all(wait_timeout_s)
        except _Stalled as exc:
            self._reason = str(exc)
            complete = False
            _log.error("replay of %s into run %s: %s", self.log_name, self.run, exc)
        finally:
            for s in self._subs:
                try:
                    s.undeclare()
                except Exception:
                    pass
            if self._own_membership and self.membership is not None:
                self.membership.close()
                self.membership = None
        with self._lock:
            summary = self.store.summary()
            missing = self.store.missing()
            lat = list(self._latencies)
            sched = list(self._sched_latencies)
        summary["frame_to_verdict_ms"] = _pcts(lat)
        if sched:
            summary["schedule_to_verdict_ms"] = _pcts(sched)
        summary["resent_frames"] = self._resent
        return ReplayResult(
            summary=summary,
            complete=complete and not missing if wait else complete,
            resent_frames=self._resent,
            frame_to_verdict_ms=lat,
            schedule_to_verdict_ms=sched,
            missing=missing,
            wall_s=time.monotonic() - t_start,
            reason=self._reason,
        )

    def _wait_for_lead(self, frame: Any) -> None:
        """Until ``frame`` is at most ``max_lead_ms`` of log time after the oldest unverified frame."""
        t = int(frame.timestamp_ms)
        while True:
            with self._cv:
                if not self._remaining or t - self._ts_of[min(self._remaining)] <= self.max_lead_ms:
                    return
                self._cv.wait(0.25)
            self._heal_if_stalled()

    def _publish_with_router(self, frame: Any) -> None:
        if not self._router_connected():
            _log.warning("router unreachable: pausing the replay until it is back")
            while not self._router_connected():
                time.sleep(0.05)
            _log.warning("router back: resending unverified frames")
            self._resend()
        self._publish_frame(frame)

    def _unverified_frames(self) -> list[int]:
        with self._lock:
            return self._unverified_frames_locked()

    def _unverified_frames_locked(self) -> list[int]:
        return sorted({m[3] for m in self.store.missing()})

    def resend_frames(
        self, seqs: Sequence[int], *, start_marker: bool = True, end_marker: bool = False
    ) -> int:
        """Publish the start marker again (``start_marker``), then the frames ``seqs`` of this log
        (those it holds), then the end marker (``end_marker``: after the replay, so the stages may
        free the log again): the stages recompute their pair-steps even where they think them done,
        and the arbiters publish their verdicts again. Returns how many frames went out."""
        from nabrt.common import keys
        from nabrt.common import zenoh_runtime as zr

        by_seq = {f.seq: f for f in self.frames}
        if start_marker:
            zr.put(self.session, keys.control(self.run), self._control("start"), zr.QOS_CONTROL)
        n = 0
        for s in seqs:
            if s in by_seq:
                self._publish_frame(by_seq[s])
                n += 1
        if end_marker:
            zr.put(self.session, keys.control(self.run), self._control("end"), zr.QOS_CONTROL)
        self._resent += n
        self.activity.touch()
        return n

    def _resend(self) -> int:
        seqs = self._unverified_frames()
        self.resend_frames(seqs)
        if seqs:
            with self._lock:
                miss = self.store.missing()
            _log.warning(
                "resent %d frames with unverified pair-steps (%d steps, e.g. %s)",
                len(seqs),
                len(miss),
                miss[:5],
            )
        return len(seqs)

    def _heal_after_membership_change(self) -> int:
        """After the live workers of a stage changed (``Membership``; once the new owners had
        ``settle_s`` to subscribe): resend the frames published before the change whose steps are
        still unverified (what was in flight to a worker that left is lost). Returns how many."""
        m = self.membership
        if m is None:
            return 0
        gen, at = m.latest()
        if gen == self._membership_seen or at is None or time.monotonic() - at < m.settle_s:
            return 0
        self._membership_seen = gen
        with self._lock:
            seqs = [s for s in self._unverified_frames_locked() if self._published_at.get(s, math.inf) < at]
        if not seqs:
            return 0
        by_seq = {f.seq: f for f in self.frames}
        for s in seqs:
            if s in by_seq:
                self._publish_frame(by_seq[s])
        self._resent += len(seqs)
        _log.warning("workers changed: resent %d frames with unverified pair-steps", len(seqs))
        return len(seqs)

    def _heal_if_stalled(self) -> None:
        """While publishing waits for room: resend after a change of the stages' workers, after a
        router outage, and after ``stall_s`` without a verdict; past ``max_resends`` fruitless
        resends, :class:`_Stalled` ends the replay (a dead stage would otherwise keep the window
        full for ever)."""
        self._heal_after_membership_change()
        if not self._router_connected():
            while not self._router_connected():
                time.sleep(0.05)
            time.sleep(0.2)  # let subscriptions come back through the new router session
            self._resend()
            return
        with self._lock:
            stalled = self.activity.idle_s() > self.stall_s
            verified = self._verified
        if not stalled:
            return
        if verified > self._verified_at_resend:
            self._publish_resends = 0  # verdicts came after the last resend: it was not fruitless
        if self._publish_resends >= self.max_resends:
            raise _Stalled(
                f"no progress after {self._publish_resends} resends while publishing "
                f"(window of {self.window.limit} pair-steps full)"
            )
        self._publish_resends += 1
        self._verified_at_resend = verified
        self._resend()

    def _wait_all(self, timeout_s: float | None) -> bool:
        from nabrt.common import keys
        from nabrt.common import zenoh_runtime as zr

        deadline = None if timeout_s is None else time.monotonic() + timeout_s
        resends = 0
        while True:
            with self._lock:
                done = self.store.missing_count() == 0
            if done:
                return True
            self._heal_after_membership_change()
            if deadline is not None and time.monotonic() > deadline:
                self._reason = f"wait timed out after {timeout_s} s"
                return False
            if not self._router_connected():
                while not self._router_connected():
                    time.sleep(0.05)
                time.sleep(0.2)
                self._resend()
                zr.put(self.session, keys.control(self.run), self._control("end"), zr.QOS_CONTROL)
                continue
            stalled = self.activity.idle_s() > self.stall_s
            if stalled:
                if resends >= self.max_resends:
                    self._reason = f"no progress after {resends} resends"
                    return False
                resends += 1
                self._resend()
                zr.put(self.session, keys.control(self.run), self._control("end"), zr.QOS_CONTROL)
            time.sleep(0.02)


def _due(pacer: Pacer, timestamp_ms: int, speed: float) -> float:
    """The monotonic time ``pacer`` scheduled a frame of ``timestamp_ms`` for (its first frame's: now)."""
    t0_wall, t0_log = getattr(pacer, "_t0_wall", None), getattr(pacer, "_t0_log", None)
    if t0_wall is None or t0_log is None:
        return time.monotonic()
    return t0_wall + (int(timestamp_ms) - t0_log) / 1000.0 / speed


def _pcts(xs: list[float]) -> dict[str, float]:
    if not xs:
        return {}
    a = np.asarray(xs)
    return {
        "p50": float(np.percentile(a, 50)),
        "p99": float(np.percentile(a, 99)),
        "max": float(a.max()),
        "n": int(a.size),
    }


@dataclass
class FleetResult:
    """A fleet replay: the merged summary, each log's own result, what is missing overall."""

    summary: dict[str, Any]
    complete: bool
    results: dict[str, ReplayResult]  # by log name (as in the frames)
    missing: list[tuple[str, int, int, int]] = field(default_factory=list)
    resent_frames: int = 0
    wall_s: float = 0.0
    reason: str = ""  # the first log's reason for ending incomplete ("" when complete)


@dataclass
class FleetProgress:
    """What the fleet's one progress view shows."""

    frames: int  # published so far, all logs
    total_frames: int
    verified: int  # pair-steps with verdicts, all logs
    total_steps: int
    logs_done: int
    logs: int


def merge_summaries(summaries: Sequence[dict[str, Any]], run: str) -> dict[str, Any]:
    """One run summary (RunStore.summary's keys) from per-log summaries: counts add up, the log lists
    join, ``ended`` holds when every log ended. Latency percentiles are left to the caller (they do
    not add)."""
    out: dict[str, Any] = {
        "run": run,
        "logs": sorted({lg for s in summaries for lg in s.get("logs", [])}),
        "ended": bool(summaries) and all(bool(s.get("ended")) for s in summaries),
    }
    for k in ("pairs", "steps", "verified", "missing", "degraded", "duplicates", "rejected_untrusted"):
        out[k] = sum(int(s.get(k, 0) or 0) for s in summaries)
    monitors: dict[str, dict[str, int]] = {}
    for s in summaries:
        for m, counts in (s.get("monitors") or {}).items():
            acc = monitors.setdefault(m, {})
            for name, n in counts.items():
                acc[name] = acc.get(name, 0) + int(n)
    out["monitors"] = monitors
    return out


class FleetReplay:
    """Many logs into one run at once over one session: one :class:`Replayer` per log, a shared
    window (pair-steps in flight over all logs), one claim id (a ``new`` run is granted to every log
    of the fleet), one verdict subscriber decoding each verdict once, and one stall clock
    (:class:`Activity`), so a log that waits behind the others is not taken for a dead stage.

    ``concurrency`` bounds the logs in flight at once (0: all of them); with ``wait`` a log's slot is
    held until its verdicts are in, so memory and queues stay bounded by the window either way.
    """

    def __init__(
        self,
        session: zenoh.Session,
        cfg: Config,
        logs: Sequence[tuple[Log, Sequence[tuple[int, int]]]],
        run: str,
        *,
        speed: float = float("inf"),
        window: int = 4096,
        frames_ahead: int = 20,
        concurrency: int = 0,
        stall_s: float | None = None,
        max_resends: int = 5,
        progress: Callable[[FleetProgress], None] | None = None,
        mode: str = "new",
        pacing: str | None = None,
    ) -> None:
        if not logs:
            raise ValueError("a fleet replay needs at least one log")
        if concurrency < 0:
            raise ValueError(f"concurrency must be >= 0 (0: every log at once), got {concurrency}")
        self.session = session
        self.run = run
        self.window = Window(max(1, int(window)))
        self.activity = Activity()
        self.membership: Membership | None = None  # while run_fleet runs
        self.claim_id = uuid.uuid4().hex[:16]
        self.progress = progress
        self._lock = threading.Lock()
        self._seen: dict[str, tuple[int, int, int]] = {}
        self._done: set[str] = set()
        self.replayers: list[Replayer] = []
        for log, pairs in logs:
            name = log.name
            rep = Replayer(
                session,
                cfg,
                log,
                run,
                pairs,
                speed=speed,
                window=self.window,
                frames_ahead=frames_ahead,
                stall_s=stall_s,
                max_resends=max_resends,
                progress=self._progress_of(name),
                mode=mode,
                pacing=pacing,
                claim_id=self.claim_id,
                own_verdict_subscriber=False,
                activity=self.activity,
                follow_workers=False,
            )
            self.replayers.append(rep)
        names = [r.log_name for r in self.replayers]
        dup = sorted({n for n in names if names.count(n) > 1})
        if dup:
            raise ValueError(f"two logs of the fleet have the same name: {', '.join(dup[:5])}")
        self.concurrency = len(self.replayers) if concurrency == 0 else min(concurrency, len(self.replayers))
        self.by_log = {r.log_name: r for r in self.replayers}
        self.total_frames = sum(len(r.frames) for r in self.replayers)
        self.total_steps = sum(
            len(pair_steps_of_frame((a.track_id for a in f.agents), r.pairs))
            for r in self.replayers
            for f in r.frames
        )

    def _progress_of(self, name: str) -> Callable[[int, int, int], None]:
        def cb(i: int, total: int, verified: int) -> None:
            with self._lock:
                self._seen[name] = (i, total, verified)
            self._report()

        return cb

    def _report(self) -> None:
        if self.progress is None:
            return
        with self._lock:
            frames = sum(i for i, _, _ in self._seen.values())
            done = len(self._done)
        verified = sum(r._verified for r in self.replayers)
        self.progress(
            FleetProgress(frames, self.total_frames, verified, self.total_steps, done, len(self.replayers))
        )

    def _on_verdict(self, sample: Any) -> None:
        from nabrt.common.messages import MessageError, verdicts_of

        try:
            vs = verdicts_of(sample.payload.to_bytes())  # a VerdictBatch (H3) or a single Verdict
        except MessageError:
            return
        for v in vs:
            rep = self.by_log.get(v.log)
            if rep is not None:
                rep.accept(v)

    def resend_steps(self, steps: Iterable[Sequence[Any]]) -> int:
        """Resend the frames of ``steps`` (``[log, ego, other, seq]``, as ``VerdictClient.missing``
        lists them): the heal for verdicts the replay saw but the verdict store did not (a store whose
        session dropped for a moment misses what was published meanwhile, and nobody else resends
        it). Steps of logs this fleet does not hold are ignored. Returns how many frames went out."""
        seqs_of: dict[str, set[int]] = {}
        for step in steps:
            log, _ego, _other, seq = step
            seqs_of.setdefault(str(log), set()).add(int(seq))
        return sum(
            r.resend_frames(sorted(seqs_of[r.log_name]), end_marker=True)
            for r in self.replayers
            if r.log_name in seqs_of
        )

    def run_fleet(self, wait: bool = False, wait_timeout_s: float | None = None) -> FleetResult:
        """Replay every log (``concurrency`` at a time); with ``wait``, until each has its verdicts.

        A claim refused by the verdict store (``RunClaimRefused``) is raised after every started
        log has finished."""
        from nabrt.common import keys

        t0 = time.monotonic()
        sub = self.session.declare_subscriber(keys.verdict_all(self.run), self._on_verdict)
        self.membership = Membership(self.session)
        for r in self.replayers:
            r.membership = self.membership
        slots = threading.Semaphore(self.concurrency)
        results: dict[str, ReplayResult] = {}
        errors: list[BaseException] = []

        def one(rep: Replayer) -> None:
            with slots:
                if errors:
                    return
                try:
                    results[rep.log_name] = rep.run_replay(wait=wait, wait_timeout_s=wait_timeout_s)
                except BaseException as exc:  # a refused claim, or a bug: reported after the join
                    errors.append(exc)
                finally:
                    with self._lock:
                        self._done.add(rep.log_name)
                    self._report()

        threads = [
            threading.Thread(target=one, args=(r,), name=f"replay-{i}", daemon=True)
            for i, r in enumerate(self.replayers)
        ]
        try:
            for t in threads:
                t.start()
            for t in threads:
                t.join()
        finally:
            try:
                sub.undeclare()
            except Exception:
                pass
            self.membership.close()
            for r in self.replayers:
                r.membership = None
        if errors:
            raise errors[0]
        ordered = [results[r.log_name] for r in self.replayers]
        summary = merge_summaries([r.summary for r in ordered], self.run)
        lat = [x for r in ordered for x in r.frame_to_verdict_ms]
        summary["frame_to_verdict_ms"] = _pcts(lat)
        sched = [x for r in ordered for x in r.schedule_to_verdict_ms]
        if sched:
            summary["schedule_to_verdict_ms"] = _pcts(sched)
        resent = sum(r.resent_frames for r in ordered)
        summary["resent_frames"] = resent
        missing = [m for r in ordered for m in r.missing]
        reasons = [f"{r.log_name}: {res.reason}" for r, res in zip(self.replayers, ordered) if res.reason]
        return FleetResult(
            summary=summary,
            complete=all(r.complete for r in ordered),
            results=results,
            missing=missing,
            resent_frames=resent,
            wall_s=time.monotonic() - t0,
            reason=reasons[0] if reasons else "",
        )
