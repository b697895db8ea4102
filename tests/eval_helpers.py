"""Synthetic tracks, INTERACTION-format CSVs and verdict stand-ins for the evaluation tests."""

from __future__ import annotations

import csv
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

DT_MS = 100


@dataclass
class SynthTrack:
    """Arrays as ``common.logs.Track`` has them."""

    track_id: int
    t_ms: np.ndarray
    x: np.ndarray
    y: np.ndarray
    psi: np.ndarray
    v: np.ndarray
    length: np.ndarray = field(default=None)  # type: ignore[assignment]
    width: np.ndarray = field(default=None)  # type: ignore[assignment]
    agent_type: str = "car"

    def __post_init__(self) -> None:
        n = self.t_ms.size
        if self.length is None:
            self.length = np.full(n, 4.6)
        if self.width is None:
            self.width = np.full(n, 2.1)


def straight_track(track_id: int, x0: float, y0: float, psi: float, speeds_mps: np.ndarray,
                   t0_ms: int = 0) -> SynthTrack:
    """A car moving along heading ``psi`` with the given per-step speeds (integrated at 10 Hz)."""
    v = np.asarray(speeds_mps, dtype=float)
    s = np.concatenate([[0.0], np.cumsum(0.5 * (v[1:] + v[:-1]) * DT_MS / 1000.0)])
    t = t0_ms + DT_MS * np.arange(v.size, dtype=np.int64)
    return SynthTrack(track_id, t, x0 + s * math.cos(psi), y0 + s * math.sin(psi),
                      np.full(v.size, psi), v)


def write_interaction_csv(path: Path, tracks: list[SynthTrack]) -> Path:
    """An INTERACTION-format track file (columns in the dataset's order)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["track_id", "frame_id", "timestamp_ms", "agent_type", "x", "y", "vx", "vy",
                    "psi_rad", "length", "width"])
        rows = []
        for tr in tracks:
            for k in range(tr.t_ms.size):
                rows.append([tr.track_id, int(tr.t_ms[k] // DT_MS) + 1, int(tr.t_ms[k]), tr.agent_type,
                             f"{tr.x[k]:.4f}", f"{tr.y[k]:.4f}",
                             f"{tr.v[k] * math.cos(tr.psi[k]):.4f}", f"{tr.v[k] * math.sin(tr.psi[k]):.4f}",
                             f"{tr.psi[k]:.5f}", f"{tr.length[k]:.2f}", f"{tr.width[k]:.2f}"])
        rows.sort(key=lambda r: (r[2], r[0]))
        w.writerows(rows)
    return path


@dataclass(frozen=True)
class FakeMV:
    monitor: str
    breach: bool
    value: float = 0.0
    degraded: bool = False
    reason: str = ""


@dataclass(frozen=True)
class FakeVerdict:
    timestamp_ms: int
    monitors: tuple


def verdicts_breaching(t_ms: np.ndarray, first_breach_ms: dict[str, int | None]) -> list[FakeVerdict]:
    """Verdicts at ``t_ms`` where each monitor breaches from its given time on (None: never)."""
    out = []
    for t in t_ms:
        mvs = tuple(FakeMV(m, tb is not None and t >= tb, -1.0 if tb is not None and t >= tb else 1.0,
                           reason="" if tb is None or t < tb else "breach")
                    for m, tb in first_breach_ms.items())
        out.append(FakeVerdict(int(t), mvs))
    return out
