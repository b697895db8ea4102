"""How much of the constant-velocity error a leader explains: FDE@2s of CV and of a leader-aware IDM
per recording (issue 18's next lever; no training, fixed textbook parameters).

The shipped predictor sees one car's own history and the map, never the other cars, and reaches only
parity with CV on recordings it never saw. On k733 most of CV's 2 s error is longitudinal (speed
changes, not the path), and a car behind another one brakes and moves off with it. This probe puts a
number on that: for every moving window (``evaluate.window_groups``, the predictor's own split) it
takes the nearest car ahead on the same heading (0 < along < 60 m, |lateral| < 2 m, heading within
0.6 rad) at t0, rolls the follower forward with the Intelligent Driver Model (Treiber et al. 2000:
a_max 1.0 m/s², b 2.0 m/s², T 1.0 s, s0 2.0 m, no desired-speed term) against the leader held at
constant speed, along the follower's current heading; windows with no leader keep CV. Nothing is
fitted on any recording, so each row is a held-out figure.

Causality: the follower's state is the predictor's causal estimate; the leader's speed and heading
are the log's (``common.logs`` may smooth them with a centred window), a small look-ahead that a
service would replace by the leader's own causal estimate.

    .venv/bin/python benchmarks/predictor_leader_probe.py [--stride 5] [--json benchmarks/results/predictor_leader_probe.json]
"""

from __future__ import annotations

import argparse
import glob
import json
import math
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

IDM = {"a_max_mps2": 1.0, "b_mps2": 2.0, "headway_s": 1.0, "s0_m": 2.0, "a_min_mps2": -6.0}
LEADER = {"ahead_max_m": 60.0, "lateral_max_m": 2.0, "heading_max_rad": 0.6}


def recordings() -> list[tuple[str, list[Path]]]:
    """Every shipped real log alone, and each simulated scenario kind (its logs together)."""
    root = REPO / "data/taf-bw/recorded_trackfiles"
    out = [(f"{p.parent.name}/{p.stem}", [p]) for p in sorted(root.glob("*/vehicle_tracks_*.csv"))]
    for kind in ("intersection", "merge", "roundabout", "t_junction"):
        paths = sorted(
            glob.glob(str(REPO / f"data/sumo-scenarios/recorded_trackfiles/sumo_{kind}/vehicle_tracks_*.csv"))
        )
        if paths:
            out.append((f"sumo_{kind}", [Path(p) for p in paths]))
    return out


def leaders(windows, inputs, logs) -> tuple[np.ndarray, np.ndarray]:
    """Per window: bumper gap to the nearest leader (inf: none) and its speed along the follower."""
    by_name = {lg.name: lg for lg in logs}
    n = len(windows)
    gap, v_lead = np.full(n, np.inf), np.zeros(n)
    frames: dict[tuple[str, int], list] = {}
    for i in range(n):
        key = (windows.log_name[i], int(windows.t0_ms[i]))
        if key not in frames:
            frames[key] = by_name[key[0]].frame(key[1])
        x0, y0, psi0 = inputs.anchor[i]
        c, s = math.cos(psi0), math.sin(psi0)
        own = next((a for a in frames[key] if a.track_id == windows.track_id[i]), None)
        own_len = own.length_m if own is not None else 4.5
        for a in frames[key]:
            if a.track_id == windows.track_id[i]:
                continue
            dx, dy = a.x_m - x0, a.y_m - y0
            along, lat = c * dx + s * dy, -s * dx + c * dy
            dpsi = math.remainder(a.psi_rad - psi0, 2 * math.pi)
            if 0 < along < LEADER["ahead_max_m"] and abs(lat) < LEADER["lateral_max_m"]:
                if abs(dpsi) < LEADER["heading_max_rad"]:
                    g = along - 0.5 * (a.length_m + own_len)
                    if g < gap[i]:
                        gap[i], v_lead[i] = g, a.v_mps * math.cos(dpsi)
    return gap, v_lead


def idm_path(v0: np.ndarray, gap: np.ndarray, v_lead: np.ndarray, steps: int, dt: float) -> np.ndarray:
    """(N, steps) distance travelled: IDM behind a constant-speed leader, CV where there is none."""
    p = IDM
    v, s, g = v0.astype(np.float64).copy(), np.zeros_like(v0, dtype=np.float64), gap.copy()
    out = np.zeros((v0.shape[0], steps))
    has = np.isfinite(gap)
    for k in range(steps):
        desired = p["s0_m"] + np.maximum(
            0.0, v * p["headway_s"] + v * (v - v_lead) / (2 * math.sqrt(p["a_max_mps2"] * p["b_mps2"]))
        )
        inter = np.where(has, (desired / np.maximum(g, 0.1)) ** 2, 0.0)
        a = np.clip(p["a_max_mps2"] * (1.0 - inter), p["a_min_mps2"], p["a_max_mps2"])
        vn = np.clip(v + a * dt, 0.0, None)
        ds = 0.5 * (v + vn) * dt
        s, g, v = s + ds, g + v_lead * dt - ds, vn
        out[:, k] = s
    t = np.arange(1, steps + 1) * dt
    return np.where(has[:, None], out, v0[:, None] * t)


def probe(paths: list[Path], cfg, stride: int) -> dict:
    from nabrt.services.predictor.evaluate import baseline_cv, encode_windows, window_groups
    from nabrt.services.predictor.train import build_windows

    windows, logs = build_windows(paths, cfg, stride=stride)
    inputs = encode_windows(windows, None)
    dt, steps = cfg.predictor.dt_s, windows.future_xy.shape[1]
    k2 = int(round(2.0 / dt)) - 1
    moving = window_groups(inputs)["moving"]
    cv = baseline_cv(inputs, steps, dt)
    gap, v_lead = leaders(windows, inputs, logs)
    s = idm_path(inputs.v0, gap, v_lead, steps, dt)
    psi0 = inputs.anchor[:, 2:3]
    idm = np.stack([inputs.anchor[:, 0:1] + np.cos(psi0) * s, inputs.anchor[:, 1:2] + np.sin(psi0) * s], -1)

    def fde(pred: np.ndarray, m: np.ndarray) -> float:
        return (
            float(np.linalg.norm(pred[m, k2] - windows.future_xy[m, k2], axis=-1).mean())
            if m.any()
            else math.nan
        )

    led = moving & np.isfinite(gap)
    row = {"moving_windows": int(moving.sum()), "with_leader": int(led.sum())}
    row.update(cv_fde_2s=fde(cv, moving), idm_fde_2s=fde(idm, moving))
    row["ratio"] = row["idm_fde_2s"] / row["cv_fde_2s"] if row["cv_fde_2s"] > 0 else math.nan
    row.update(cv_fde_2s_led=fde(cv, led), idm_fde_2s_led=fde(idm, led))
    return row


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--stride", type=int, default=5, help="window stride in predictor steps (default 5)")
    ap.add_argument("--json", default="", help="write the table here")
    args = ap.parse_args()
    from nabrt.common.config import load_config

    cfg = load_config(env={})
    t0 = time.perf_counter()
    table = {}
    print(f"{'recording':40s} {'moving':>6s} {'leader':>6s} {'CV':>6s} {'IDM':>6s} {'ratio':>6s}")
    for name, paths in recordings():
        r = probe(paths, cfg, args.stride)
        table[name] = r
        print(
            f"{name:40s} {r['moving_windows']:6d} {r['with_leader']:6d} {r['cv_fde_2s']:6.3f} "
            f"{r['idm_fde_2s']:6.3f} {r['ratio']:6.3f}",
            flush=True,
        )
    doc = {
        "what": "FDE@2s (m) of CV and a leader-aware IDM per recording, moving windows, nothing fitted",
        "idm": IDM,
        "leader": LEADER,
        "stride": args.stride,
        "machine": {"host": platform.node(), "cpus": os.cpu_count(), "load": os.getloadavg()},
        "wall_s": round(time.perf_counter() - t0, 1),
        "recordings": table,
    }
    if args.json:
        Path(args.json).write_text(json.dumps(doc, indent=1, sort_keys=True) + "\n")
        print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
