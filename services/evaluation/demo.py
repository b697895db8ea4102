"""``nabrt demo``: the README's first command, end to end on a fresh machine.

1. build (or reuse) the small BRT cache (``brt_cache``'s demo profile, unless the configuration
   names another grid);
2. start the embedded router and the services (``services.launcher``) — or, with ``--inprocess``,
   verify in this process through the same logic;
3. replay a shipped real log — a TAF-BW k729 recording (real traffic at a signalised intersection in
   Karlsruhe, CC BY-NC-SA 4.0, ``data/taf-bw/ATTRIBUTION.md``) — through them, the predictor with
   the recording's Lanelet2 map;
4. print the verdict table per monitor and write the report (``nabrt eval``'s output).

Progress is printed throughout; the timings of each phase are printed at the end and stored in the
report's meta data.
"""

from __future__ import annotations

import sys
import time
from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from nabrt.common.config import Config

__all__ = [
    "DEMO_LOG",
    "DEMO_PAIRS",
    "demo_log_path",
    "demo_map_path",
    "demo_overrides",
    "run_demo",
    "print_pairs",
]

#: the shipped recording the demo replays, relative to the repository's data folder
DEMO_LOG = "taf-bw/recorded_trackfiles/k729_2022-03-16/vehicle_tracks_011.csv"
#: k729 has no pair that ``extract_pairs(interacting=True)`` calls a crossing or merge (cars queue
#: and follow at this signalised intersection), so the demo verifies every pair that comes within
#: ``pairs.range_m`` (``auto``): 6 ordered pairs in 12.5 s of traffic, one of them (both orders) with
#: touching boxes (a track that starts on top of a standing car).
DEMO_PAIRS = "auto"


def demo_log_path() -> Path:
    """The demo log in the shipped data (``nabrt.common.paths.DATA_ROOT``)."""
    from nabrt.common.paths import DATA_ROOT

    path = DATA_ROOT / DEMO_LOG
    if not path.is_file():
        raise FileNotFoundError(f"demo log not found: {path} (the shipped data folder is missing)")
    return path


def demo_map_path() -> Path:
    """The Lanelet2 map of the demo log (``data/taf-bw/maps/``)."""
    from nabrt.common.logs import find_map

    found = find_map(demo_log_path())
    if found is None:
        raise FileNotFoundError(f"the map of the demo log is missing (beside {demo_log_path()})")
    return found


def _say(text: str) -> None:
    print(f"[demo] {text}", file=sys.stderr, flush=True)


def demo_overrides() -> dict[str, Any]:
    """The demo cache profile (``brt_cache.profiles``: 15 entries, a few minutes to build); a user's
    ``--cfg`` applies on top. The lattice's omega margin is the configured default
    (``cache.omega_margin_radps``, above the predictor's measured heading-rate margin), so
    predictions map onto lattice entries."""
    from nabrt.brt_cache.profiles import demo_overrides

    return dict(demo_overrides())


def print_pairs(summary: dict[str, Any]) -> None:
    """One line per pair: ground truth and each monitor's first breach."""
    print(
        f"{'ego':>6} {'other':>6} {'min TTC s':>9} {'min dist m':>10} {'contact':>7}  first breach (ms): "
        "full / prediction / negotiation"
    )
    for p in summary["pairs"]:
        ttc = "inf" if p["min_ttc_s"] is None else f"{p['min_ttc_s']:.2f}"
        fb = " / ".join(
            "–" if not m["flagged"] else str(m["first_breach_ms"]) for m in p["monitors"].values()
        )
        print(
            f"{p['ego']:>6} {p['other']:>6} {ttc:>9} {p['min_distance_m']:>10.2f} {'yes' if p['collided'] else 'no':>7}  {fb}"
        )


def run_demo(
    cfg: Config, out_dir: str | Path = "nabrt-demo", inprocess: bool = False, closed_loop: bool = True
) -> int:
    """Run the demo; returns the exit code."""
    from nabrt.services.evaluation.evaluate import EvalError, print_table, run_evaluation

    t0 = time.perf_counter()
    timings: dict[str, float] = {}
    log_path = demo_log_path()
    _say(f"log: {log_path.relative_to(log_path.parents[4])} (TAF-BW, CC BY-NC-SA 4.0)")

    from nabrt.brt_cache.cache import ensure_cache
    from nabrt.brt_cache.lookup import BRTSet

    _say(f"BRT cache: grid {tuple(cfg.grid.shape)}, horizon {cfg.grid.horizon_s} s — building it if missing")
    t = time.perf_counter()
    brt = BRTSet.open(ensure_cache(cfg, progress=True))
    timings["cache_s"] = time.perf_counter() - t
    _say(f"BRT cache ready in {timings['cache_s']:.1f} s: {brt.cache_id}, {len(brt.entries)} entries")

    map_path = demo_map_path()
    mode = "inprocess" if inprocess else "services"
    if mode == "services":
        try:
            from nabrt.services.evaluation import stack  # noqa: F401
        except ImportError as exc:
            _say(f"the distributed stack is not available here ({exc}); verifying in process instead")
            mode = "inprocess"
    t = time.perf_counter()
    try:
        if mode == "services":
            from nabrt.services.evaluation.stack import RunningStack

            _say("starting the embedded router and the services")
            # the predictor service loads the maps beside the shipped logs (the same map and origin
            # as the in-process predictor gets from map_path)
            svc_cfg = cfg.replace({"predictor.maps_from": str(log_path.parents[2])})
            with RunningStack(svc_cfg, progress=True) as st:
                timings["stack_start_s"] = time.perf_counter() - t
                summary = run_evaluation(
                    [log_path],
                    svc_cfg,
                    out_dir,
                    pairs=DEMO_PAIRS,
                    mode="services",
                    map_path=str(map_path),
                    closed_loop=closed_loop,
                    progress=True,
                    brt=brt,
                    verify_services=st.verify_log,
                )
        else:
            _say("verifying in process (same logic as the services, no Zenoh)")
            summary = run_evaluation(
                [log_path],
                cfg,
                out_dir,
                pairs=DEMO_PAIRS,
                mode="inprocess",
                map_path=str(map_path),
                closed_loop=closed_loop,
                progress=True,
                brt=brt,
            )
    except (EvalError, RuntimeError, OSError) as exc:
        _say(f"failed: {type(exc).__name__}: {exc}")
        return 1
    timings["verify_and_report_s"] = time.perf_counter() - t
    timings["total_s"] = time.perf_counter() - t0
    print()
    print_table(summary)
    print_pairs(summary)
    print()
    for k, v in timings.items():
        print(f"{k:>22}: {v:7.1f}")
    print(f"report: {Path(out_dir) / 'report.md'}")
    return 0
