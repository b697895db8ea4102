"""Fixtures for the predictor tests: a straight-road lane map stand-in and synthetic histories."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from nabrt.services.predictor.features import history_from_states

ROOT = Path(__file__).resolve().parents[1]
K729_001 = ROOT / "data/taf-bw/recorded_trackfiles/k729_2022-03-16/vehicle_tracks_001.csv"
K729_003 = ROOT / "data/taf-bw/recorded_trackfiles/k729_2022-03-16/vehicle_tracks_003.csv"
K733 = ROOT / "data/taf-bw/recorded_trackfiles/k733_2018-05-02/vehicle_tracks_000.csv"


def k729_map():
    """The real Lanelet2 map of the k729 recording, in its logs' frame."""
    from nabrt.common.maps import load_map_for_log

    return load_map_for_log(K729_003)


def straight_history(
    v_mps: float = 8.0,
    psi: float = 0.0,
    n: int = 11,
    dt_s: float = 0.1,
    x0: float = 0.0,
    y0: float = 0.0,
    track_id: int = 1,
    agent_type: str = "car",
):
    """A car driving straight at constant speed, ending at (x0, y0) at t = 1000 ms."""
    t = 1000.0 - dt_s * 1000.0 * np.arange(n - 1, -1, -1)
    back = (np.arange(n - 1, -1, -1)) * dt_s * v_mps
    x = x0 - back * math.cos(psi)
    y = y0 - back * math.sin(psi)
    return history_from_states(
        t,
        x,
        y,
        np.full(n, psi),
        np.full(n, v_mps),
        history_s=(n - 1) * dt_s,
        dt_s=dt_s,
        track_id=track_id,
        agent_type=agent_type,
    )
