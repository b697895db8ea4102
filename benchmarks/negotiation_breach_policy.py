"""The negotiation policy at and around the first breach of flagged pairs that did not collide
(issue 19, lever 2): per negotiated step, the belief, the number kept, the families kept and the
mass of the accelerating family (the last: its band is the top of the limits over the horizon) under
each role, against its share of Pi.

    python benchmarks/negotiation_breach_policy.py LOG.csv MAP.osm PAIRS.csv [--pairs N] [--out JSON]

``PAIRS.csv``: the per-pair table of ``nabrt eval --out D`` on that log (``D/<kind>/<stem>/pairs.csv``);
the first N non-colliding pairs the negotiation monitor flagged are replayed with the demo profile
(the cache at ``cache.dir``, not rebuilt), their negotiation results recorded with the games.

Measured 2026-12-18 ~00:48 UTC (load ~3; tree 87cb1bf plus this script): sumo_roundabout
vehicle_tracks_000, the first 3 such pairs of h19's measured run (PAIRS.csv of the h19 table in
services/evaluation/RESULTS.md), benchmarks/results/negotiation_breach_policy_rb000.json; summary in
RESULTS.md ("Issue 19, lever 2").
"""

from __future__ import annotations

import argparse
import csv
import json
import sys
import tempfile
from collections import defaultdict
from pathlib import Path
from typing import Any

import numpy as np


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("log")
    ap.add_argument("map")
    ap.add_argument("pairs_csv")
    ap.add_argument("--pairs", type=int, default=3)
    ap.add_argument("--out", default=None)
    a = ap.parse_args(argv)
    import nabrt.services.negotiation.logic as L
    from nabrt.brt_cache.cache import ensure_cache
    from nabrt.brt_cache.lookup import BRTSet
    from nabrt.brt_cache.profiles import demo_overrides
    from nabrt.common.config import load_config
    from nabrt.common.logs import load_log
    from nabrt.services.evaluation.evaluate import _default_stages, run_evaluation

    cfg = load_config(overrides=demo_overrides(), env={})
    with open(a.pairs_csv, newline="") as fh:
        rows = list(csv.DictReader(fh))
    sel = [
        (int(r["ego"]), int(r["other"]), int(r["negotiation_first_breach_ms"]))
        for r in rows
        if r["collided"] == "0" and r["negotiation_flagged"] == "1"
    ][: a.pairs]
    rec: dict[tuple[int, int], list[tuple[int, Any]]] = defaultdict(list)
    orig = L.NegotiationStage._results

    def _results(self: Any, frame: Any, keys_: Any, outs: Any) -> Any:
        for (e, o, _), res in zip(keys_, outs):
            if res.game is not None:
                rec[(e, o)].append((int(frame.timestamp_ms), res))
        return orig(self, frame, keys_, outs)

    L.NegotiationStage._results = _results  # type: ignore[method-assign]
    try:
        brt = BRTSet.open(ensure_cache(cfg, progress=False))
        fam = brt.families
        assert fam is not None, "the demo profile has profile families"
        stages, _ = _default_stages(cfg, a.map, [load_log(a.log)])
        with tempfile.TemporaryDirectory() as tmp:
            pf = Path(tmp) / "pairs.txt"
            pf.write_text("".join(f"{e},{o}\n" for e, o, _ in sel))
            run_evaluation(
                [a.log], cfg, Path(tmp) / "out", map_path=a.map, pairs=str(pf), progress=False,
                figures=False, stages=stages, brt=brt, keep_runs=[],
            )  # fmt: skip
    finally:
        L.NegotiationStage._results = orig  # type: ignore[method-assign]
    F = np.asarray(fam.family_of)
    top = fam.n_families - 1
    out: list[dict[str, Any]] = []
    for e, o, tb in sel:
        for ts, res in rec[(e, o)]:
            if abs(ts - tb) > 600 and ts % 1000:
                continue  # every second, and every step within 0.6 s of the first breach
            g = res.game
            pl, pf_ = g.p_leader, g.p_follower
            row = {
                "pair": [e, o],
                "t_ms": ts,
                "first_breach_ms": tb,
                "v0_mps": round(float(g.human_v0_mps), 2),
                "belief_leader": round(float(res.belief_leader), 3),
                "kept": len(res.kept),
                "kept_top_family_members": int(sum(1 for k in res.kept if F[k] == top)),
                "top_family_mass_leader": round(float(pl[F == top].sum()), 3),
                "top_family_mass_follower": round(float(pf_[F == top].sum()), 3),
                "top_family_share_of_pi": round(float(np.mean(F == top)), 3),
                "argmax_follower": [int(pf_.argmax()), int(F[pf_.argmax()]), round(float(pf_.max()), 4)],
                "families_kept": sorted({int(F[k]) for k in res.kept}),
                "entropy_follower_nats": round(float(-(pf_ * np.log(pf_ + 1e-300)).sum()), 3),
            }
            out.append(row)
            print(json.dumps(row))
    if a.out:
        Path(a.out).write_text(json.dumps(out, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
