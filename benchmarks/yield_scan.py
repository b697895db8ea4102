"""Scan yielding scenes: where does each monitor flag a human who brakes to a stop short of the ego?

Every combination of the given human speeds, decelerations, braking starts, stop gaps, ego speeds and
ego start positions is one ``services.evaluation.synthetic.YieldScene`` (the human stops; no contact
ever happens). All scenes go into one log, 1 km apart, through one in-process evaluation (no
figures). Per scene it reports, for each monitor, whether and when it flags the pair and its minimal
value V over the steps with a valid lookup (metres-like: V < 0 is a breach); and how far the
negotiation-aware minimum lies above the prediction's. The summary counts the scenes the full BRT
flags and, of those, the ones the negotiation-aware BRT never flags, with and without a margin; and
the flags counted only from the human's braking start on and only after ``--lead-in-s`` (a track's
first second goes to the full BRT by the short-history rule, so a flag there measures that rule,
not the monitors: give scenes a lead-in with ``--brake-at 1.5``).
Prints a table and the JSON (``--json`` also writes it).

    .venv/bin/python benchmarks/yield_scan.py --profile demo --json benchmarks/results/yield_scan_demo.json
"""

from __future__ import annotations

import argparse
import itertools
import json
import tempfile
import time
from dataclasses import asdict
from pathlib import Path
from typing import Any

from nabrt.brt_cache.cache import ensure_cache
from nabrt.brt_cache.lookup import BRTSet
from nabrt.brt_cache.profiles import PROFILES
from nabrt.common.config import load_config
from nabrt.common.identity import MONITORS
from nabrt.services.evaluation.evaluate import run_evaluation
from nabrt.services.evaluation.synthetic import YieldScene, write_scenes


def scan_scenes(args: argparse.Namespace, cfg: Any) -> list[YieldScene]:
    """The grid of scenes whose human starts inside the BRT grid (the fail-safe would decide the rest)."""
    scenes = []
    for v_h, dec, t_b, gap, v_r, x0 in itertools.product(
        args.human_speeds, args.decels, args.brake_at, args.gaps, args.ego_speeds, args.ego_x0
    ):
        sc = YieldScene(v_h, dec, t_b, gap, v_r, x0)
        if abs(sc.human_y0_m) < cfg.grid.extent_y_m - 0.5 and abs(x0) < cfg.grid.extent_x_m - 0.5:
            scenes.append(sc)
    return scenes


def scene_row(scene: YieldScene, verdicts: list, margin: float, lead_in_s: float = 1.5) -> dict[str, Any]:
    """One scene's per-monitor outcome from its verdict stream (its tracks start at t = 0)."""
    mins = {m: None for m in MONITORS}
    first = {m: None for m in MONITORS}
    after_brake = {m: False for m in MONITORS}
    after_lead = {m: False for m in MONITORS}
    narrowed = 0
    for v in verdicts:
        mv = {x.monitor: x for x in v.monitors}
        t = int(v.timestamp_ms)
        for m in MONITORS:
            x = mv[m]
            if x.breach and first[m] is None:
                first[m] = t
            after_brake[m] |= bool(x.breach and t >= scene.brake_at_s * 1000.0)
            after_lead[m] |= bool(x.breach and t >= lead_in_s * 1000.0)
            if not x.reason:
                mins[m] = x.value if mins[m] is None else min(mins[m], x.value)
        neg, pred = mv["negotiation"], mv["prediction"]
        narrowed += bool(not neg.reason and not pred.reason and neg.value > pred.value + margin)
    row: dict[str, Any] = {"scene": asdict(scene), "steps": len(verdicts), "steps_narrowed": narrowed}
    for m in MONITORS:
        row[m] = {
            "flagged": first[m] is not None,
            "flagged_from_braking": after_brake[m],
            "flagged_after_lead_in": after_lead[m],
            "first_breach_ms": first[m],
            "min_value": None if mins[m] is None else round(float(mins[m]), 3),
        }
    p, n = mins["prediction"], mins["negotiation"]
    row["negotiation_minus_prediction"] = None if p is None or n is None else round(float(n - p), 3)
    return row


def summarize(rows: list[dict[str, Any]], margin: float) -> dict[str, Any]:
    full = [r for r in rows if r["full"]["flagged"]]
    cleared = [r for r in full if not r["negotiation"]["flagged"]]
    robust = [r for r in cleared if (r["negotiation"]["min_value"] or 0.0) >= margin]
    gains = [r["negotiation_minus_prediction"] for r in rows if r["negotiation_minus_prediction"] is not None]
    return {
        "scenes": len(rows),
        "flagged": {m: sum(r[m]["flagged"] for r in rows) for m in MONITORS},
        "flagged_from_braking": {m: sum(r[m]["flagged_from_braking"] for r in rows) for m in MONITORS},
        "flagged_after_lead_in": {m: sum(r[m]["flagged_after_lead_in"] for r in rows) for m in MONITORS},
        "full_flagged_negotiation_not": len(cleared),
        "full_flagged_negotiation_not_with_margin": len(robust),
        "full_flagged_prediction_not": sum(not r["prediction"]["flagged"] for r in full),
        # a narrower bound's BRT lies inside the full one, so these come from the frames (Frenet vs Cartesian)
        "prediction_flagged_full_not": sum(
            r["prediction"]["flagged"] and not r["full"]["flagged"] for r in rows
        ),
        "max_negotiation_minus_prediction_min_value": max(gains) if gains else None,
        "scenes_with_a_narrowed_step": sum(r["steps_narrowed"] > 0 for r in rows),
    }


def _fmt(row: dict[str, Any]) -> str:
    s = row["scene"]
    head = (
        f"vh {s['human_speed_mps']:4.1f} dec {s['decel_mps2']:3.1f} tb {s['brake_at_s']:3.1f} "
        f"gap {s['stop_gap_m']:3.1f} | vr {s['ego_speed_mps']:4.1f} x0 {s['ego_x0_m']:6.1f} |"
    )
    cells = []
    for m in MONITORS:
        r = row[m]
        fb = "-" if r["first_breach_ms"] is None else f"{r['first_breach_ms'] / 1000:.1f}s"
        mv = "  n/a" if r["min_value"] is None else f"{r['min_value']:+5.2f}"
        cells.append(f"{m[:4]} {fb:>5} {mv}")
    return head + " " + "  ".join(cells) + f" | narrowed {row['steps_narrowed']}"


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--profile", choices=sorted(PROFILES), default="demo", help="BRT cache profile")
    ap.add_argument("--cache-dir", default="", help="cache root (default: the configured one)")
    ap.add_argument("--human-speeds", type=float, nargs="+", default=[6.0, 8.0, 10.0, 12.0])
    ap.add_argument("--decels", type=float, nargs="+", default=[3.0, 5.0])
    ap.add_argument("--brake-at", type=float, nargs="+", default=[0.3])
    ap.add_argument("--gaps", type=float, nargs="+", default=[1.5, 3.0, 5.0])
    ap.add_argument("--ego-speeds", type=float, nargs="+", default=[2.0, 3.5, 5.0, 7.0])
    ap.add_argument("--ego-x0", type=float, nargs="+", default=[-15.0, -11.0, -7.0])
    ap.add_argument("--steps", type=int, default=50, help="frames per scene (10 Hz)")
    ap.add_argument(
        "--margin",
        type=float,
        default=0.25,
        help="a clearance below this minimal value counts as a knife edge (m)",
    )
    ap.add_argument(
        "--lead-in-s",
        type=float,
        default=1.5,
        help="flags also counted only from this time on (the short-history rule's first second)",
    )
    ap.add_argument("--json", default="", help="also write the result here")
    args = ap.parse_args()
    ov = PROFILES[args.profile]()
    if args.cache_dir:
        ov["cache.dir"] = args.cache_dir
    cfg = load_config(None, ov)
    brt = BRTSet.open(ensure_cache(cfg, progress=True))
    scenes = scan_scenes(args, cfg)
    if not scenes:
        ap.error("no scene starts inside the BRT grid; widen the ranges")
    t0 = time.perf_counter()
    runs: list = []
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        ids = [(2 * k + 1, 2 * k + 2) for k in range(len(scenes))]
        log, pairs = write_scenes(
            root / "yield_scan" / "vehicle_tracks_000.csv",
            [sc.tracks(e, o, args.steps) for sc, (e, o) in zip(scenes, ids)],
        )
        pairs_file = root / "pairs.txt"
        pairs_file.write_text("".join(f"{e},{o}\n" for e, o in pairs))
        run_evaluation(
            [log],
            cfg,
            root / "out",
            pairs=str(pairs_file),
            progress=False,
            brt=brt,
            keep_runs=runs,
            figures=False,
        )
    by_pair = {tuple(k)[-2:]: v for k, v in runs[0].verdicts.items()}
    rows = [scene_row(sc, by_pair[p], args.margin, args.lead_in_s) for sc, p in zip(scenes, ids)]
    out = {
        "profile": args.profile,
        "margin_m": args.margin,
        "steps": args.steps,
        "seconds": round(time.perf_counter() - t0, 1),
        "summary": summarize(rows, args.margin),
        "scenes": rows,
    }
    for row in rows:
        print(_fmt(row))
    text = json.dumps(out, indent=1)
    print(json.dumps(out["summary"], indent=1))
    if args.json:
        Path(args.json).write_text(text + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
