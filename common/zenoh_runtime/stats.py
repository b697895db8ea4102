"""Per-endpoint counters of a service (requests, errors, processing time, last error)."""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass
from typing import Any


@dataclass
class _EndpointStats:
    requests: int = 0
    errors: int = 0
    processing_s: float = 0.0
    last_error: str = ""
    last_error_unix_s: float = 0.0


class Stats:
    """Thread-safe counters of a service: per endpoint requests, errors, processing time, last
    error (as in NATS micro services), plus free-form service counters."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._endpoints: dict[str, _EndpointStats] = {}
        self._counters: dict[str, float] = {}
        self.started_unix_s = time.time()

    def record(self, endpoint: str, elapsed_s: float, error: str | None = None) -> None:
        """Count one request on ``endpoint`` that took ``elapsed_s``; ``error`` if it failed."""
        with self._lock:
            ep = self._endpoints.setdefault(endpoint, _EndpointStats())
            ep.requests += 1
            ep.processing_s += elapsed_s
            if error is not None:
                ep.errors += 1
                ep.last_error = error[:500]
                ep.last_error_unix_s = time.time()

    def incr(self, name: str, n: float = 1) -> None:
        """Add ``n`` to a service-specific counter (e.g. ``frames_rejected``)."""
        with self._lock:
            self._counters[name] = self._counters.get(name, 0) + n

    def set(self, name: str, value: float) -> None:
        """Set a service-specific gauge (e.g. ``owned_shards``)."""
        with self._lock:
            self._counters[name] = value

    def get(self, name: str, default: float = 0) -> float:
        with self._lock:
            return self._counters.get(name, default)

    def snapshot(self) -> dict[str, Any]:
        """Totals, per-endpoint figures and counters as a JSON-able dict."""
        with self._lock:
            eps = {name: dict(vars(ep)) for name, ep in self._endpoints.items()}
            counters = dict(self._counters)
        last = max(eps.values(), key=lambda e: e["last_error_unix_s"], default=None)
        return {
            "uptime_s": time.time() - self.started_unix_s,
            "requests": sum(e["requests"] for e in eps.values()),
            "errors": sum(e["errors"] for e in eps.values()),
            "processing_s": sum(e["processing_s"] for e in eps.values()),
            "last_error": last["last_error"] if last else "",
            "endpoints": eps,
            "counters": counters,
        }
