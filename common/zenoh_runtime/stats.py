"""Per-endpoint counters of a service (requests, errors, processing time, last error)."""

from __future__ import annotations

import json
import threading
import time
from collections.abc import Iterable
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


def collect_traffic(session: Any, services: Iterable[str], timeout_s: float = 3.0) -> dict[str, Any]:
    """Every live worker's traffic figures from its stats queryable, per service and worker:
    messages received / processed / dropped, errors, busy and CPU seconds, owned and subscribed
    shards, plus each service's totals and its received-per-worker spread (max / mean), so a user
    sees where the load goes (``nabrt stats``)."""
    from nabrt.common import keys
    from nabrt.common.zenoh_runtime.queries import get_all

    out: dict[str, Any] = {}
    for svc in services:
        ok, errors = get_all(session, keys.stats_all(svc), None, timeout_s)
        workers: dict[str, Any] = {}
        for key, payload in ok:
            try:
                doc = json.loads(payload)
            except ValueError:
                continue
            parts = key.split("/")
            if len(parts) < 5 or not isinstance(doc, dict):
                continue
            t = doc.get("traffic") or {}
            workers[parts[3]] = {
                "received": t.get("received", 0),
                "processed": t.get("processed", 0),
                "dropped": t.get("dropped", 0),
                "errors": doc.get("errors", 0),
                "busy_s": round(float(t.get("busy_s", 0.0)), 3),
                "cpu_s": round(float(t.get("cpu_s", 0.0)), 3),
                "owned_shards": len(t.get("owned_shards", [])),
                "subscribed_shards": {k: len(v) for k, v in (t.get("subscribed_shards") or {}).items()},
                "by_input": t.get("by_input", {}),
                "queued_inputs": doc.get("queued_inputs", 0),
                "pid": doc.get("pid"),
            }
        rec = [w["received"] for w in workers.values()]
        out[svc] = {
            "workers": dict(sorted(workers.items())),
            "total": {
                k: sum(w[k] for w in workers.values()) for k in ("received", "processed", "dropped", "errors")
            },
            "received_max_over_mean": (max(rec) / (sum(rec) / len(rec))) if rec and sum(rec) else None,
            "query_errors": [str(e) for e in errors],
        }
    return out
