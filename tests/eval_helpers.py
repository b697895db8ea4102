"""Synthetic tracks, INTERACTION-format CSVs and verdict stand-ins for the evaluation tests."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from nabrt.services.evaluation.synthetic import (  # noqa: F401
    DT_MS,
    SynthTrack,
    YieldScene,
    decel_track,
    straight_track,
    write_interaction_csv,
    write_scenes,
)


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
        mvs = tuple(
            FakeMV(
                m,
                tb is not None and t >= tb,
                -1.0 if tb is not None and t >= tb else 1.0,
                reason="" if tb is None or t < tb else "breach",
            )
            for m, tb in first_breach_ms.items()
        )
        out.append(FakeVerdict(int(t), mvs))
    return out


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
    collide = [
        straight_track(1, -30.0, 0.0, 0.0, np.full(n_steps, 10.0)),
        straight_track(2, 0.0, 0.0, 0.0, np.full(n_steps, 1.0)),
    ]
    far = [
        straight_track(3, 0.0, 0.0, 0.0, np.full(n_steps, 4.0)),
        straight_track(4, 0.0, 9.0, 0.0, np.full(n_steps, 4.0)),
    ]
    # human: 10 m/s, braking at 5 m/s^2 from 0.3 s (3 m, then 10 m to a stop) to y = -4.85, its front
    # 1.5 m short of the ego's side (y = -1.05); both cars are inside the BRT grid from the start
    yld = YieldScene().tracks(5, 6, n_steps)
    return {"collide": collide, "far": far, "yield": yld}


def write_scenarios(root: Path) -> tuple[Path, Path]:
    """All scenarios in one log, 1 km apart (so only the listed pairs meet), and its pairs file."""
    log, pairs = write_scenes(
        root / "synth" / "vehicle_tracks_000.csv", [trs for _, trs in sorted(scenario_tracks().items())]
    )
    pf = root / "pairs.txt"
    pf.write_text("".join(f"{e},{o}\n" for e, o in pairs))
    return log, pf


def eval_config(cache_dir: Path, **extra):
    """The demo cache profile (brt_cache.profiles: 4 entries) in ``cache_dir``, so a test session and
    ``nabrt demo`` build the same cache."""
    from nabrt.brt_cache.profiles import demo_overrides
    from nabrt.common.config import load_config

    ov = demo_overrides()
    ov["cache.dir"] = str(cache_dir)
    ov.update(extra)
    return load_config(None, ov)


#: extra overrides of the evaluation tests' cache (none: the demo profile as it is)
TEST_CACHE_OVERRIDES: dict = {}


def shared_cache_dir(tmp_path_factory) -> Path:
    """One BRT cache folder for every evaluation test module of a session (built once)."""
    return tmp_path_factory.getbasetemp() / "eval-brt"
