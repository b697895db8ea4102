"""How often the outside-grid fail-safe would fire on logs: the share of pair-steps whose Cartesian
relative state lies inside candidate BRT grids (extent in x, y and the speed axis [0, v_max]), and
the share outside that the certificate (brt_cache.fallback, direction-aware) cannot prove safe, next
to the first design's certificate (distance - size > braking path + longest human path). Prints
JSON; what chose the default ±30 x ±20 m grid and v_max = 20 m/s, and what says whether a second,
coarser BRT over a wider extent would be worth building (only the outside-unproven share could move).

    .venv/bin/python benchmarks/grid_coverage.py --tracks data/taf-bw/recorded_trackfiles/k733_2018-05-02/vehicle_tracks_000.csv
    .venv/bin/python benchmarks/grid_coverage.py --tracks data/sumo-scenarios/recorded_trackfiles/*/*.csv --total
"""

from __future__ import annotations

import argparse
import json

import numpy as np

from nabrt.brt_cache.fallback import outside_grid_safe
from nabrt.common.config import load_config
from nabrt.common.frenet import relative_state_cartesian
from nabrt.common.logs import load_log
from nabrt.services.replay.logic import load_pairs

EXTENTS_M = ((15.0, 10.0), (20.0, 15.0), (25.0, 15.0), (30.0, 20.0))
V_MAX_MPS = (18.0, 20.0, 22.0)


def old_certificate(s: np.ndarray, cfg) -> np.ndarray:
    """The first design's bound, for comparison: both path lengths against the centre distance."""
    from nabrt.brt_cache.fallback import collision_size_m, saturated_path_m

    T, v_max = cfg.grid.horizon_s, cfg.limits.v_max_mps
    close = saturated_path_m(np.abs(s[:, 3]), cfg.limits.a_r_mps2[0], T, v_max) + saturated_path_m(
        np.abs(s[:, 4]), cfg.limits.a_h_mps2[1], T, v_max
    )
    return np.isfinite(s).all(axis=1) & (np.hypot(s[:, 0], s[:, 1]) - collision_size_m(cfg) > close)


def relative_states(log, pairs, range_m: float) -> np.ndarray:
    """(N, 5) Cartesian relative states of every co-present pair-step within ``range_m``."""
    out = []
    for ego, other in pairs:
        te, to = log.tracks[ego], log.tracks[other]
        t = np.intersect1d(te.t_ms, to.t_ms)
        ie, io = np.searchsorted(te.t_ms, t), np.searchsorted(to.t_ms, t)
        e = np.stack([te.x[ie], te.y[ie], te.psi[ie], te.v[ie]], 1)
        h = np.stack([to.x[io], to.y[io], to.psi[io], to.v[io]], 1)
        near = np.hypot(e[:, 0] - h[:, 0], e[:, 1] - h[:, 1]) <= range_m
        if near.any():
            out.append(np.asarray(relative_state_cartesian(e[near], h[near])))
    return np.concatenate(out) if out else np.zeros((0, 5))


def coverage_rows(name: str, s: np.ndarray, cfg, pairs: str) -> list[dict]:
    """One row per candidate grid: inside, and outside but unproven by the new and the old bound."""
    rows = []
    for v_max in V_MAX_MPS:
        c = cfg.replace({"limits.v_max_mps": v_max})
        proven = outside_grid_safe(s, c) if len(s) else np.zeros(0, bool)
        old = old_certificate(s, c) if len(s) else np.zeros(0, bool)
        speeds_in = (np.abs(s[:, 3]) <= v_max) & (np.abs(s[:, 4]) <= v_max)
        for ex, ey in EXTENTS_M:
            inside = (np.abs(s[:, 0]) <= ex) & (np.abs(s[:, 1]) <= ey) & speeds_in
            n = max(len(s), 1)
            rows.append(
                {
                    "log": name,
                    "pairs": pairs,
                    "pair_steps": int(len(s)),
                    "extent_m": [ex, ey],
                    "v_max_mps": v_max,
                    "inside": round(float(inside.sum()) / n, 5) if len(s) else None,
                    "speed_outside": round(float((~speeds_in).sum()) / n, 5) if len(s) else None,
                    "outside_unproven": round(float((~inside & ~proven).sum()) / n, 5) if len(s) else None,
                    "outside_unproven_old_bound": round(float((~inside & ~old).sum()) / n, 5)
                    if len(s)
                    else None,
                }
            )
    return rows


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--tracks", nargs="+", required=True)
    ap.add_argument("--pairs", default="interacting", help="auto | interacting | FILE")
    ap.add_argument("--total", action="store_true", help="one set of rows over all the logs together")
    args = ap.parse_args()
    cfg = load_config(env={})
    rows: list[dict] = []
    every = []
    for path in args.tracks:
        log = load_log(path)
        s = relative_states(log, load_pairs(log, args.pairs, cfg), cfg.pairs.range_m)
        if args.total:
            every.append(s)
        else:
            rows += coverage_rows(path, s, cfg, args.pairs)
    if args.total:
        rows = coverage_rows(f"{len(args.tracks)} logs", np.concatenate(every), cfg, args.pairs)
    print(json.dumps(rows, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
