"""``nabrt scenarios sumo`` (simulate logs with ground truth on Eclipse SUMO) and ``nabrt scenarios summary``.

Light module: SUMO and the generator are imported inside the handlers.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

KINDS = ("roundabout", "intersection", "t-junction", "merge")  # = networks.KINDS (checked by a test)


def _print_summary(summary: dict) -> None:
    from nabrt.services.scenarios.generate import SUMMARY_COUNTS

    heads = (
        "logs",
        "tracks",
        "conflicts",
        "by yield",
        "by collision",
        "yields",
        "collisions",
        "SUMO-confirmed",
        "SUMO reports",
    )
    print(f"{'scenario':<20}" + "".join(f"{h:>15}" for h in heads))
    for name, row in summary["scenarios"].items():
        print(f"{name:<20}" + "".join(f"{row.get(c, 0):>15}" for c in SUMMARY_COUNTS))
    print(f"{'total':<20}" + "".join(f"{summary['total'].get(c, 0):>15}" for c in SUMMARY_COUNTS))


def _sumo(args: argparse.Namespace) -> int:
    from nabrt.services.scenarios.generate import GenerateOptions, generate, summarize
    from nabrt.services.scenarios.sumo import SumoError

    kinds = tuple(dict.fromkeys(args.kind))
    try:
        doc = generate(
            GenerateOptions(
                kinds=kinds,
                logs=args.logs,
                seconds=args.seconds,
                seed=args.seed,
                out=Path(args.out),
                warmup_s=args.warmup,
                demand_scale=args.demand_scale,
                keep_sumo=args.keep_sumo,
            )
        )
    except (SumoError, ValueError, OSError) as exc:
        print(f"nabrt scenarios sumo: {exc}", file=sys.stderr)
        return 2
    _print_summary(summarize(doc))
    print(f"truth: {Path(args.out) / 'truth.json'}")
    return 0


def _summary(args: argparse.Namespace) -> int:
    from nabrt.services.scenarios.generate import summarize

    path = Path(args.dir) / "truth.json"
    try:
        doc = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as exc:
        print(f"nabrt scenarios summary: {path}: {exc}", file=sys.stderr)
        return 2
    if not isinstance(doc, dict) or not isinstance(doc.get("logs"), dict):
        print(f"nabrt scenarios summary: {path}: no 'logs' object", file=sys.stderr)
        return 2
    _print_summary(summarize(doc))
    return 0


def _positive(kind: type) -> Callable[[str], Any]:
    def parse(text: str) -> Any:
        val = kind(text)
        if val <= 0:
            raise argparse.ArgumentTypeError(f"must be > 0, not {text}")
        return val

    return parse


def register(sub) -> None:
    p = sub.add_parser(
        "scenarios",
        help="Simulated negotiation-rich logs with ground truth (Eclipse SUMO)",
        description="Generate INTERACTION-format logs, Lanelet2 maps and ground truth "
        "(conflicts, yields, collisions) with Eclipse SUMO (pip install -e '.[sim]'). "
        "Rules: services/scenarios/SCENARIOS.md.",
    )
    s = p.add_subparsers(dest="scenarios_command", metavar="SUBCOMMAND")
    s.required = True
    g = s.add_parser(
        "sumo",
        help="simulate logs of one or more scenario kinds",
        description="Simulate --logs logs of --seconds each per kind, deterministic for --seed and "
        "the SUMO version; writes DIR/recorded_trackfiles/sumo_<kind>/, DIR/maps/ and "
        "DIR/truth.json (merged with the other kinds already there).",
    )
    g.add_argument(
        "--kind",
        nargs="+",
        required=True,
        choices=KINDS,
        metavar="KIND",
        help=f"scenario kind(s): {', '.join(KINDS)}",
    )
    g.add_argument("--logs", type=_positive(int), default=1, help="logs per kind (default 1)")
    g.add_argument("--seconds", type=_positive(float), default=60.0, help="log length in s (default 60)")
    g.add_argument("--seed", type=int, required=True, help="seed of the demand, the drivers and SUMO")
    g.add_argument("--out", required=True, metavar="DIR", help="output folder")
    g.add_argument(
        "--warmup", type=float, default=30.0, help="simulated s before the log starts (default 30)"
    )
    g.add_argument(
        "--demand-scale", type=_positive(float), default=1.0, help="multiply every route's flow (default 1)"
    )
    g.add_argument("--keep-sumo", action="store_true", help="keep SUMO's inputs and outputs under DIR/sumo/")
    g.set_defaults(func=_sumo)
    m = s.add_parser("summary", help="print the counts of a generated set's truth.json")
    m.add_argument("dir", metavar="DIR", help="a folder written by 'nabrt scenarios sumo'")
    m.set_defaults(func=_summary)
