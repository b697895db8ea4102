"""How often the outside-grid fail-safe would fire on a log: the share of pair-steps whose Cartesian
relative state lies inside candidate BRT grid extents, and the share outside that the distance bound
(brt_cache.fallback) cannot prove safe. Prints JSON; what chose the default ±30 x ±20 m grid.

    .venv/bin/python benchmarks/grid_coverage.py --tracks data/taf-bw/recorded_trackfiles/k733_2018-05-02/vehicle_tracks_000.csv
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


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--tracks", nargs="+", required=True)
    ap.add_argument("--pairs", default="interacting", help="auto | interacting | FILE")
    args = ap.parse_args()
    cfg = load_config(env={})
    rows = []
    for path in args.tracks:
        log = load_log(path)
        s = relative_states(log, load_pairs(log, args.pairs, cfg), cfg.pairs.range_m)
        proven = outside_grid_safe(s, cfg) if len(s) else np.zeros(0, bool)
        for ex, ey in EXTENTS_M:
            inside = (np.abs(s[:, 0]) <= ex) & (np.abs(s[:, 1]) <= ey)
            rows.append(
                {
                    "log": path,
                    "pairs": args.pairs,
                    "pair_steps": int(len(s)),
                    "extent_m": [ex, ey],
                    "inside": float(inside.mean()) if len(s) else None,
                    "outside_unproven": float((~inside & ~proven).mean()) if len(s) else None,
                }
            )
    print(json.dumps(rows, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
