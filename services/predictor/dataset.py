"""Training and evaluation windows cut from recorded logs, and the train/validation split.

A window is one vehicle at one instant t0 with a full history (``history_s`` before t0) and a full
future (``horizon_s`` after) inside one gap-free segment of its track. Its targets are the recorded
future positions, and the "true" speed, longitudinal acceleration and heading rate over t0 … t0 +
horizon, taken with the same Savitzky–Golay filter as the predictions (features.smooth_kinematics)
over the whole segment.

Evaluation and selection are by recording (:func:`loro_folds`, ``nabrt predictor crossval``): a
split by vehicle inside a recording measured memory of that recording's tracking noise (the old
model: 40.8% better than constant velocity on its validation vehicles, 15% worse on a recording it
never saw). :func:`split_of` (``crc32("<recording>:<track_id>") % 5 == 0`` → "val") is kept only
for ``nabrt predictor eval --split``.
"""

from __future__ import annotations

import zlib
from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from nabrt.services.predictor.features import History, history_from_states, smooth_kinematics

if TYPE_CHECKING:
    from nabrt.common.logs import Log

__all__ = ["Windows", "split_of", "windows_from_log", "concat_windows", "VAL_MODULUS"]

VAL_MODULUS = 5


def split_of(recording: str, track_id: int) -> str:
    """``"val"`` or ``"train"`` for one vehicle (see the module docstring)."""
    key = f"{recording}:{int(track_id)}".encode()
    return "val" if zlib.crc32(key) % VAL_MODULUS == 0 else "train"


def recording_of(log_name: str) -> str:
    """``k729_2022-03-16/vehicle_tracks_000`` → ``k729_2022-03-16`` (track ids are unique per recording)."""
    return log_name.split("/")[0]


@dataclass
class Windows:
    """N windows: histories plus future truth (map frame)."""

    histories: list[History]
    future_xy: np.ndarray  # (N, T, 2) recorded positions at t0 + dt … t0 + horizon
    true_speed: np.ndarray  # (N, T+1) at t0 … t0 + horizon
    true_accel: np.ndarray  # (N, T+1)
    true_omega: np.ndarray  # (N, T+1)
    log_name: list[str]
    track_id: np.ndarray  # (N,)
    t0_ms: np.ndarray  # (N,)
    split: np.ndarray  # (N,) "train" / "val"

    def __len__(self) -> int:
        return len(self.histories)

    def subset(self, mask: np.ndarray) -> Windows:
        idx = np.nonzero(mask)[0]
        return Windows(
            [self.histories[i] for i in idx],
            self.future_xy[idx],
            self.true_speed[idx],
            self.true_accel[idx],
            self.true_omega[idx],
            [self.log_name[i] for i in idx],
            self.track_id[idx],
            self.t0_ms[idx],
            self.split[idx],
        )


def windows_from_log(
    log: Log,
    history_s: float,
    horizon_s: float,
    dt_s: float,
    *,
    stride: int = 1,
    vehicles_only: bool = True,
    min_history_s: float | None = None,
) -> Windows:
    """Every window of every (vehicle) track of one :class:`common.logs.Log`, every ``stride`` steps.

    ``min_history_s`` (default: the full ``history_s``) below ``history_s`` also cuts windows at the
    start of each segment, whose history grid is NaN before the track's first sample: a track that
    just appeared, as the service sees it."""
    h_steps = int(round(history_s / dt_s))
    m_steps = h_steps if min_history_s is None else max(0, min(h_steps, int(round(min_history_s / dt_s))))
    f_steps = int(round(horizon_s / dt_s))
    dt_ms = dt_s * 1000.0
    rec = recording_of(log.name)
    hs: list[History] = []
    fut, spd, acc, om, names, tids, t0s, splits = [], [], [], [], [], [], [], []
    tracks = log.vehicles() if vehicles_only else [log.tracks[k] for k in sorted(log.tracks)]
    for tr in tracks:
        for a, b in tr.segments:
            t = np.asarray(tr.t_ms[a:b], dtype=np.float64)
            if b - a < m_steps + f_steps + 1:
                continue
            if np.any(np.abs(np.diff(t) - dt_ms) > dt_ms / 4):
                # irregular sampling inside a segment: resample is not worth it for training
                regular = np.abs(np.diff(t) - dt_ms) <= dt_ms / 4
                if regular.mean() < 0.99:
                    continue
            x, y = np.asarray(tr.x[a:b], float), np.asarray(tr.y[a:b], float)
            speed, accel, omega = smooth_kinematics(x, y, dt_s)
            for i in range(m_steps, (b - a) - f_steps, stride):
                if abs((t[i + f_steps] - t[i]) - f_steps * dt_ms) > dt_ms / 2:
                    continue
                lo = max(0, i - h_steps)
                hs.append(
                    history_from_states(
                        t[lo : i + 1],
                        x[lo : i + 1],
                        y[lo : i + 1],
                        tr.psi[a + lo : a + i + 1],
                        tr.v[a + lo : a + i + 1],
                        t_now_ms=int(t[i]),
                        history_s=history_s,
                        dt_s=dt_s,
                        track_id=tr.track_id,
                        agent_type=tr.agent_type,
                    )
                )
                fut.append(np.stack([x[i + 1 : i + f_steps + 1], y[i + 1 : i + f_steps + 1]], -1))
                spd.append(speed[i : i + f_steps + 1])
                acc.append(accel[i : i + f_steps + 1])
                om.append(omega[i : i + f_steps + 1])
                names.append(log.name)
                tids.append(tr.track_id)
                t0s.append(int(t[i]))
                splits.append(split_of(rec, tr.track_id))
    t1 = f_steps + 1
    return Windows(
        hs,
        np.array(fut).reshape(-1, f_steps, 2),
        np.array(spd).reshape(-1, t1),
        np.array(acc).reshape(-1, t1),
        np.array(om).reshape(-1, t1),
        names,
        np.array(tids, dtype=np.int64),
        np.array(t0s, dtype=np.int64),
        np.array(splits, dtype=object),
    )


def concat_windows(parts: Sequence[Windows]) -> Windows:
    """One :class:`Windows` from several (e.g. one per log)."""
    parts = [p for p in parts if len(p)]
    if not parts:
        raise ValueError("no windows: the logs have no track long enough for history + horizon")
    return Windows(
        [h for p in parts for h in p.histories],
        np.concatenate([p.future_xy for p in parts]),
        np.concatenate([p.true_speed for p in parts]),
        np.concatenate([p.true_accel for p in parts]),
        np.concatenate([p.true_omega for p in parts]),
        [n for p in parts for n in p.log_name],
        np.concatenate([p.track_id for p in parts]),
        np.concatenate([p.t0_ms for p in parts]),
        np.concatenate([p.split for p in parts]),
    )


#: A location with more track files than this is split into groups of about this many per fold.
FILES_PER_FOLD = 7


def loro_folds(
    recordings: Sequence[str], files_per_fold: int = FILES_PER_FOLD
) -> list[tuple[str, tuple[str, ...]]]:
    """Leave-recordings-out folds: ``[(fold name, held-out recordings), ...]``; every recording (one
    track file, ``<location>/<stem>``) is held out in exactly one fold.

    A location with at most ``files_per_fold`` files is held out whole (a place the model never saw:
    k733, each simulated scenario); a larger one is split round-robin over its sorted files into
    ``ceil(n / files_per_fold)`` groups (k729: 25 files, 4 folds), so the whole cross-validation
    trains a handful of models, not one per file."""
    if files_per_fold < 1:
        raise ValueError(f"files_per_fold must be >= 1, got {files_per_fold}")
    by_loc: dict[str, list[str]] = {}
    for r in dict.fromkeys(recordings):
        by_loc.setdefault(recording_of(r), []).append(r)
    folds: list[tuple[str, tuple[str, ...]]] = []
    for loc in sorted(by_loc):
        files = sorted(by_loc[loc])
        groups = -(-len(files) // files_per_fold)
        if groups <= 1:
            folds.append((loc, tuple(files)))
            continue
        for g in range(groups):
            folds.append((f"{loc}#{g}", tuple(files[g::groups])))
    return folds
