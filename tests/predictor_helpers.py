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


def synthetic_windows(n: int, recording: str, seed: int = 0, noise_m: float = 0.03):
    """``n`` windows of cars with constant acceleration and heading rate (drawn per car) over the
    1 s history and the 3 s future, positions jittered by ``noise_m``; constant velocity is wrong for
    all of them, so a model that learned anything beats it. ``recording`` names their log."""
    from nabrt.services.predictor.dataset import Windows
    from nabrt.services.predictor.features import smooth_kinematics

    rng = np.random.default_rng(seed)
    h, f, dt = 10, 30, 0.1
    hs, fut, spd, acc, om = [], [], [], [], []
    for _ in range(n):
        v0 = rng.uniform(4.0, 12.0)
        a = rng.uniform(-2.5, 1.5)
        w = rng.uniform(-0.3, 0.3)
        psi0 = rng.uniform(-math.pi, math.pi)
        t = np.arange(h + f + 1) * dt
        v = np.clip(v0 + a * t, 0.3, None)
        psi = psi0 + w * t
        x = np.concatenate([[0.0], np.cumsum(v[:-1] * np.cos(psi[:-1]) * dt)])
        y = np.concatenate([[0.0], np.cumsum(v[:-1] * np.sin(psi[:-1]) * dt)])
        x = x + rng.normal(0, noise_m, x.shape)
        y = y + rng.normal(0, noise_m, y.shape)
        speed, accel, omega = smooth_kinematics(x, y, dt)
        tm = 1000.0 + t * 1000.0
        hs.append(
            history_from_states(
                tm[: h + 1], x[: h + 1], y[: h + 1], psi[: h + 1], v[: h + 1], history_s=h * dt, dt_s=dt
            )
        )
        fut.append(np.stack([x[h + 1 :], y[h + 1 :]], -1))
        spd.append(speed[h:])
        acc.append(accel[h:])
        om.append(omega[h:])
    return Windows(
        hs,
        np.array(fut),
        np.array(spd),
        np.array(acc),
        np.array(om),
        [recording] * n,
        np.arange(n, dtype=np.int64),
        np.full(n, 2000, dtype=np.int64),
        np.array(["train"] * n, dtype=object),
    )
