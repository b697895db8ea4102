"""``nabrt eval``'s work: logs in, summary.json / pairs.csv / report.md / figures out.

One function, :func:`run_evaluation`, used by ``nabrt eval`` and ``nabrt demo``: load the logs,
open (or build) the BRT cache, verify every pair with the three monitors — in this process or
through the distributed stack — measure, optionally run the closed-loop counterfactual, draw the
figures and write the report.
"""

from __future__ import annotations

import contextlib
import logging
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

from nabrt.common.config import Config
from nabrt.services.evaluation.metrics import MONITORS, negotiation_narrowing
from nabrt.services.evaluation.report import build_summary, write_all

if TYPE_CHECKING:
    from nabrt.brt_cache.lookup import BRTSet
    from nabrt.common.logs import Log
    from nabrt.common.messages import Verdict
    from nabrt.services.evaluation.metrics import PairResult
    from nabrt.services.evaluation.runner import LogRun

__all__ = ["EvalError", "run_evaluation", "draw_figures", "pick_scene_pairs"]

_NO_MAP_NOTE = "no map given: the predictor runs without map features"

_log = logging.getLogger("nabrt.eval")


class EvalError(RuntimeError):
    """The evaluation cannot run (bad input path, no pair, stack unavailable), with the reason."""


def _say(progress: bool, text: str) -> None:
    if progress:
        print(text, file=sys.stderr, flush=True)


def load_logs(paths: Sequence[str | Path]) -> list[Log]:
    """Each CSV as a ``common.logs.Log``; a missing or unreadable file is an :class:`EvalError`."""
    from nabrt.common.logs import LogError, load_log

    logs = []
    for p in paths:
        path = Path(p)
        if not path.is_file():
            raise EvalError(f"--tracks: no such file: {path}")
        try:
            logs.append(load_log(path))
        except LogError as exc:
            raise EvalError(str(exc)) from None
    names = [lg.name for lg in logs]
    if len(set(names)) != len(names):
        raise EvalError(f"--tracks: two logs share a name ({names}); give each log once")
    return logs


def pick_scene_pairs(results: Sequence[PairResult], k: int = 2) -> list[PairResult]:
    """The pairs worth a Fig. 2: full-flagged but negotiation-safe first (the paper's example), then
    the pairs flagged by every monitor with the smallest ground-truth TTC."""
    diff = [r for r in results if r.monitors["full"].flagged and not r.monitors["negotiation"].flagged]
    rest = sorted(
        (r for r in results if r not in diff and r.monitors["full"].flagged),
        key=lambda r: (r.truth.min_ttc_s, r.truth.min_distance_m),
    )
    return (diff + rest)[:k]


def _scene_times(r: PairResult, verdicts: Sequence[Verdict]) -> list[int]:
    ts = [int(v.timestamp_ms) for v in verdicts]
    candidates = [t for m in MONITORS if (t := r.monitors[m].first_breach_ms) is not None]
    ref = r.truth.first_contact_ms if r.truth.collided else r.truth.min_distance_ms
    if ref is not None:
        candidates.append(ref)
    picks = sorted(set(int(p) for p in candidates if ts and ts[0] <= p <= ts[-1]))
    if not picks:
        picks = [ts[len(ts) // 2]] if ts else []
    if len(picks) > 3:
        picks = [picks[0], picks[len(picks) // 2], picks[-1]]
    return picks


def draw_figures(
    out_dir: Path,
    summary: dict[str, Any],
    runs: Sequence[LogRun],
    cfg: Config,
    brt: BRTSet,
    n_scenes: int = 2,
) -> list[str]:
    """All report figures under ``out_dir/figures``; returns their paths relative to ``out_dir``."""
    from nabrt.services.evaluation import plots

    if not plots.available():
        summary.setdefault("notes", []).append("matplotlib is not installed: no figures were drawn.")
        return []
    figs = []
    fdir = Path(out_dir) / "figures"
    figs.append(plots.plot_breach_scatter(summary, fdir / "breach_scatter.png"))
    try:
        figs.append(plots.plot_controllers(cfg, fdir / "controllers.png"))
    except Exception as exc:  # e.g. the negotiation package missing: say so, go on
        summary.setdefault("notes", []).append(f"controller figure not drawn: {type(exc).__name__}: {exc}")
    for run in runs:
        for r in pick_scene_pairs(run.results, n_scenes):
            tag = f"{run.name}_{r.ego}_{r.other}"
            vs = run.verdicts[(r.ego, r.other)]
            figs.append(
                plots.plot_scene(
                    run.log,
                    r.ego,
                    r.other,
                    _scene_times(r, vs),
                    brt,
                    vs,
                    run.predictions,
                    run.negotiations,
                    fdir / f"scene_{tag}.png",
                )
            )
            if run.negotiations:
                figs.append(
                    plots.plot_belief(
                        r.ego,
                        r.other,
                        run.negotiations,
                        fdir / f"belief_{tag}.png",
                        {m: r.monitors[m].first_breach_ms for m in MONITORS},
                    )
                )
    return [str(Path(f).relative_to(out_dir)) for f in figs]


def run_evaluation(
    tracks: Sequence[str | Path],
    cfg: Config,
    out_dir: str | Path,
    *,
    map_path: str | None = None,
    pairs: str = "interacting",
    mode: str = "inprocess",
    closed_loop: bool = False,
    progress: bool = True,
    t_range_ms: tuple[int, int] | None = None,
    figures: bool = True,
    stages: tuple[Any, Any] | None = None,
    brt: BRTSet | None = None,
    verify_services: Callable[..., Any] | None = None,
    keep_runs: list | None = None,
) -> dict[str, Any]:
    """Verify every pair of every log with the three monitors and write the report into ``out_dir``.

    ``stages`` overrides ``services.pipeline.default_stages(cfg)``; ``brt`` an open ``BRTSet``.
    ``mode="services"`` sends the logs through the distributed stack
    (``services.evaluation.stack.RunningStack``) instead of the in-process pipeline. ``keep_runs``, when
    given, receives each log's ``runner.LogRun`` (verdicts, recorded stage outputs).
    """
    if mode not in ("inprocess", "services"):
        raise EvalError(f"--mode must be inprocess or services, got {mode!r}")
    out = Path(out_dir)
    t_start = time.perf_counter()
    logs = load_logs(tracks)
    if map_path is not None and not Path(map_path).is_file():
        raise EvalError(f"--map: no such file: {map_path}")
    _say(progress, f"nabrt eval: {len(logs)} log(s), pairs={pairs}, mode={mode}")
    pair_lists = _resolve_pairs(logs, pairs, cfg)  # bad pairs input fails here, before any cache build
    if brt is None:
        from nabrt.brt_cache.cache import ensure_cache
        from nabrt.brt_cache.lookup import BRTSet

        _say(progress, "BRT cache: opening (building it on first use)")
        brt = BRTSet.open(ensure_cache(cfg, progress=progress))
    map_note = ""
    if stages is None and mode == "inprocess":
        stages, map_note = _default_stages(cfg, map_path, logs)
    elif stages is None:
        stages = (None, None)
        wanted, map_note = _services_map(cfg, map_path, logs)
        if verify_services is None:
            cfg = wanted  # the stack started below gets predictor.maps_from
        elif wanted.predictor.maps_from != cfg.predictor.maps_from:
            map_note = (
                f"map {map_path} NOT used: the running services have predictor.maps_from="
                f"{cfg.predictor.maps_from!r}, not {wanted.predictor.maps_from!r}"
            )
    predictor, negotiator = stages

    from nabrt.services.evaluation.runner import evaluate_log_inprocess

    runs = []
    with contextlib.ExitStack() as stack:
        if mode == "services" and verify_services is None:
            from nabrt.services.evaluation.stack import RunningStack, StackError

            _say(progress, "starting the embedded router and the services")
            try:
                verify_services = stack.enter_context(RunningStack(cfg, progress=progress)).verify_log
            except (StackError, OSError) as exc:
                raise EvalError(f"the services did not start: {exc}") from None
        for lg, pl in zip(logs, pair_lists):
            _say(
                progress,
                f"verifying {lg.name} ({len(lg.tracks)} tracks, {lg.duration_s:.1f} s, {len(pl)} pairs)",
            )
            if mode == "inprocess":
                run = evaluate_log_inprocess(
                    lg,
                    pl,
                    cfg,
                    brt=brt,
                    predictor=predictor,
                    negotiator=negotiator,
                    t_range_ms=t_range_ms,
                    progress=progress,
                )
            else:
                assert verify_services is not None  # mode "services": given, or the stack's, set above
                run = verify_services(lg, pl, cfg, t_range_ms=t_range_ms, progress=progress)
            _say(progress, f"  {len(run.results)} pair(s) verified in {run.wall_s:.1f} s")
            runs.append(run)
    results = [r for run in runs for r in run.results]
    if keep_runs is not None:
        keep_runs.extend(runs)

    cl_section = None
    if closed_loop:
        from nabrt.services.arbiter.logic import Arbiter
        from nabrt.services.evaluation.closed_loop import closed_loop_for_run, summarise_closed_loop
        from nabrt.services.pipeline import LocalLookup

        arbiter = Arbiter(cfg, lattice=brt.lattice, known_entries=list(brt.entries))
        n = sum(len(run.results) for run in runs) * len(MONITORS)
        bar = None
        if progress:
            from tqdm import tqdm

            bar = tqdm(total=n, desc="closed loop", unit="pair-monitor")
        cl_pairs = []
        for run in runs:
            cl_pairs += closed_loop_for_run(run, cfg, arbiter, LocalLookup(brt), progress=bar)
        if bar is not None:
            bar.close()
        cl_section = summarise_closed_loop(cl_pairs)
        if mode == "services":
            cl_section["notes"].append(
                "Closed loop ran in process on the services' verdicts; predictions and "
                "negotiation results came from the services' outputs."
            )

    meta = {
        "logs": [run.name for run in runs],
        "tracks": [str(t) for t in tracks],
        "map": map_path or "",
        "map_note": map_note,
        "pairs_mode": pairs,
        "mode": mode,
        "cache_id": getattr(brt, "cache_id", ""),
        "t_range_ms": list(t_range_ms) if t_range_ms else None,
        "verify_wall_s": round(sum(run.wall_s for run in runs), 2),
        "predictor": _stage_state(mode, predictor, runs, "predictions"),
        "negotiation": _stage_state(mode, negotiator, runs, "negotiations"),
    }
    summary = build_summary(results, meta=meta, closed_loop=cl_section)
    summary["negotiation_narrowing"] = negotiation_narrowing(
        runs, brt.lattice, getattr(brt, "families", None)
    )
    if figures:
        _say(progress, "drawing figures")
        summary["figures"] = draw_figures(out, summary, runs, cfg, brt)
    summary["meta"]["total_wall_s"] = round(time.perf_counter() - t_start, 2)
    paths = write_all(out, summary)
    _say(progress, f"wrote {paths['summary']}, {paths['pairs']}, {paths['report']}")
    return summary


def _resolve_pairs(logs: Sequence[Log], pairs: str, cfg: Config) -> list[list[tuple[int, int]]]:
    """Each log's (ego, other) list for ``--pairs``; a bad spec or file is an :class:`EvalError`."""
    from nabrt.services.replay.logic import ReplayError, load_pairs

    out = []
    for lg in logs:
        try:
            out.append(load_pairs(lg, pairs, cfg))
        except (ReplayError, OSError, ValueError) as exc:
            raise EvalError(f"--pairs for {lg.name}: {exc}") from None
    return out


def _stage_state(mode: str, stage: Any, runs: Sequence[LogRun], attr: str) -> str:
    """'running' when the stage produced outputs (services) or was loaded (in process)."""
    if mode == "services":
        return "running" if any(getattr(r, attr) for r in runs) else "no outputs seen"
    return "running" if stage is not None else "absent (its monitors fall back)"


def _default_stages(cfg: Config, map_path: str | None, logs: Sequence[Log]) -> tuple[tuple[Any, Any], str]:
    """The shipped predictor and negotiation stages; with ``map_path`` the predictor gets the lane
    map, projected with each log's own origin (``meta_data.csv``), so map features are used."""
    from nabrt.services.pipeline import default_stages

    predictor, negotiator = default_stages(cfg)
    if map_path is None:
        return (predictor, negotiator), _NO_MAP_NOTE
    try:
        from nabrt.common.identity import safe_log_name
        from nabrt.common.logs import map_origin
        from nabrt.common.maps import load_map
        from nabrt.services.predictor.logic import PredictionStage

        maps = {safe_log_name(lg.name): load_map(map_path, origin=map_origin(lg.path)) for lg in logs}
        predictor = PredictionStage.from_config(cfg, lane_maps=maps)
        return (predictor, negotiator), f"map {map_path} used by the predictor"
    except Exception as exc:  # the map only refines the prediction: go on without it, and say so
        _log.warning("map %s not used: %s: %s", map_path, type(exc).__name__, exc)
        return (predictor, negotiator), f"map {map_path} NOT used ({type(exc).__name__}: {exc})"


def _services_map(cfg: Config, map_path: str | None, logs: Sequence[Log]) -> tuple[Config, str]:
    """The services' configuration for ``map_path`` and a note: where it is the map beside every log
    in a dataset layout, ``predictor.maps_from`` = that dataset's root, so the predictor service uses
    the same map (and origin) as the in-process predictor would."""
    if map_path is None:
        return cfg, _NO_MAP_NOTE
    from nabrt.common.logs import find_map

    roots = set()
    for lg in logs:
        found = find_map(lg.path)
        if found is None or not Path(found).samefile(map_path):
            return cfg, (
                f"map {map_path} NOT used: the predictor service finds maps beside the logs "
                f"(<set>/maps/<recording>.osm), and {lg.path} has "
                f"{'none' if found is None else found}"
            )
        roots.add(str(Path(lg.path).resolve().parents[2]))
    if len(roots) != 1:
        return cfg, f"map {map_path} NOT used: the logs come from {len(roots)} dataset roots"
    root = roots.pop()
    return cfg.replace(
        {"predictor.maps_from": root}
    ), f"map {map_path} used by the predictor service (maps of {root})"


def print_table(summary: dict[str, Any], file: Any = None) -> None:
    """The per-monitor verdict table on the terminal."""
    f = file or sys.stdout
    head = (
        f"{'monitor':<12} {'pairs':>5} {'flagged':>7} {'by BRT':>6} {'outside':>7} {'rel.dist m':>10} "
        f"{'rel.speed m/s':>13} {'med TTC s':>9} {'no TTC':>6}"
    )
    print(head, file=f)
    print("-" * len(head), file=f)
    fmt = lambda x: "–" if x is None else f"{x:.2f}"  # noqa: E731
    for m, s in summary["monitors"].items():
        print(
            f"{m:<12} {s['pairs']:>5} {s['flagged']:>7} {s.get('flagged_brt', '–'):>6} "
            f"{s.get('flagged_outside_grid_only', '–'):>7} {fmt(s['mean_rel_distance_m']):>10} "
            f"{fmt(s['mean_rel_speed_mps']):>13} {fmt(s.get('median_min_ttc_s')):>9} "
            f"{s.get('n_pairs_inf_ttc', '–'):>6}",
            file=f,
        )
    for n in summary.get("notes", [])[:2]:
        print(f"note: {n}", file=f)
