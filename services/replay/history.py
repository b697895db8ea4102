"""The replay's routed inputs: one ``PlanBatch`` per (log, frame, shard) carrying what the stages read.

The replay holds the whole log, so it can give each shard's batch the present pairs of that shard, the
states of their cars at the frame and each car's recent history (every sample of the log in the
window before the frame). With that, no predictor, negotiation or arbiter worker needs the frames:
each receives only its own shards' batches (traffic per worker falls as 1/W), and a worker that takes
a shard over needs no buffered history.

The window (:func:`history_ms_for`) covers what the stages read: the predictor's history grid
(``predictor.history_s``, a sample within a quarter step of each grid time, ``TrackBuffer.history``)
and the negotiation's observed accelerations (``SpeedHistory.observation``: speeds over
``negotiation.horizon_s`` + 250 ms). A stage fed the window then computes what it computes from every
frame (samples outside the window are never read).
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from typing import TYPE_CHECKING, Any

import numpy as np

from nabrt.common import keys
from nabrt.common.config import Config

if TYPE_CHECKING:
    from nabrt.common.messages import Frame, Plan, PlanBatch

__all__ = ["TrackWindows", "history_ms_for", "needed_history_ms", "plan_batches"]


def needed_history_ms(cfg: Config) -> dict[str, float]:
    """How far back (ms) each stage reads a car's samples: ``predictor`` (its history grid plus a
    quarter step) and ``negotiation`` (observed accelerations: ``horizon_s`` + 250 ms)."""
    return {
        "predictor": float(cfg.predictor.history_s) * 1000.0 + float(cfg.predictor.dt_s) * 250.0,
        "negotiation": float(cfg.negotiation.horizon_s) * 1000.0 + 250.0,
    }


def history_ms_for(cfg: Config) -> int:
    """The window a PlanBatch carries: the longest any stage reads, rounded up to a whole ms."""
    return int(math.ceil(max(needed_history_ms(cfg).values())))


class TrackWindows:
    """Every track's samples of a log's frames, for the windows before any frame.

    Built from the ``Frame`` messages the replay publishes (not from the log's raw tracks), so the
    windows hold exactly the values a stage fed every frame would have buffered."""

    def __init__(self, frames: Iterable[Frame]) -> None:
        t: dict[int, list[int]] = {}
        s: dict[int, list[tuple[float, float, float, float]]] = {}
        for f in frames:
            ts = int(f.timestamp_ms)
            for a in f.agents:
                tid = a.track_id
                lt = t.setdefault(tid, [])
                if lt and ts <= lt[-1]:
                    continue  # frames in time order: a repeated timestamp keeps its first sample
                lt.append(ts)
                s.setdefault(tid, []).append((a.x_m, a.y_m, a.psi_rad, a.v_mps))
        self._t = {k: np.asarray(v, np.int64) for k, v in t.items()}
        self._s = {k: np.asarray(s[k], np.float64).reshape(-1, 4) for k in t}

    def window(self, track: int, t_ms: int, history_ms: int) -> tuple[np.ndarray, np.ndarray]:
        """``track``'s samples with ``t_ms - history_ms <= t < t_ms``: (times relative to ``t_ms``,
        int32; states (n, 4) x, y, psi, v)."""
        t = self._t.get(int(track))
        if t is None:
            return np.zeros(0, np.int32), np.zeros((0, 4))
        lo = int(np.searchsorted(t, t_ms - history_ms, side="left"))
        hi = int(np.searchsorted(t, t_ms, side="left"))
        return (t[lo:hi] - t_ms).astype(np.int32), self._s[int(track)][lo:hi]


def plan_batches(
    frame: Frame,
    plans: Sequence[Plan],
    pairs: Sequence[tuple[int, int]],
    n_shards: int,
    windows: TrackWindows,
    history_ms: int,
    run: str | None = None,
) -> list[PlanBatch]:
    """One ``PlanBatch`` per shard with present pairs at ``frame`` (sorted by shard): the shard's
    present pairs, their cars' states and windows, and the plans of its egos."""
    from nabrt.common.messages import PlanBatch

    agents = {a.track_id: a for a in frame.agents}
    by_shard: dict[int, list[tuple[int, int]]] = {}
    shard_of: dict[int, int] = {}
    for e, o in pairs:
        e, o = int(e), int(o)
        if e in agents and o in agents:
            sh = shard_of.get(e)
            if sh is None:
                sh = shard_of[e] = keys.ego_shard(frame.log, e, n_shards)
            by_shard.setdefault(sh, []).append((e, o))
    plans_of: dict[int, list[Any]] = {}
    for p in plans:
        sh = shard_of.get(int(p.track_id))
        if sh is not None:
            plans_of.setdefault(sh, []).append(p)
    t_ms = int(frame.timestamp_ms)
    cache: dict[int, tuple[np.ndarray, np.ndarray]] = {}
    out = []
    for sh in sorted(by_shard):
        ps = sorted(set(by_shard[sh]))
        cars = sorted({t for p in ps for t in p})
        lens, dts, states = [], [], []
        for c in cars:
            w = cache.get(c)
            if w is None:
                w = cache[c] = windows.window(c, t_ms, history_ms)
            lens.append(w[0].shape[0])
            dts.append(w[0])
            states.append(w[1])
        out.append(
            PlanBatch(
                run=frame.run if run is None else run,
                log=frame.log,
                seq=frame.seq,
                timestamp_ms=t_ms,
                shard=sh,
                n_shards=n_shards,
                plans=tuple(sorted(plans_of.get(sh, ()), key=lambda p: p.track_id)),
                pairs=tuple(ps),
                agents=tuple(agents[c] for c in cars),
                history_ms=int(history_ms),
                hist_len=np.asarray(lens, np.int32),
                hist_dt_ms=np.concatenate(dts) if dts else np.zeros(0, np.int32),
                hist_state=np.concatenate(states) if states else np.zeros((0, 4)),
            )
        )
    return out
