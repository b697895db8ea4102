"""The base every nabrt service builds on: session, liveliness, stats, shards, shutdown.

A service is a thin Zenoh shell around pure logic. Subclass :class:`Service`, declare
subscribers and queryables in :meth:`Service.setup` through the ``self.subscribe`` /
``self.queryable`` helpers (they validate, count and never crash), publish with
``self.put``, and ask ``self.owns(shard)`` whether this worker computes a shard. The base
class declares the liveliness token ``@nabrt/alive/<name>/<worker>``, answers
``@nabrt/svc/<name>/<worker>/stats`` with JSON (requests, errors, processing time, last error,
per endpoint, plus the service's own counters), tracks the live workers of its service and
shuts down cleanly on SIGINT/SIGTERM.

Example::

    from nabrt.common.service import Service
    from nabrt.common import keys, messages as msg

    class Echo(Service):
        def setup(self) -> None:
            self.subscribe(keys.frames_all("run1"), self.on_frame, name="frames")

        def on_frame(self, key: str, payload: bytes) -> None:
            frame = msg.Frame.from_wire(payload)   # a MessageError is counted, not fatal
            shard = keys.shard_of(keys.track_key(frame.log, 0), self.cfg.service.n_shards)
            if self.owns(shard):
                self.stats.incr("frames_owned")

    def serve(cfg, worker=None) -> int:
        return Echo(cfg, "echo", worker).run_forever()
"""

from __future__ import annotations

import contextlib
import json
import logging
import os
import queue
import re
import socket
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, TypeVar

import zenoh

from nabrt.common import keys
from nabrt.common import zenoh_runtime as zr
from nabrt.common.config import Config
from nabrt.common.messages import Frame, Message, RunControl
from nabrt.common.zenoh_runtime.router import install_stop_signals, restore_signals

M = TypeVar("M", bound=Message)

DROPPED = False
"""What a shard-stream handler returns for an input it did not use (counted as ``dropped``)."""


@dataclass
class _ShardStream:
    """One kind of routed input (``frames``, ``pred``, ...) and its per-shard subscribers."""

    kind: str
    endpoint: str
    handler: Callable[[str, bytes], object]
    linger_s: float
    subs: dict[int, Any] = field(default_factory=dict)
    lingering: dict[int, float] = field(default_factory=dict)  # shard -> undeclare at (monotonic s)


__all__ = ["CoreService", "Service", "default_worker_name"]

log = logging.getLogger(__name__)


def default_worker_name(name: str) -> str:
    """``<name>-<host>-<pid>``, made key-safe: unique per process on a machine."""
    host = re.sub(r"[^A-Za-z0-9_.-]", "-", socket.gethostname())[:40] or "host"
    return f"{name}-{host}-{os.getpid()}"


class Service:
    """Base of a service worker. Lifecycle: ``start()`` → ``setup()`` … ``stop()``.

    ``run_forever()`` starts, waits for SIGINT/SIGTERM (or :meth:`request_stop`), stops and
    returns the exit code 0. Usable as a context manager (start/stop) in tests and in-process.
    Pass ``session`` to share an existing session (it is then not closed by ``stop``).
    """

    def __init__(
        self, cfg: Config, name: str, worker: str | None = None, *, session: zenoh.Session | None = None
    ) -> None:
        self.cfg = cfg
        self.name = keys.check_part(name, "service name")
        self.worker = keys.check_part(worker or default_worker_name(name), "worker name")
        self.stats = zr.Stats()
        self.session: zenoh.Session = session  # type: ignore[assignment]
        self._own_session = session is None
        self._stop = threading.Event()
        self._declared: list[Any] = []
        self._token: Any = None
        self._tracker: zr.LivenessTracker | None = None
        self._started = False
        self._ready = False  # setup() done: on_workers_changed may run
        self._owned: frozenset[int] = frozenset()
        self._owned_notified: frozenset[int] = frozenset()  # owned shards as of the last hook call
        self._followed: frozenset[int] | None = None  # shards the routed subscribers follow
        self._owned_lock = threading.Lock()
        self._last_live: frozenset[str] = frozenset()
        # inputs of queued subscribers, in arrival order: (endpoint, handler, key, payload)
        self._work: queue.SimpleQueue[tuple[str, Callable[[str, bytes], object], str, bytes]] | None = None
        self._work_thread: threading.Thread | None = None
        self._in_burst = False  # the work thread is handling a burst (until after_queued_batch returns)
        self._streams: list[_ShardStream] = []
        self._inputs: set[str] = set()  # endpoint names of the subscribers (stats: traffic.by_input)
        self._streams_lock = threading.RLock()
        self._cpu0 = time.process_time()

    # -- hooks for subclasses ------------------------------------------------------------
    def setup(self) -> None:
        """Declare subscribers, queryables and publishers (called once the session is open)."""

    def teardown(self) -> None:
        """Release what ``setup`` acquired beyond the declared handlers (called by ``stop``)."""

    def on_workers_changed(self, workers: frozenset[str], owned: frozenset[int]) -> None:
        """The live worker set (and so this worker's shards) changed: take over or drop work.

        Called once right after ``setup`` with the current set, then on every change, on a
        Zenoh callback thread (keep it short; hand heavy work to your own thread).
        """

    def on_shards_gained(self, gained: frozenset[int]) -> None:
        """Shards this worker took over from a departed one (never the whole set at once, which
        is a start or a router restart): recompute their unfinished work from buffered input.
        Runs on its own daemon thread, so it may be slow."""

    def extra_stats(self) -> dict[str, Any]:
        """Service-specific figures merged into the stats reply."""
        return {}

    def shards_to_follow(self, workers: frozenset[str], owned: frozenset[int]) -> frozenset[int]:
        """The shards whose routed inputs (:meth:`subscribe_shards`) this worker takes among the live
        ``workers``: those it owns; a store keeping replicas of other workers' shards takes more."""
        return owned

    def after_queued_batch(self) -> None:
        """Called on the work thread after each burst of queued inputs (see ``subscribe(queued=True)``):
        e.g. compute, in one batch, what those inputs made ready."""

    def inputs_pending(self) -> bool:
        """Whether queued inputs are waiting or the work thread is in a burst (its
        :meth:`after_queued_batch` has not returned yet)."""
        return self._in_burst or (self._work is not None and not self._work.empty())

    # -- lifecycle -------------------------------------------------------------------------
    def start(self) -> Service:
        """Open the session (waits for the router), declare stats and liveliness, run ``setup``.

        Returns without starting if a stop is requested while it waits for the router.
        """
        if self._started:
            return self
        if self.session is None:
            session = zr.open_interruptible(self.cfg, self._stop)
            if session is None:  # SIGINT/SIGTERM while waiting for the router
                return self
            self.session = session
        self._started = True
        try:
            self._recompute_owned(frozenset({self.worker}))
            self._tracker = zr.LivenessTracker(self.session, self.name, on_change=self._workers_changed)
            self._declared.append(
                zr.declare_safe_queryable(
                    self.session,
                    keys.stats(self.name, self.worker),
                    lambda req: self.stats_reply(),
                    None,
                    name="stats",
                )
            )
            self.setup()
            self._token = zr.declare_alive(self.session, self.name, self.worker)
        except BaseException:
            log.exception("service %s worker %s: start failed", self.name, self.worker)
            self.stop()  # undeclare what was declared, close the session, then re-raise
            raise
        with self._owned_lock:
            self._ready = True
        self._workers_changed(self._tracker.workers(), force=True)
        log.info("service %s worker %s started", self.name, self.worker)
        return self

    def request_stop(self) -> None:
        """Ask ``run_forever`` to return (thread-safe, callable from signal handlers)."""
        self._stop.set()

    @property
    def stopping(self) -> bool:
        return self._stop.is_set()

    def stop(self) -> None:
        """Leave (token first, so peers re-shard at once), undeclare everything, close the session."""
        self._stop.set()
        if not self._started:
            return
        self._started = False
        self._ready = False
        for obj in [self._token, *reversed(self._declared)]:
            if obj is not None:
                with contextlib.suppress(Exception):
                    obj.undeclare()
        self._token = None
        self._declared.clear()
        with self._streams_lock:
            for st in self._streams:
                for sub in st.subs.values():
                    with contextlib.suppress(Exception):
                        sub.undeclare()
                st.subs.clear()
                st.lingering.clear()
            self._followed = None
        if self._work_thread is not None:
            self._work_thread.join(timeout=5.0)
            self._work_thread = None
        if self._tracker is not None:
            self._tracker.close()
            self._tracker = None
        try:
            self.teardown()
        except Exception:
            log.exception("service %s: teardown failed", self.name)
        if self._own_session and self.session is not None:
            with contextlib.suppress(Exception):
                self.session.close()
            self.session = None  # type: ignore[assignment]
        log.info("service %s worker %s stopped", self.name, self.worker)

    def run_forever(self) -> int:
        """Start, serve until SIGINT/SIGTERM or :meth:`request_stop`, stop; returns 0.

        The signal handlers are installed first, so a service still waiting for its router
        also stops cleanly.
        """
        previous = install_stop_signals(self._stop)
        try:
            self.start()
            while not self._stop.wait(0.5):
                pass
            return 0
        finally:
            self.stop()
            restore_signals(previous)

    def __enter__(self) -> Service:
        return self.start()

    def __exit__(self, *exc: Any) -> None:
        self.stop()

    # -- shards ----------------------------------------------------------------------------
    def _recompute_owned(self, workers: frozenset[str]) -> frozenset[int]:
        owned = keys.owned_shards(self.worker, workers, self.cfg.service.n_shards)
        with self._owned_lock:
            self._owned = owned
        self.stats.set("owned_shards", len(owned))
        self.stats.set("live_workers", len(workers | {self.worker}))
        return owned

    def _workers_changed(self, workers: frozenset[str], force: bool = False) -> None:
        if not self._started:
            return
        live = workers | {self.worker}
        before = self.owned_shards()
        owned = self._recompute_owned(live)
        follow = self.shards_to_follow(live, owned)
        if follow != self._followed or force:
            self._sync_streams(follow)
        if not self._ready or (owned == before and not force and live == self._last_live):
            self._last_live = live
            return
        self._last_live = live
        log.info("service %s: live workers %s; %d shards owned", self.name, sorted(live), len(owned))
        try:
            self.on_workers_changed(live, owned)
        except Exception:
            log.exception("service %s: on_workers_changed failed", self.name)
            self.stats.incr("on_workers_changed_errors")
        gained = owned - self._owned_notified
        self._owned_notified = owned
        if gained and len(gained) < self.cfg.service.n_shards:
            threading.Thread(
                target=self._run_shards_gained, args=(gained,), daemon=True, name=f"{self.name}-takeover"
            ).start()

    def _run_shards_gained(self, gained: frozenset[int]) -> None:
        try:
            self.on_shards_gained(gained)
        except Exception:
            log.exception("service %s: on_shards_gained failed", self.name)
            self.stats.incr("on_shards_gained_errors")

    def live_workers(self) -> frozenset[str]:
        """The live workers of this service, this one included."""
        seen = self._tracker.workers() if self._tracker is not None else frozenset()
        return seen | {self.worker}

    def owned_shards(self) -> frozenset[int]:
        with self._owned_lock:
            return self._owned

    def owns(self, shard: int) -> bool:
        """Whether this worker computes ``shard`` (rendezvous hashing over the live workers)."""
        with self._owned_lock:
            return shard in self._owned

    def shard_of(self, key: str) -> int:
        """``keys.shard_of(key, cfg.service.n_shards)``."""
        return keys.shard_of(key, self.cfg.service.n_shards)

    # -- declarations (undeclared by stop) ---------------------------------------------------
    def subscribe(
        self,
        key: str,
        handler: Callable[[str, bytes], object],
        *,
        name: str | None = None,
        queued: bool = False,
    ) -> Any:
        """A safe subscriber (see :func:`common.zenoh_runtime.declare_safe_subscriber`).

        ``queued``: the sample is only queued on Zenoh's thread; the service's one work thread runs
        ``handler`` (the queued subscribers' inputs in the order they were queued, each subscriber's
        in its own arrival order; errors counted the same way)
        and calls :meth:`after_queued_batch` after each burst. Use it for handlers that may be slow:
        a handler that blocks holds up the session's receive path, and a link that reads nothing
        misses its lease, so the router drops the session (liveliness lost, shards moved, messages
        in flight lost). The queue is unbounded; upstream backpressure (the replay's window) bounds it.
        """
        endpoint = name or key
        self._inputs.add(endpoint)
        if queued:
            work = self._ensure_work()
            stats = self.stats

            def enqueue(k: str, payload: bytes) -> None:
                stats.incr("msgs_received")
                work.put((endpoint, handler, k, payload))

            sub = zr.declare_safe_subscriber(self.session, key, enqueue, zr.Stats(), name=endpoint)
        else:
            sub = zr.declare_safe_subscriber(self.session, key, handler, self.stats, name=name)
        self._declared.append(sub)
        return sub

    def _ensure_work(self) -> queue.SimpleQueue[tuple[str, Callable[[str, bytes], object], str, bytes]]:
        """The queue of the service's one work thread (started on first use)."""
        if self._work is None:
            self._work = queue.SimpleQueue()
            self._work_thread = threading.Thread(
                target=self._work_loop, name=f"{self.name}-work", daemon=True
            )
            self._work_thread.start()
        return self._work

    def _work_loop(self) -> None:
        work = self._work
        assert work is not None
        stats = self.stats
        while not self._stop.is_set():
            item: tuple[str, Callable[[str, bytes], object], str, bytes] | None
            try:
                item = work.get(timeout=0.2)
            except queue.Empty:
                self._expire_lingering()
                continue
            t0 = time.perf_counter()
            self._in_burst = True
            burst_end = time.monotonic() + 0.02
            while item is not None:  # what has queued up (at most ~20 ms of it), then one batch hook
                endpoint, handler, key, payload = item
                result = zr.run_sample_handler(endpoint, handler, key, payload, stats)
                if result is DROPPED:
                    stats.incr("msgs_dropped")
                elif result is not zr.HANDLER_FAILED:
                    stats.incr("msgs_processed")
                if time.monotonic() > burst_end:
                    break
                try:
                    item = work.get_nowait()
                except queue.Empty:
                    item = None
            try:
                self.after_queued_batch()
            except Exception:
                log.exception("service %s: after_queued_batch failed", self.name)
                stats.incr("after_queued_batch_errors")
            finally:
                self._in_burst = False
            stats.incr("busy_s", time.perf_counter() - t0)
            if self._streams:
                self._expire_lingering()

    # -- routed inputs: subscribers per owned shard ------------------------------------------------
    def subscribe_shards(
        self,
        kind: str,
        handler: Callable[[str, bytes], object],
        *,
        name: str | None = None,
        linger_s: float = 0.0,
    ) -> None:
        """Subscribe ``handler(key, payload)`` to ``nabrt/*/<kind>/<shard>/**`` for every shard this
        worker owns (:meth:`shards_to_follow`), and only those: the router then delivers a routed input
        only to its owner. The
        subscribers follow ownership (declared for gained shards, undeclared for lost ones
        ``linger_s`` later, e.g. to see the verdicts of steps handed over) before
        :meth:`on_workers_changed` and the takeover run. Handlers run queued on the work thread; one
        returning :data:`DROPPED` counts the input as dropped. The subscriber callbacks only queue,
        on Zenoh's thread (no Python thread per shard)."""
        st = _ShardStream(kind, name or kind, handler, float(linger_s))
        self._inputs.add(st.endpoint)
        keys.shard_stream(kind, 0)  # a bad kind fails here
        self._ensure_work()
        with self._streams_lock:
            self._streams.append(st)
            if self._followed is None:
                self._followed = self.shards_to_follow(self.live_workers(), self.owned_shards())
            self._sync_stream(st, self._followed, time.monotonic())

    def _declare_shard(self, st: _ShardStream, shard: int) -> Any:
        work = self._ensure_work()
        stats, endpoint, handler = self.stats, st.endpoint, st.handler
        put_kind = zenoh.SampleKind.PUT

        def on_sample(sample: zenoh.Sample) -> None:
            if sample.kind != put_kind:
                return
            stats.incr("msgs_received")
            work.put((endpoint, handler, str(sample.key_expr), sample.payload.to_bytes()))

        return self.session.declare_subscriber(
            keys.shard_stream(st.kind, shard), zenoh.handlers.Callback(on_sample, indirect=False)
        )

    def _sync_stream(self, st: _ShardStream, owned: frozenset[int], now: float) -> None:
        for shard in owned:
            st.lingering.pop(shard, None)
            if shard not in st.subs:
                st.subs[shard] = self._declare_shard(st, shard)
        for shard in [s for s in st.subs if s not in owned]:
            if st.linger_s > 0:
                st.lingering.setdefault(shard, now + st.linger_s)
            else:
                with contextlib.suppress(Exception):
                    st.subs.pop(shard).undeclare()

    def _sync_streams(self, owned: frozenset[int]) -> None:
        if self.session is None:
            return
        now = time.monotonic()
        with self._streams_lock:
            self._followed = owned
            for st in self._streams:
                try:
                    self._sync_stream(st, owned, now)
                except Exception:
                    log.exception("service %s: cannot follow the shards of %s", self.name, st.kind)
                    self.stats.incr("shard_subscribe_errors")
            self.stats.set("shard_subscribers", sum(len(st.subs) for st in self._streams))

    def _expire_lingering(self) -> None:
        now = time.monotonic()
        with self._streams_lock:
            for st in self._streams:
                for shard in [s for s, t in st.lingering.items() if t <= now]:
                    del st.lingering[shard]
                    sub = st.subs.pop(shard, None)
                    if sub is not None:
                        with contextlib.suppress(Exception):
                            sub.undeclare()

    def subscribe_messages(
        self,
        key: str,
        cls: type[M],
        handler: Callable[[M], object],
        *,
        name: str | None = None,
        queued: bool = False,
    ) -> Any:
        """:meth:`subscribe` to ``key`` with each payload decoded as ``cls`` first (``cls.from_wire``:
        a payload that does not decode raises ``MessageError``, counted as bad input) and handed to
        ``handler``."""

        def decoded(_key: str, payload: bytes) -> None:
            handler(cls.from_wire(payload))

        return self.subscribe(key, decoded, name=name, queued=queued)

    def subscribe_control_and_frames(
        self,
        on_control: Callable[[RunControl], object],
        on_frame: Callable[[Frame], object],
        *,
        all_shards: bool = True,
    ) -> None:
        """Queued subscribers to every run's control markers (``nabrt/*/control``, endpoint
        ``control``) and frames (``nabrt/*/frames/**``, endpoint ``frames``: every worker needs nearly
        every frame, so the replay sends each once; ``all_shards=False`` subscribes only the owned
        shards' routed copies, ``publish_frame(route_frames=True)``). A routed frame reaches
        ``on_frame`` once (the other shards' copies are dropped by key, undecoded) and again when the
        replay resends it (:class:`~common.zenoh_runtime.FrameFilter`). The handlers run on the work
        thread."""
        self.frame_filter = zr.FrameFilter()
        filt = self.frame_filter

        def control(msg: RunControl) -> None:
            if msg.kind == "end":
                filt.forget(msg.run, msg.log)
            on_control(msg)

        def frame(key: str, payload: bytes) -> object:
            if filt.check(key) is None:
                return DROPPED
            on_frame(Frame.from_wire(payload))
            return True

        self.subscribe_messages(keys.all_runs("control"), RunControl, control, name="control", queued=True)
        if all_shards:
            self.subscribe(keys.all_runs("frames"), frame, name="frames", queued=True)
        else:
            self.subscribe_shards("frames", frame, name="frames")

    def subscribe_control(self, on_control: Callable[[RunControl], object]) -> None:
        """A queued subscriber to every run's control markers (``nabrt/*/control``, endpoint
        ``control``): what a worker fed only routed batches still needs from every run (the start
        marker's pacing and pair list, the end marker to release a log)."""
        self.subscribe_messages(keys.all_runs("control"), RunControl, on_control, name="control", queued=True)

    def subscribe_batches(
        self,
        kind: str,
        on_item: Callable[[Any], object] | None = None,
        *,
        on_batch: Callable[[Any], object] | None = None,
        name: str | None = None,
        linger_s: float = 0.0,
    ) -> None:
        """:meth:`subscribe_shards` to the ``kind`` batches (``plan``, ``pred``, ``nego``, ``verdict``)
        of the owned shards, each payload decoded as its batch type and checked against this
        service's ``n_shards``; ``on_item`` gets every item (a Plan, Prediction, NegotiationResult or
        Verdict), or ``on_batch`` the whole batch (a PlanBatch's pairs, agents and histories are not
        items). A batch whose shard this worker no longer owns (nor lingers on) still reaches the
        handler: the handler decides (it may have been queued before the shard moved)."""
        from nabrt.common.messages import BATCH_TYPES, MessageError

        if (on_item is None) == (on_batch is None):
            raise ValueError("subscribe_batches: give exactly one of on_item and on_batch")
        cls = BATCH_TYPES[kind]
        n_shards = self.cfg.service.n_shards

        stats = self.stats

        def handle(_key: str, payload: bytes) -> object:
            b = cls.from_wire(payload)
            if b.n_shards != n_shards:
                raise MessageError(
                    f"{cls.TYPE}: n_shards {b.n_shards} differs from this service's {n_shards}"
                )
            if on_batch is not None:
                stats.incr(f"{kind}_items", len(b.items))
                return on_batch(b)
            assert on_item is not None
            bad: list[str] = []
            for item in b.items:  # one bad item never keeps the others of its batch out
                try:
                    on_item(item)
                except MessageError as exc:
                    bad.append(str(exc))
            stats.incr(f"{kind}_items", len(b.items))
            if bad:
                stats.incr(f"{kind}_items_rejected", len(bad))
                raise MessageError(f"{len(bad)} of {len(b.items)} items rejected, e.g. {bad[0]}")
            return True

        self.subscribe_shards(kind, handle, name=name or kind, linger_s=linger_s)

    def queryable(
        self,
        key: str,
        handler: Callable[[zr.Request], Any],
        *,
        name: str | None = None,
        complete: bool = False,
    ) -> Any:
        """A safe queryable (see :func:`common.zenoh_runtime.declare_safe_queryable`)."""
        q = zr.declare_safe_queryable(self.session, key, handler, self.stats, name=name, complete=complete)
        self._declared.append(q)
        return q

    def publisher(self, key: str, qos: zr.QoS = zr.QOS_OUTPUT) -> Any:
        """A declared publisher on ``key`` (cheaper than ``put`` for a stream on one key)."""
        pub = self.session.declare_publisher(key, **qos.kwargs())
        self._declared.append(pub)
        return pub

    def put(self, key: str, value: bytes | Message, qos: zr.QoS = zr.QOS_OUTPUT) -> None:
        zr.put(self.session, key, value, qos)

    def get_one(
        self,
        key: str,
        payload: bytes | Message | None = None,
        timeout_s: float | None = None,
        *,
        expect: type[Message] | None = None,
        qos: zr.QoS = zr.QOS_QUERY,
    ) -> Any:
        """:func:`common.zenoh_runtime.get_one`; ``timeout_s`` defaults to ``timeouts.query_ms``."""
        t = timeout_s if timeout_s is not None else self.cfg.timeouts.query_ms / 1000.0
        return zr.get_one(self.session, key, payload, t, expect=expect, qos=qos)

    # -- stats -------------------------------------------------------------------------------
    def stats_reply(self) -> dict[str, Any]:
        """The JSON document the stats queryable answers with."""
        snap = self.stats.snapshot()
        snap.update(
            service=self.name,
            worker=self.worker,
            pid=os.getpid(),
            time_unix_s=time.time(),
            live_workers=sorted(self.live_workers()),
        )
        if self._work is not None:
            snap["queued_inputs"] = self._work.qsize()
        c = snap["counters"]
        with self._streams_lock:
            streams = {st.kind: sorted(st.subs) for st in self._streams}
        snap["traffic"] = {
            "received": int(c.get("msgs_received", 0)),
            "processed": int(c.get("msgs_processed", 0)),
            "dropped": int(c.get("msgs_dropped", 0)),
            "errors": int(snap.get("errors", 0)),
            "busy_s": float(c.get("busy_s", 0.0)),
            "cpu_s": time.process_time() - self._cpu0,
            "owned_shards": sorted(self.owned_shards()),
            "subscribed_shards": streams,
            # inputs handled per subscriber: frames (every worker) apart from the routed batches
            "by_input": {n: int(e["requests"]) for n, e in snap["endpoints"].items() if n in self._inputs},
        }
        try:
            extra = self.extra_stats()
        except Exception as exc:
            extra = {"extra_stats_error": f"{type(exc).__name__}: {exc}"}
        snap.update(extra)
        json.dumps(snap)  # fail here (INTERNAL reply) rather than send something unreadable
        return snap


class CoreService(Service):
    """A :class:`Service` whose logic is a Zenoh-free ``core`` made in ``setup``: the core publishes
    through :meth:`publish_output`, and shards gained go to ``core.on_gained`` (once ``setup`` made it)."""

    core: Any

    def publish_output(self, key: str, msg: Message) -> None:
        """``put`` a result of the core (``QOS_OUTPUT``)."""
        self.put(key, msg, zr.QOS_OUTPUT)

    def on_shards_gained(self, gained: frozenset[int]) -> None:
        core = getattr(self, "core", None)
        if core is not None:
            core.on_gained(gained)
