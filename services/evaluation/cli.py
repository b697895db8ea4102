"""``nabrt eval`` (the paper's experiment on any log) and ``nabrt demo`` (the README's first command).

Light module: everything heavy is imported inside the handlers. Zenoh endpoints for
``--mode services`` come from the configuration (``--cfg zenoh.connect=...``), since ``--mode``
here chooses how the pairs are verified.
"""

from __future__ import annotations

import argparse
import sys
from typing import TYPE_CHECKING

from nabrt.common.cli_args import add_config_args, config_from_args

if TYPE_CHECKING:
    from nabrt.common.config import Config


def _eval(args: argparse.Namespace) -> int:
    from nabrt.services.evaluation.evaluate import EvalError, print_table, run_evaluation
    from nabrt.services.launcher import StackError
    from nabrt.services.stack_cli import cache_notice, profile_overrides

    cfg = config_from_args(args, **profile_overrides(args))
    if (args.data is None) == (not args.tracks):
        print("nabrt eval: give either --tracks CSV... or --data DIR", file=sys.stderr)
        return 2
    if args.data is not None:
        return _eval_data(args, cfg)
    if args.out is None:
        print("nabrt eval: --out DIR is required with --tracks", file=sys.stderr)
        return 2
    if args.map is not None:
        from nabrt.common.logs import LogError
        from nabrt.common.maps import MapError, map_warnings

        for track in args.tracks:
            try:
                for warning in map_warnings(track, args.map):
                    print(f"nabrt eval: warning: {warning}", file=sys.stderr)
            except (MapError, LogError, OSError) as exc:
                print(f"nabrt eval: {exc}", file=sys.stderr)
                return 2
    notice = cache_notice(cfg, args)
    if notice is not None:
        refuse, text = notice
        print(f"nabrt eval: {text}", file=sys.stderr, flush=True)
        if refuse:
            return 1
    try:
        summary = run_evaluation(
            args.tracks,
            cfg,
            args.out,
            map_path=args.map,
            pairs=args.pairs,
            mode=args.verify_mode,
            closed_loop=args.closed_loop,
            progress=True,
        )
    except EvalError as exc:
        print(f"nabrt eval: {exc}", file=sys.stderr)
        return 2
    except ValueError as exc:  # bad pairs file, bad log content: named by the reader
        print(f"nabrt eval: {exc}", file=sys.stderr)
        return 2
    except StackError as exc:  # an infrastructure failure of --mode services: a headline, then the details
        head, _, rest = str(exc).partition("\n")
        print(f"nabrt eval: FAILED: {head}", file=sys.stderr)
        if rest:
            print(rest, file=sys.stderr)
        return 1
    print_table(summary)
    print(f"report: {args.out}/report.md")
    return 0


def _eval_data(args: argparse.Namespace, cfg: Config) -> int:
    """``--data DIR``: every log of a data set with its own map, and the done measures."""
    from pathlib import Path

    from nabrt.services.evaluation.dataset import dataset_logs, print_done, run_dataset
    from nabrt.services.stack_cli import cache_notice

    if args.map is not None or args.verify_mode != "inprocess" or args.closed_loop:
        print(
            "nabrt eval: --data takes each log's own map and runs in process (no --map/--mode/--closed-loop)",
            file=sys.stderr,
        )
        return 2
    try:
        if not dataset_logs(args.data, args.only or ()):
            print(f"nabrt eval: --only {args.only} matches no log of {args.data}", file=sys.stderr)
            return 2
    except ValueError as exc:  # no such data set: say so before any cache build
        print(f"nabrt eval: {exc}", file=sys.stderr)
        return 2
    notice = cache_notice(cfg, args)
    if notice is not None:
        refuse, text = notice
        print(f"nabrt eval: {text}", file=sys.stderr, flush=True)
        if refuse:
            return 1
    if args.out is not None:
        out = args.out
    elif args.json is not None:
        out = str(Path(args.json).with_suffix("")) + "-logs"
    else:
        out = f"nabrt-eval-{Path(args.data).resolve().name}"
    try:
        doc = run_dataset(
            args.data,
            cfg,
            out,
            pairs=args.pairs,
            sample=args.sample,
            only=args.only or (),
            lead_in_s=args.lead_in_s,
            json_path=args.json,
        )
    except (ValueError, OSError) as exc:
        print(f"nabrt eval: {exc}", file=sys.stderr)
        return 2
    print_done(doc)
    print(f"measures: {args.json or Path(out) / 'dataset.json'}")
    return 0


def _demo(args: argparse.Namespace) -> int:
    from nabrt.common.config import load_config, parse_overrides
    from nabrt.services.evaluation.demo import demo_overrides, run_demo

    overrides = demo_overrides()
    overrides.update(parse_overrides(args.cfg or []))
    cfg = load_config(args.config, overrides)
    return run_demo(cfg, out_dir=args.out, inprocess=args.inprocess, closed_loop=not args.no_closed_loop)


def register(sub) -> None:
    p = sub.add_parser(
        "eval",
        help="Run the paper's experiment on logs and write a report",
        description="Verify every (ego, other) pair of INTERACTION-format logs with the full, "
        "prediction-based and negotiation-aware BRTs (both cars execute their logged "
        "motion) and write DIR/summary.json, DIR/pairs.csv, DIR/report.md and figures. "
        "Schema: services/evaluation/SCHEMA.md.",
    )
    p.add_argument("--tracks", nargs="+", metavar="CSV", help="INTERACTION-format track files")
    p.add_argument(
        "--data",
        metavar="DIR",
        default=None,
        help="a whole data set instead (DIR/recorded_trackfiles/*/vehicle_tracks_*.csv, each log with "
        "DIR/maps/<recording>.osm, DIR/truth.json if present): per-log reports under --out and the "
        "done measures of services/evaluation/dataset.py",
    )
    p.add_argument("--json", metavar="FILE", default=None, help="with --data: also write the measures here")
    p.add_argument(
        "--sample",
        type=int,
        default=None,
        metavar="N",
        help="with --data: per log every touching or yield pair plus at most N others (stable hash)",
    )
    p.add_argument(
        "--only",
        nargs="+",
        default=None,
        metavar="TEXT",
        help="with --data: only the logs whose <recording>/<file> contains one of these",
    )
    p.add_argument(
        "--lead-in-s",
        type=float,
        default=1.5,
        help="with --data: flags also counted only from this long after both tracks begin (default 1.5)",
    )
    p.add_argument("--map", metavar="OSM", default=None, help="Lanelet2 map for the predictor (optional)")
    p.add_argument(
        "--pairs",
        default="interacting",
        metavar="interacting|auto|FILE",
        help="which pairs: interacting (default), auto (every pair in range) or a file of EGO,OTHER lines",
    )
    p.add_argument(
        "--mode",
        dest="verify_mode",
        choices=("inprocess", "services"),
        default="inprocess",
        help="verify in this process (default) or through the running services",
    )
    p.add_argument(
        "--closed-loop",
        action="store_true",
        help="also run the closed-loop counterfactual (the ego follows each monitor's safety controller)",
    )
    p.add_argument("--out", default=None, metavar="DIR", help="output folder (required with --tracks)")
    from nabrt.services.stack_cli import add_cache_args

    add_cache_args(p)
    add_config_args(p)
    p.set_defaults(func=_eval)

    d = sub.add_parser(
        "demo",
        help="Build a small cache, start the stack, replay a real log, report",
        description="On a fresh machine: build (or reuse) the small BRT cache, start the embedded "
        "router and the services, replay a shipped real log (TAF-BW k729) through them, "
        "print the verdict table per monitor and write the report.",
    )
    d.add_argument("--out", default="nabrt-demo", metavar="DIR", help="report folder (default ./nabrt-demo)")
    d.add_argument(
        "--inprocess", action="store_true", help="verify in this process instead of through the services"
    )
    d.add_argument("--no-closed-loop", action="store_true", help="skip the closed-loop counterfactual")
    add_config_args(d)
    d.set_defaults(func=_demo)
