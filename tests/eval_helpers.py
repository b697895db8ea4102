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


def decel_track(track_id: int, x0: float, y0: float, psi: float, v0_mps: float, decel_mps2: float,
                t_brake_s: float, n_steps: int) -> SynthTrack:
    """Constant speed until ``t_brake_s``, then braking at ``decel_mps2`` to a stop (held)."""
    t = DT_MS * np.arange(n_steps) / 1000.0
    v = np.where(t < t_brake_s, v0_mps, np.maximum(v0_mps - decel_mps2 * (t - t_brake_s), 0.0))
    return straight_track(track_id, x0, y0, psi, v)


def scenario_tracks(n_steps: int = 50) -> dict[str, list[SynthTrack]]:
    """Three two-car logs with known answers (10 Hz, ``n_steps`` frames).

    - ``collide``: the ego (1) drives at 10 m/s into a car (2) creeping at 1 m/s 30 m ahead in its
      lane: contact at (30 - 4.6) / 9 = 2.8 s.
    - ``far``: two cars (3, 4) side by side 9 m apart laterally, same direction and speed (4 m/s).
    - ``yield``: the ego (5) crosses an intersection at 5 m/s along +x (its centre at x = 0 at 2.5 s);
      the human (6) approaches from the south at 10 m/s, brakes at 5 m/s^2 from 0.3 s on and stops
      with its front 1.5 m short of the ego's lane (a yielding human, as in the paper's Fig. 2). With
      the full bound it could have kept going: the full BRT flags it inside the grid from 1.0 s on.
    """
    collide = [straight_track(1, -30.0, 0.0, 0.0, np.full(n_steps, 10.0)),
               straight_track(2, 0.0, 0.0, 0.0, np.full(n_steps, 1.0))]
    far = [straight_track(3, 0.0, 0.0, 0.0, np.full(n_steps, 4.0)),
           straight_track(4, 0.0, 9.0, 0.0, np.full(n_steps, 4.0))]
    # human: 10 m/s, braking at 5 m/s^2 from 0.3 s (3 m, then 10 m to a stop) to y = -4.85, its front
    # 1.5 m short of the ego's side (y = -1.05); both cars are inside the BRT grid from the start
    yld = [straight_track(5, -12.5, 0.0, 0.0, np.full(n_steps, 5.0)),
           decel_track(6, 0.0, -17.85, math.pi / 2, 10.0, 5.0, 0.3, n_steps)]
    return {"collide": collide, "far": far, "yield": yld}


def shifted(tr: SynthTrack, dx: float, dy: float) -> SynthTrack:
    return SynthTrack(tr.track_id, tr.t_ms, tr.x + dx, tr.y + dy, tr.psi, tr.v, tr.length, tr.width,
                      tr.agent_type)


def write_scenarios(root: Path) -> tuple[Path, Path]:
    """All scenarios in one log, 1 km apart (so only the listed pairs meet), and its pairs file."""
    tracks = []
    pairs = []
    for k, (_, trs) in enumerate(sorted(scenario_tracks().items())):
        tracks += [shifted(t, 1000.0 * k, 0.0) for t in trs]
        pairs.append((trs[0].track_id, trs[1].track_id))
    log = write_interaction_csv(root / "synth" / "vehicle_tracks_000.csv", tracks)
    pf = root / "pairs.txt"
    pf.write_text("".join(f"{e},{o}\n" for e, o in pairs))
    return log, pf


def eval_config(cache_dir: Path, **extra):
    """The demo cache profile (brt_cache.profiles: 4 entries) in ``cache_dir``, so a test session and
    ``nabrt demo`` build the same cache."""
    from brt_cache.profiles import demo_overrides
    from common.config import load_config

    ov = demo_overrides()
    ov["cache.dir"] = str(cache_dir)
    ov.update(extra)
    return load_config(None, ov)


#: extra overrides of the evaluation tests' cache (none: the demo profile as it is)
TEST_CACHE_OVERRIDES: dict = {}


def shared_cache_dir(tmp_path_factory) -> Path:
    """One BRT cache folder for every evaluation test module of a session (built once)."""
    return tmp_path_factory.getbasetemp() / "eval-brt"
