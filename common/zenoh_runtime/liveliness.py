"""Liveliness tokens and the live set of a service's workers."""

from __future__ import annotations

import contextlib
import logging
import threading
import time
from collections.abc import Callable

import zenoh

from nabrt.common import keys

log = logging.getLogger("nabrt.common.zenoh_runtime")

#: seconds between two reconciliations of a tracker with the router's token table (``reconcile_s``)
RECONCILE_S = 5.0


def declare_alive(session: zenoh.Session, service: str, worker: str) -> zenoh.LivelinessToken:
    """Declare the liveliness token ``@nabrt/alive/<service>/<worker>`` (undeclare to leave)."""
    return session.liveliness().declare_token(keys.alive(service, worker))


def live_workers(session: zenoh.Session, service: str, timeout_s: float = 2.0) -> frozenset[str] | None:
    """The workers of ``service`` whose tokens the router holds now (one liveliness query), or None
    when the query failed or ran into ``timeout_s`` (its answer may then be partial).

    The router answers from its own token table, so this is the ground truth a subscriber's view
    is checked against (:meth:`LivenessTracker.reconcile`)."""
    t0 = time.monotonic()
    found: set[str] = set()
    try:
        for reply in session.liveliness().get(keys.alive_all(service), timeout=timeout_s):
            ok = getattr(reply, "ok", None)
            if ok is not None:
                found.add(str(ok.key_expr).rsplit("/", 1)[-1])
    except Exception:
        log.debug("liveness %s: no answer to the liveliness query", service, exc_info=True)
        return None
    if time.monotonic() - t0 >= 0.9 * timeout_s:
        return None
    return frozenset(found)


class LivenessTracker:
    """The set of live workers of ``service``, kept current by a liveliness subscriber.

    ``on_change(workers)`` runs (on a Zenoh callback thread, or the reconciling thread; keep it
    short) whenever the set changes. After a router restart the set first empties and then fills
    again as tokens come back.

    A subscriber's view can go stale: a token undeclared while the subscriber's history is being
    delivered was once seen to stay in it for good (CI, a worker stopped right before a fresh
    tracker started). So every ``reconcile_s`` seconds (None: never) the set is checked against a
    liveliness query (:meth:`reconcile`).
    """

    def __init__(
        self,
        session: zenoh.Session,
        service: str,
        on_change: Callable[[frozenset[str]], None] | None = None,
        *,
        reconcile_s: float | None = RECONCILE_S,
    ) -> None:
        self.service = keys.check_part(service, "service")
        self._session = session
        self._on_change = on_change
        self._lock = threading.Condition()
        self._workers: set[str] = set()
        self._events = 0  # samples seen so far
        self._last_event: dict[str, int] = {}  # worker -> index of the last sample about it
        self._suspects: set[str] = set()  # in the set, absent from the last query's answer
        self._closed = threading.Event()
        self._sub = session.liveliness().declare_subscriber(
            keys.alive_all(self.service), self._on_sample, history=True
        )
        self._thread: threading.Thread | None = None
        if reconcile_s is not None:
            if not reconcile_s > 0:
                raise ValueError(f"reconcile_s must be > 0 or None, got {reconcile_s!r}")
            self._thread = threading.Thread(
                target=self._reconcile_loop,
                args=(float(reconcile_s),),
                name=f"liveness-{service}",
                daemon=True,
            )
            self._thread.start()

    def _on_sample(self, sample: zenoh.Sample) -> None:
        worker = str(sample.key_expr).rsplit("/", 1)[-1]
        with self._lock:
            self._events += 1
            self._last_event[worker] = self._events
            self._suspects.discard(worker)
            before = frozenset(self._workers)
            if sample.kind == zenoh.SampleKind.PUT:
                self._workers.add(worker)
            else:
                self._workers.discard(worker)
            after = frozenset(self._workers)
            self._lock.notify_all()
        self._notify(before, after)

    def _notify(self, before: frozenset[str], after: frozenset[str]) -> None:
        if after != before and self._on_change is not None:
            try:
                self._on_change(after)
            except Exception:
                log.exception("liveness %s: on_change failed", self.service)

    def reconcile(self, timeout_s: float = 2.0) -> bool:
        """Check the set against a liveliness query; returns whether the query answered.

        A worker the query finds and no sample since the query began removed is added at once. A
        worker the query does not find is dropped only when two queries in a row miss it and no
        sample about it came since the first began (a token declared while a query is on its way
        is never dropped by it)."""
        with self._lock:
            start = self._events
        found = live_workers(self._session, self.service, timeout_s)
        if found is None:
            return False
        with self._lock:
            before = frozenset(self._workers)
            quiet = {w for w in self._workers | found if self._last_event.get(w, 0) <= start}
            self._workers |= (found - self._workers) & quiet
            missing = (self._workers - found) & quiet
            stale = missing & self._suspects
            self._workers -= stale
            self._suspects = missing - stale
            after = frozenset(self._workers)
            if after != before:
                log.warning(
                    "liveness %s: the subscriber's view was stale (added %s, removed %s)",
                    self.service,
                    sorted(after - before),
                    sorted(before - after),
                )
                self._lock.notify_all()
        self._notify(before, after)
        return True

    def _reconcile_loop(self, period_s: float) -> None:
        while not self._closed.wait(period_s):
            try:
                self.reconcile()
            except Exception:  # a closed session at shutdown, say: never kill the thread noisily
                if self._closed.is_set():
                    return
                log.debug("liveness %s: reconcile failed", self.service, exc_info=True)

    def workers(self) -> frozenset[str]:
        """The workers alive now."""
        with self._lock:
            return frozenset(self._workers)

    def wait_for(self, predicate: Callable[[frozenset[str]], bool], timeout_s: float) -> bool:
        """Block until ``predicate(workers)`` holds (True) or ``timeout_s`` passes (False)."""
        deadline = time.monotonic() + timeout_s
        with self._lock:
            while not predicate(frozenset(self._workers)):
                left = deadline - time.monotonic()
                if left <= 0:
                    return False
                self._lock.wait(min(left, 0.1))
            return True

    def close(self) -> None:
        self._closed.set()
        with contextlib.suppress(Exception):
            self._sub.undeclare()
