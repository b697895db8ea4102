"""``nabrt predictor train|eval``: train the trajectory model, evaluate it against CV and CTRV.

Heavy imports (torch) happen inside the handlers only.
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
from pathlib import Path

from nabrt.common.cli_args import add_config_args, config_from_args

__all__ = ["register"]

log = logging.getLogger("nabrt.predictor")


def register(sub) -> None:
    p = sub.add_parser(
        "predictor",
        help="Train and evaluate the learned trajectory predictor",
        description="Train and evaluate the learned trajectory predictor (paper Sec. III-A).",
    )
    psub = p.add_subparsers(dest="predictor_command", metavar="ACTION")
    psub.required = True

    t = psub.add_parser(
        "train",
        help="train on the TAF-BW and simulated recordings and write safetensors + card",
        description="Train the model (seeded; leave-recordings-out cross-validation first, then every "
        "recording) and write the weights "
        "with a JSON card; by default over the shipped model.",
    )
    t.add_argument(
        "--data",
        metavar="DIR",
        default=None,
        help="dataset root with recorded_trackfiles/*/vehicle_tracks_*.csv (default: data/taf-bw and "
        "data/sumo-scenarios)",
    )
    t.add_argument(
        "--tracks",
        metavar="CSV",
        action="append",
        default=None,
        help="train on these track files instead (repeatable)",
    )
    t.add_argument(
        "--out",
        metavar="FILE",
        default=None,
        help="output .safetensors (default: services/predictor/weights/model.safetensors)",
    )
    t.add_argument("--epochs", type=int, default=16)
    t.add_argument("--sim-stride", type=int, default=6, help="thin simulated logs' windows (default 6)")
    t.add_argument("--seed", type=int, default=0)
    t.add_argument("--threads", type=int, default=1, help="torch CPU threads (default 1: shared machines)")
    t.add_argument("--modes", type=int, default=3, help="trajectory modes (default 3)")
    t.add_argument("--hidden", type=int, default=128, help="width of the trunk (default 128)")
    t.add_argument(
        "--no-loro", action="store_true", help="skip the leave-recordings-out cross-validation (smoke runs)"
    )
    t.add_argument("--max-windows", type=int, default=None, help="subsample windows (smoke runs)")
    t.add_argument("--no-map", action="store_true", help="train without map features")
    t.add_argument("--no-progress", action="store_true", help="no progress bar")
    add_config_args(t)
    t.set_defaults(func=_train)

    c = psub.add_parser(
        "crossval",
        help="leave-recordings-out cross-validation: per-recording FDE/ADE against CV and CTRV",
        description="Train one model per fold on every other recording and report on the held-out "
        "recordings only (folds: dataset.loro_folds; k733 and each simulated scenario held out whole). "
        "Writes {folds, per_recording, summary} as JSON and prints the moving-car table.",
    )
    c.add_argument("--data", metavar="DIR", action="append", default=None, help="dataset root (repeatable)")
    c.add_argument("--tracks", metavar="CSV", action="append", default=None, help="track files (repeatable)")
    c.add_argument("--json", metavar="OUT", required=True, help="write the report here")
    c.add_argument("--epochs", type=int, default=None)
    c.add_argument("--seed", type=int, default=0)
    c.add_argument("--threads", type=int, default=1)
    c.add_argument("--sim-stride", type=int, default=None, help="thin simulated logs' windows (default 6)")
    c.add_argument("--no-map", action="store_true", help="without map features")
    c.add_argument(
        "--calibration", metavar="FILE", default=None, help="also write the held-out CalibrationSet"
    )
    add_config_args(c)
    c.set_defaults(func=_crossval)

    e = psub.add_parser(
        "eval",
        help="ADE/FDE against constant velocity and CTRV, bound coverage",
        description="Evaluate on one track file; prints and writes {model, constant_velocity, "
        "constant_turn_rate, bound_coverage, agents}.",
    )
    e.add_argument("--tracks", metavar="CSV", required=True, help="INTERACTION-format track file")
    e.add_argument("--map", metavar="OSM", default=None, help="Lanelet2 map (origin from meta_data.csv)")
    e.add_argument("--json", metavar="OUT", required=True, help="write the report here")
    e.add_argument(
        "--weights", metavar="FILE", default=None, help="model (default: predictor.weights / shipped)"
    )
    e.add_argument(
        "--split",
        choices=("all", "train", "val"),
        default="all",
        help="only windows of this side of the training split (default all)",
    )
    add_config_args(e)
    e.set_defaults(func=_eval)


def _train(args: argparse.Namespace) -> int:
    cfg = config_from_args(args)
    from nabrt.common.logs import LogError
    from nabrt.services.predictor.train import TrainSettings, train

    try:
        paths = _logs_of(args.tracks, [args.data] if args.data else None)
    except LogError as exc:
        print(f"nabrt predictor train: {exc}", file=sys.stderr)
        return 2
    settings = TrainSettings(
        epochs=args.epochs,
        seed=args.seed,
        threads=args.threads,
        n_modes=args.modes,
        hidden=args.hidden,
        max_windows=args.max_windows,
        sim_stride=args.sim_stride,
    )
    try:
        card = train(
            cfg,
            logs=paths,
            out=args.out,
            settings=settings,
            progress=not args.no_progress,
            use_map=not args.no_map,
            loro=not args.no_loro,
        )
    except (ValueError, FileNotFoundError) as exc:
        print(f"nabrt predictor train: {exc}", file=sys.stderr)
        return 2
    summary = {
        s: {
            k: card["metrics"][s][k]
            for k in ("model", "constant_velocity", "constant_turn_rate", "bound_coverage", "agents")
        }
        for s in card["metrics"]
    }
    print(
        json.dumps(
            {
                "model_version": card["model_version"],
                "margins": card["margins"],
                "metrics": summary,
                "cpu_time_s": card["cpu_time_s"],
            },
            indent=2,
        )
    )
    return 0


def _logs_of(tracks: list[str] | None, data: list[str] | None) -> list[Path]:
    """``--tracks`` files, else every log under each ``--data`` root, else the repository's default set
    (TAF-BW and the simulated scenarios)."""
    from nabrt.common.logs import LogError, shipped_logs, track_files
    from nabrt.services.predictor.train import default_logs

    if tracks:
        return track_files(tracks, None)
    if data:
        out: list[Path] = []
        for d in data:
            found = shipped_logs(d)
            if not found:
                raise LogError(f"no track files under {d}")
            out.extend(found)
        return out
    return default_logs()


def _crossval(args: argparse.Namespace) -> int:
    cfg = config_from_args(args)
    import time

    from nabrt.common.logs import LogError
    from nabrt.services.predictor.evaluate import format_table
    from nabrt.services.predictor.train import TrainSettings, crossval, loro_summary, prepare

    try:
        paths = _logs_of(args.tracks, args.data)
    except LogError as exc:
        print(f"nabrt predictor crossval: {exc}", file=sys.stderr)
        return 2
    kw = {"seed": args.seed, "threads": args.threads}
    if args.epochs is not None:
        kw["epochs"] = args.epochs
    if args.sim_stride is not None:
        kw["sim_stride"] = args.sim_stride
    settings = TrainSettings(**kw)
    t0 = time.time()
    try:
        windows, inputs, maps, noisy = prepare(cfg, paths, settings, use_map=not args.no_map)
        res = crossval(cfg, windows, inputs, settings, with_map=bool(maps), noisy=noisy)
    except (ValueError, FileNotFoundError, LogError) as exc:
        print(f"nabrt predictor crossval: {exc}", file=sys.stderr)
        return 2
    report = {
        "folds": res["folds"],
        "shrink": res["shrink"],
        "per_recording": res["per_recording"],
        "summary": loro_summary(res["per_recording"]),
        "settings": settings.to_dict(),
        "wall_time_s": round(time.time() - t0, 1),
    }
    for group in ("moving", "stopped", "short"):
        print(f"== {group} (held out; model / CV)")
        print(format_table(res["per_recording"], group))
    print(json.dumps(report["summary"], indent=2))
    print("shrink:", {k: v for k, v in res["shrink"].items() if k != "grid"})
    Path(args.json).parent.mkdir(parents=True, exist_ok=True)
    Path(args.json).write_text(json.dumps(report, indent=2) + "\n")
    if args.calibration and res["calibration"] is not None:
        from safetensors.numpy import save_file

        cal = res["calibration"]
        save_file(cal.to_tensors(), args.calibration, metadata=cal.meta())
    return 0


def _eval(args: argparse.Namespace) -> int:
    cfg = config_from_args(args)
    from nabrt.common.logs import LogError, load_log, map_origin
    from nabrt.services.predictor.dataset import recording_of, windows_from_log
    from nabrt.services.predictor.evaluate import evaluate_windows
    from nabrt.services.predictor.logic import Predictor, WeightsError

    try:
        lg = load_log(args.tracks)
    except (LogError, OSError) as exc:
        print(f"nabrt predictor eval: {exc}", file=sys.stderr)
        return 2
    lane_map = None
    if args.map:
        try:
            from nabrt.common.maps import load_map
        except ImportError:
            print("nabrt predictor eval: --map needs common.maps, which is not installed", file=sys.stderr)
            return 2
        try:
            lane_map = load_map(args.map, origin=map_origin(args.tracks))
        except Exception as exc:
            print(f"nabrt predictor eval: cannot load map {args.map}: {exc}", file=sys.stderr)
            return 2
    try:
        pred = Predictor.load(args.weights, cfg)
    except WeightsError as exc:
        print(f"nabrt predictor eval: {exc}", file=sys.stderr)
        return 2
    p = cfg.predictor
    w = windows_from_log(lg, p.history_s, p.horizon_s, p.dt_s)
    if args.split != "all":
        w = w.subset(w.split == args.split)
    if len(w) == 0:
        print(
            f"nabrt predictor eval: {args.tracks} has no window of {p.history_s} s history + "
            f"{p.horizon_s} s future (split {args.split})",
            file=sys.stderr,
        )
        return 2
    report = evaluate_windows(pred, w, {lg.name: lane_map} if lane_map is not None else None)
    detail = report.pop("detail")
    print(json.dumps(report, indent=2))
    Path(args.json).parent.mkdir(parents=True, exist_ok=True)
    Path(args.json).write_text(json.dumps(report, indent=2) + "\n")
    log.info(
        "%s (%s, split %s): %d windows of %d tracks, map %s (used for %d), %d degraded %s; coverage on "
        "non-degraded %.3f; median D_a width %.2f m/s^2",
        lg.name,
        recording_of(lg.name),
        args.split,
        report["agents"],
        detail["tracks"],
        "given" if lane_map is not None else "none",
        detail["used_map"],
        detail["degraded"],
        detail["degraded_reasons"],
        detail["coverage_non_degraded"],
        detail["median_a_bound_width_mps2"],
    )
    return 0
