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


def declare_alive(session: zenoh.Session, service: str, worker: str) -> zenoh.LivelinessToken:
    """Declare the liveliness token ``@nabrt/alive/<service>/<worker>`` (undeclare to leave)."""
    return session.liveliness().declare_token(keys.alive(service, worker))


class LivenessTracker:
    """The set of live workers of ``service``, kept current by a liveliness subscriber.

    ``on_change(workers)`` runs (on a Zenoh callback thread; keep it short) whenever the set
    changes. After a router restart the set first empties and then fills again as tokens
    come back.
    """

    def __init__(
        self, session: zenoh.Session, service: str, on_change: Callable[[frozenset[str]], None] | None = None
    ) -> None:
        self.service = keys.check_part(service, "service")
        self._on_change = on_change
        self._lock = threading.Condition()
        self._workers: set[str] = set()
        self._sub = session.liveliness().declare_subscriber(
            keys.alive_all(self.service), self._on_sample, history=True
        )

    def _on_sample(self, sample: zenoh.Sample) -> None:
        worker = str(sample.key_expr).rsplit("/", 1)[-1]
        with self._lock:
            before = frozenset(self._workers)
            if sample.kind == zenoh.SampleKind.PUT:
                self._workers.add(worker)
            else:
                self._workers.discard(worker)
            after = frozenset(self._workers)
            self._lock.notify_all()
        if after != before and self._on_change is not None:
            try:
                self._on_change(after)
            except Exception:
                log.exception("liveness %s: on_change failed", self.service)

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
        with contextlib.suppress(Exception):
            self._sub.undeclare()
