"""Replay's pure part: a log as a sequence of wire frames, the pair list, ego plans, backpressure.

The same objects feed the Zenoh replay (``services/replay/service.py``) and the in-process pipeline,
so both see identical frames, sequence numbers and plans.

* Frames: ``Log.frames()`` in timestamp order, ``seq`` from 0, every agent as an ``AgentState``.
* Pairs: ``auto`` — every ordered pair that comes within ``pairs.range_m`` for at least
  ``pairs.min_overlap_s`` (``extract_pairs(interacting=False)``); ``interacting`` — only those
  ``extract_pairs`` judges interacting; or a file with one ``EGO,OTHER`` per line (``#`` comments)
  or a JSON list of ``[ego, other]``.
* A pair-step: a frame in which both tracks of a pair are present (``pair_steps_of_frame``).
* Plans: each ego's logged motion from the frame over the negotiation horizon at its ``dt_s`` (in
  replay the recorded future is the ego's plan; it ends where the track ends).
* Backpressure: :class:`Window` bounds the unverified pair-steps in flight at max speed, so a slow
  pipeline slows the replay instead of dropping frames.
"""

from __future__ import annotations

import json
import math
import threading
import time
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from nabrt.common.config import Config
from nabrt.common.identity import pair_steps_of_frame, safe_log_name

if TYPE_CHECKING:
    from nabrt.common.logs import Log
    from nabrt.common.messages import Frame, Plan

__all__ = [
    "load_pairs",
    "frames_of",
    "plan_for",
    "plans_for_frame",
    "Pacer",
    "Window",
    "parse_speed",
    "ReplayError",
]


class ReplayError(ValueError):
    """Bad replay input (pairs file, speed, log) with a clear message."""


def parse_speed(text: str) -> float:
    """``real`` → 1.0, ``max`` → ``inf``, ``<factor>`` → that factor (> 0)."""
    t = str(text).strip().lower()
    if t == "real":
        return 1.0
    if t == "max":
        return math.inf
    try:
        f = float(t.rstrip("x"))
    except ValueError:
        raise ReplayError(f"--speed must be real, max or a positive factor, got {text!r}") from None
    if not math.isfinite(f) or f <= 0:
        raise ReplayError(f"--speed factor must be positive and finite, got {text!r}")
    return f


def load_pairs(log: Log, spec: str, cfg: Config) -> list[tuple[int, int]]:
    """The ordered (ego, other) pairs of ``log`` for ``--pairs auto|interacting|FILE``."""
    if spec in ("auto", "interacting"):
        from nabrt.common.pairs import extract_pairs

        specs = extract_pairs(
            log,
            range_m=cfg.pairs.range_m,
            interacting=(spec == "interacting"),
            min_overlap_s=cfg.pairs.min_overlap_s,
            contact_m=cfg.pairs.contact_m,
        )
        out = [(int(p.ego), int(p.other)) for p in specs]
        return sorted(set(out))
    path = Path(spec)
    if not path.is_file():
        raise ReplayError(f"--pairs: {spec!r} is neither auto, interacting nor a file")
    text = path.read_text()
    pairs: list[tuple[int, int]] = []
    try:
        if text.lstrip().startswith("["):
            data = json.loads(text)
            for item in data:
                if not (isinstance(item, (list, tuple)) and len(item) == 2):
                    raise ReplayError(f"{path}: each item must be [ego, other], got {item!r}")
                pairs.append((int(item[0]), int(item[1])))
        else:
            for n, line in enumerate(text.splitlines(), 1):
                line = line.split("#", 1)[0].strip()
                if not line:
                    continue
                parts = [
                    p for p in line.replace(";", ",").replace("\t", ",").replace(" ", ",").split(",") if p
                ]
                if len(parts) != 2:
                    raise ReplayError(f"{path}:{n}: expected EGO,OTHER, got {line!r}")
                pairs.append((int(parts[0]), int(parts[1])))
    except (ValueError, TypeError) as exc:
        if isinstance(exc, ReplayError):
            raise
        raise ReplayError(f"{path}: cannot read pairs: {exc}") from None
    tracks = set(int(t) for t in log.tracks)
    for e, o in pairs:
        if e == o or e < 0 or o < 0:
            raise ReplayError(f"{path}: bad pair ({e}, {o}): ids must be distinct and non-negative")
        if e not in tracks or o not in tracks:
            raise ReplayError(f"{path}: pair ({e}, {o}) names a track the log does not have")
    return sorted(set(pairs))


def _agent_msg(a: Any) -> Any:
    from nabrt.common.messages import AgentState

    if isinstance(a, AgentState):
        return a
    get = lambda *names: next(getattr(a, n) for n in names if hasattr(a, n))  # noqa: E731
    return AgentState(
        track_id=int(get("track_id")),
        x_m=float(get("x_m", "x")),
        y_m=float(get("y_m", "y")),
        psi_rad=float(get("psi_rad", "psi")),
        v_mps=max(0.0, float(get("v_mps", "v"))),
        length_m=max(0.0, float(get("length_m", "length"))),
        width_m=max(0.0, float(get("width_m", "width"))),
        agent_type=str(get("agent_type")) or "car",
    )


def frames_of(
    log: Log, run: str, log_name: str | None = None, t_range_ms: tuple[int, int] | None = None
) -> list[Frame]:
    """Every frame of ``log`` as a ``common.messages.Frame`` (seq from 0 after the time filter)."""
    from nabrt.common.messages import Frame

    name = safe_log_name(log_name or log.name)
    out = []
    seq = 0
    for _, t_ms, agents in log.frames():
        if t_range_ms is not None and not (t_range_ms[0] <= int(t_ms) <= t_range_ms[1]):
            continue
        out.append(
            Frame(
                run=run,
                log=name,
                seq=seq,
                timestamp_ms=int(t_ms),
                agents=tuple(_agent_msg(a) for a in agents),
            )
        )
        seq += 1
    return out


def plan_for(
    log: Log, track_id: int, t_ms: int, horizon_s: float, dt_s: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
    """(times_s, path_xy, speed_mps) of a track's logged motion from ``t_ms`` over ``horizon_s``.

    ``None`` when the track has no sample at ``t_ms``. The plan stops where the track ends.
    """
    tr = log.tracks.get(int(track_id))
    if tr is None:
        return None
    t = np.asarray(tr.t_ms, dtype=np.int64)
    i = int(np.searchsorted(t, int(t_ms)))
    if i >= len(t) or t[i] != int(t_ms):
        return None
    n = int(round(horizon_s / dt_s)) + 1
    times_s = np.arange(n, dtype=np.float64) * dt_s
    t_query = int(t_ms) + times_s * 1000.0
    keep = t_query <= t[-1] + 1e-6
    times_s = times_s[keep]
    t_query = t_query[keep]
    x = np.interp(t_query, t, np.asarray(tr.x, dtype=np.float64))
    y = np.interp(t_query, t, np.asarray(tr.y, dtype=np.float64))
    v = np.maximum(np.interp(t_query, t, np.asarray(tr.v, dtype=np.float64)), 0.0)
    return times_s, np.stack([x, y], axis=1), v


def plans_for_frame(log: Log, frame: Frame, pairs: Sequence[tuple[int, int]], cfg: Config) -> list[Plan]:
    """The ego ``Plan`` messages of a frame: one per ego of a pair present in it."""
    from nabrt.common.messages import Plan

    egos = sorted({e for e, _ in pair_steps_of_frame((a.track_id for a in frame.agents), pairs)})
    out = []
    for ego in egos:
        p = plan_for(log, ego, frame.timestamp_ms, cfg.negotiation.horizon_s, cfg.negotiation.dt_s)
        if p is None:
            continue
        times_s, path_xy, speed = p
        out.append(
            Plan(
                run=frame.run,
                log=frame.log,
                track_id=ego,
                seq=frame.seq,
                timestamp_ms=frame.timestamp_ms,
                times_s=times_s,
                path_xy=path_xy,
                speed_mps=speed,
            )
        )
    return out


class Pacer:
    """Sleeps so that frames leave at ``speed`` × real time (``inf``: never sleeps)."""

    def __init__(self, speed: float) -> None:
        self.speed = speed
        self._t0_wall: float | None = None
        self._t0_log: int | None = None

    def wait(self, timestamp_ms: int) -> None:
        if not math.isfinite(self.speed):
            return
        now = time.monotonic()
        t0_wall, t0_log = self._t0_wall, self._t0_log
        if t0_wall is None or t0_log is None:  # set together, on the first frame
            self._t0_wall, self._t0_log = now, int(timestamp_ms)
            return
        due = t0_wall + (int(timestamp_ms) - t0_log) / 1000.0 / self.speed
        if due > now:
            time.sleep(due - now)


class Window:
    """At most ``limit`` unverified pair-steps in flight (thread-safe).

    ``add(n)`` before publishing a frame's n pair-steps blocks while the window is full;
    ``done(k)`` when verdicts arrive. A single frame larger than the window is let through alone.
    """

    def __init__(self, limit: int) -> None:
        if limit < 1:
            raise ValueError("window limit must be >= 1")
        self.limit = limit
        self.in_flight = 0
        self._cv = threading.Condition()

    def add(self, n: int, timeout_s: float | None = None) -> bool:
        """Reserve ``n`` slots; False when ``timeout_s`` passed first (nothing reserved)."""
        deadline = None if timeout_s is None else time.monotonic() + timeout_s
        with self._cv:
            while self.in_flight > 0 and self.in_flight + n > self.limit:
                left = None if deadline is None else deadline - time.monotonic()
                if left is not None and left <= 0:
                    return False
                self._cv.wait(timeout=0.5 if left is None else min(left, 0.5))
            self.in_flight += n
            return True

    def done(self, k: int = 1) -> None:
        with self._cv:
            self.in_flight = max(0, self.in_flight - k)
            self._cv.notify_all()
