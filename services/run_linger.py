"""When a stateful worker may forget a run: :class:`RunLinger`.

The arbiter, predictor and negotiation workers keep per-run state (frames, predictions, published
batches, pending steps). A run is done once every log it started has its end marker; its state is
still wanted a while after (a replay that finds steps missing resends frames and the end marker
again), so a run is forgotten only ``linger_s`` after its LAST input (control marker or batch), when
every log seen has ended. A run whose markers this worker never saw (it joined late, or the markers
were lost) is forgotten after ``idle_s`` without input, so memory stays bounded in a soak either way
(the 30-minute soak of 2026-12-17: the arbiters grew 462 -> 2,062 MB keeping every finished run).

Forgetting is lossless for the pipeline: inputs that come after it (a late resend) rebuild the run's
state as a worker that joined late does (it asks the replay for the start marker).
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable

__all__ = ["IDLE_S", "LINGER_S", "RunLinger"]

#: a run whose logs have all ended is forgotten this long after its last input
LINGER_S = 20.0
#: any run (ended or not: markers never seen) is forgotten after this long without input
IDLE_S = 600.0


class RunLinger:
    """Which runs may be forgotten: every log seen started has ended and no input came for
    ``linger_s``, or no input came for ``idle_s``. Thread-safe; :meth:`touch` is a dict store."""

    def __init__(
        self, linger_s: float = LINGER_S, idle_s: float = IDLE_S, clock: Callable[[], float] = time.monotonic
    ) -> None:
        self.linger_s = float(linger_s)
        self.idle_s = float(idle_s)
        self.clock = clock
        self._lock = threading.Lock()
        self._logs: dict[str, dict[str, bool]] = {}  # run -> log -> ended
        self._last: dict[str, float] = {}  # run -> the last input's time
        self.forgotten = 0

    def touch(self, run: str) -> None:
        """An input of ``run`` (a batch) came now."""
        self._last[run] = self.clock()

    def control(self, run: str, log: str, kind: str) -> None:
        """A control marker (``start`` or ``end``) of ``log`` in ``run``."""
        with self._lock:
            logs = self._logs.setdefault(run, {})
            if kind == "end":
                logs[log] = True
            else:  # a start (again: a log appended or replayed anew) reopens the log
                logs[log] = False
            self._last[run] = self.clock()

    def ended(self, run: str) -> bool:
        """Whether ``run`` has logs and every one has its end marker."""
        with self._lock:
            logs = self._logs.get(run) or {}
            return bool(logs) and all(logs.values())

    def due(self, now: float | None = None) -> list[str]:
        """The runs that may be forgotten now."""
        t = self.clock() if now is None else now
        out = []
        with self._lock:
            for run, last in list(self._last.items()):
                idle = t - last
                logs = self._logs.get(run) or {}
                if idle >= self.idle_s or (logs and all(logs.values()) and idle >= self.linger_s):
                    out.append(run)
        return out

    def forget(self, run: str) -> None:
        """``run`` was forgotten (its state dropped): stop tracking it until its next input."""
        with self._lock:
            self._logs.pop(run, None)
            self._last.pop(run, None)
            self.forgotten += 1

    def runs(self) -> list[str]:
        """The runs tracked."""
        with self._lock:
            return list(self._last)
