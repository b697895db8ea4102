"""Synthetic INTERACTION-format logs with known answers: straight tracks, a braking car, yielding scenes.

The evaluation's tests and ``benchmarks/yield_scan.py`` build their scenes here, so a scene in a test
and a scene in a scan are the same tracks to the last digit. A log is written at 10 Hz in the
dataset's column order (``common.logs`` reads it like any recorded file).

A *yielding scene* (:class:`YieldScene`): the ego crosses an intersection along +x at constant speed
(its centre on y = 0); the human comes from the south along +y at ``human_speed_mps``, brakes at
``decel_mps2`` from ``brake_at_s`` and stops with its front ``stop_gap_m`` short of the ego's side.
"""

from __future__ import annotations

import csv
import math
from collections.abc import Iterable, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

__all__ = [
    "DT_MS",
    "SynthTrack",
    "straight_track",
    "decel_track",
    "shifted",
    "write_interaction_csv",
    "YieldScene",
    "write_scenes",
    "SCENE_SPACING_M",
]

DT_MS = 100
CAR_LENGTH_M = 4.6
CAR_WIDTH_M = 2.1
#: scenes of one log are this far apart along x, so only the listed pairs ever meet
SCENE_SPACING_M = 1000.0


@dataclass
class SynthTrack:
    """Arrays as ``common.logs.Track`` has them."""

    track_id: int
    t_ms: np.ndarray
    x: np.ndarray
    y: np.ndarray
    psi: np.ndarray
    v: np.ndarray
    # None only until __post_init__ fills in the car's size (so the fields are arrays, as TrackLike wants)
    length: np.ndarray = field(default=None)  # type: ignore[arg-type]
    width: np.ndarray = field(default=None)  # type: ignore[arg-type]
    agent_type: str = "car"

    def __post_init__(self) -> None:
        n = self.t_ms.size
        if self.length is None:
            self.length = np.full(n, CAR_LENGTH_M)
        if self.width is None:
            self.width = np.full(n, CAR_WIDTH_M)


def straight_track(
    track_id: int, x0: float, y0: float, psi: float, speeds_mps: np.ndarray, t0_ms: int = 0
) -> SynthTrack:
    """A car moving along heading ``psi`` with the given per-step speeds (integrated at 10 Hz)."""
    v = np.asarray(speeds_mps, dtype=float)
    s = np.concatenate([[0.0], np.cumsum(0.5 * (v[1:] + v[:-1]) * DT_MS / 1000.0)])
    t = t0_ms + DT_MS * np.arange(v.size, dtype=np.int64)
    return SynthTrack(track_id, t, x0 + s * math.cos(psi), y0 + s * math.sin(psi), np.full(v.size, psi), v)


def decel_track(
    track_id: int,
    x0: float,
    y0: float,
    psi: float,
    v0_mps: float,
    decel_mps2: float,
    t_brake_s: float,
    n_steps: int,
) -> SynthTrack:
    """Constant speed until ``t_brake_s``, then braking at ``decel_mps2`` to a stop (held)."""
    t = DT_MS * np.arange(n_steps) / 1000.0
    v = np.where(t < t_brake_s, v0_mps, np.maximum(v0_mps - decel_mps2 * (t - t_brake_s), 0.0))
    return straight_track(track_id, x0, y0, psi, v)


def shifted(tr: SynthTrack, dx: float, dy: float) -> SynthTrack:
    return SynthTrack(
        tr.track_id, tr.t_ms, tr.x + dx, tr.y + dy, tr.psi, tr.v, tr.length, tr.width, tr.agent_type
    )


def write_interaction_csv(path: Path, tracks: Sequence[SynthTrack]) -> Path:
    """An INTERACTION-format track file (columns in the dataset's order)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(
            [
                "track_id",
                "frame_id",
                "timestamp_ms",
                "agent_type",
                "x",
                "y",
                "vx",
                "vy",
                "psi_rad",
                "length",
                "width",
            ]
        )
        rows = []
        for tr in tracks:
            for k in range(tr.t_ms.size):
                rows.append(
                    [
                        tr.track_id,
                        int(tr.t_ms[k] // DT_MS) + 1,
                        int(tr.t_ms[k]),
                        tr.agent_type,
                        f"{tr.x[k]:.4f}",
                        f"{tr.y[k]:.4f}",
                        f"{tr.v[k] * math.cos(tr.psi[k]):.4f}",
                        f"{tr.v[k] * math.sin(tr.psi[k]):.4f}",
                        f"{tr.psi[k]:.5f}",
                        f"{tr.length[k]:.2f}",
                        f"{tr.width[k]:.2f}",
                    ]
                )
        rows.sort(key=lambda r: (r[2], r[0]))
        w.writerows(rows)
    return path


@dataclass(frozen=True)
class YieldScene:
    """A human that brakes to a stop short of the ego's lane while the ego crosses (module docstring)."""

    human_speed_mps: float = 10.0
    decel_mps2: float = 5.0
    brake_at_s: float = 0.3
    stop_gap_m: float = 1.5
    ego_speed_mps: float = 5.0
    ego_x0_m: float = -12.5

    def __post_init__(self) -> None:
        vals = asdict(self)
        if not all(math.isfinite(v) for v in vals.values()):
            raise ValueError(f"a yielding scene needs finite parameters, got {vals}")
        if self.human_speed_mps <= 0 or self.decel_mps2 <= 0 or self.brake_at_s < 0 or self.stop_gap_m < 0:
            raise ValueError(
                f"a yielding human moves, brakes (decel > 0) from t >= 0 and stops short "
                f"(gap >= 0), got {vals}"
            )
        if self.ego_speed_mps < 0:
            raise ValueError(f"ego speed must be >= 0, got {self.ego_speed_mps}")

    @property
    def human_stop_y_m(self) -> float:
        """The human's centre when stopped: its front ``stop_gap_m`` short of the ego's side."""
        return -CAR_WIDTH_M / 2.0 - self.stop_gap_m - CAR_LENGTH_M / 2.0

    @property
    def human_y0_m(self) -> float:
        v = self.human_speed_mps
        return self.human_stop_y_m - v * self.brake_at_s - v * v / (2.0 * self.decel_mps2)

    def tracks(self, ego_id: int, human_id: int, n_steps: int = 50) -> list[SynthTrack]:
        """[ego, human] over ``n_steps`` frames at 10 Hz."""
        return [
            straight_track(ego_id, self.ego_x0_m, 0.0, 0.0, np.full(n_steps, self.ego_speed_mps)),
            decel_track(
                human_id,
                0.0,
                self.human_y0_m,
                math.pi / 2,
                self.human_speed_mps,
                self.decel_mps2,
                self.brake_at_s,
                n_steps,
            ),
        ]


def write_scenes(path: Path, scenes: Iterable[Sequence[SynthTrack]]) -> tuple[Path, list[tuple[int, int]]]:
    """Two-car scenes (``[ego, other]`` each) in one log, ``SCENE_SPACING_M`` apart; the log and its pairs."""
    tracks, pairs = [], []
    for k, (ego, other) in enumerate(scenes):
        tracks += [shifted(ego, SCENE_SPACING_M * k, 0.0), shifted(other, SCENE_SPACING_M * k, 0.0)]
        pairs.append((ego.track_id, other.track_id))
    ids = [t.track_id for t in tracks]
    if len(set(ids)) != len(ids):
        raise ValueError("track ids must be unique across the scenes of one log")
    return write_interaction_csv(path, tracks), pairs
