"""``nabrt eval --data DIR``: the evaluation of a whole data set, with the measures that say "done".

A data set is a folder in the INTERACTION layout (``recorded_trackfiles/<recording>/vehicle_tracks_*.csv``,
``maps/<recording>.osm``) and, for simulated sets, a ``truth.json`` (``services/scenarios/SCENARIOS.md``).
Every log is verified with its own map (:func:`evaluate.run_evaluation` per log, one BRT cache and
one set of stages per map), and the per-pair results are measured against what issue 19 asks:

- ``non_colliding``: among pairs whose boxes never touch, the pairs each monitor flags (target: the
  negotiation-aware monitor at most half of the full BRT's, prediction in between), the same counted
  only from the BRT itself (without the outside-grid fallback), and counted only from ``lead_in_s``
  after both tracks begin (a track's first second goes to the full BRT by the short-history rule);
- ``colliding``: every ordered pair of the log whose boxes touch within ``pairs.range_m`` (found from
  the log itself, whatever ``--pairs`` keeps), whether it was verified, and whether each monitor
  flagged it before contact (lead time > 0); a pair whose boxes already touch at its first verified
  step (a track that begins overlapping another) is counted apart, since nothing can flag it earlier;
- ``yields`` (with a truth): the yielding car as the human (ego = the car that passed first), flagged
  at all and flagged from the yield's start (when it begins to brake) on;
- ``roles`` (with a truth): :func:`roles.role_metric`, including the share of yields where the belief
  puts the yielding car on "follower" before it stops;
- ``outside_grid``: per monitor, the flagged pairs and breach steps that come from the distance
  fallback rather than the BRT.

``sample`` (``--sample N``) keeps the run short: per log, every pair that touches or belongs to a
yield of the truth, plus at most N others of the selected pairs, chosen by a stable hash (crc32 of
"log:ego:other"), so the same command gives the same subset.
"""

from __future__ import annotations

import json
import sys
import time
import zlib
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

from nabrt.common.identity import MONITORS

if TYPE_CHECKING:
    from nabrt.common.config import Config
    from nabrt.common.logs import Log
    from nabrt.services.evaluation.runner import LogRun

__all__ = [
    "dataset_logs",
    "contact_pairs",
    "select_pairs",
    "done_measures",
    "run_dataset",
    "print_done",
    "DATASET_SCHEMA_VERSION",
]

DATASET_SCHEMA_VERSION = 1


def dataset_logs(data_dir: str | Path, only: Sequence[str] = ()) -> list[tuple[Path, Path | None]]:
    """Every track file of the data set with its map (None where the recording has none), sorted;
    ``only``: keep the files whose "<recording>/<file stem>" contains one of these strings."""
    from nabrt.common.logs import find_map

    root = Path(data_dir)
    files = sorted((root / "recorded_trackfiles").glob("*/vehicle_tracks_*.csv"))
    if not files:
        raise ValueError(f"{root}: no recorded_trackfiles/<recording>/vehicle_tracks_*.csv")
    if only:
        files = [f for f in files if any(s in _log_key(f) for s in only)]
    return [(f, find_map(f)) for f in files]


def _log_key(path: Path) -> str:
    """The log's key in a truth.json: "<recording>/<file stem>"."""
    return f"{path.parent.name}/{path.stem}"


def contact_pairs(log: Log, cfg: Config) -> dict[tuple[int, int], int]:
    """Every ordered pair of vehicles whose boxes touch while within ``pairs.range_m`` (the windows of
    ``extract_pairs(interacting=False)``, with no minimal overlap), and its first contact (ms)."""
    from nabrt.common.pairs import extract_pairs
    from nabrt.services.evaluation.metrics import pair_ground_truth

    out: dict[tuple[int, int], int] = {}
    for p in extract_pairs(log, range_m=cfg.pairs.range_m, interacting=False, min_overlap_s=0.0):
        t = pair_ground_truth(log.tracks[p.ego], log.tracks[p.other], p.t_start_ms, p.t_end_ms)
        if t.collided and t.first_contact_ms is not None:
            key = (int(p.ego), int(p.other))
            out[key] = min(out.get(key, t.first_contact_ms), t.first_contact_ms)
    return out


def _yield_pairs(truth_log: Mapping[str, Any] | None) -> set[tuple[int, int]]:
    if not truth_log:
        return set()
    from nabrt.services.evaluation.roles import role_cases

    return {(c.ego, c.other) for c in role_cases(truth_log)}


def select_pairs(
    log: Log,
    cfg: Config,
    pairs: str,
    *,
    sample: int | None = None,
    keep: set[tuple[int, int]] = frozenset(),  # type: ignore[assignment]
) -> list[tuple[int, int]]:
    """The pairs of ``--pairs`` (``replay.logic.load_pairs``); with ``sample``, those in ``keep`` plus
    at most ``sample`` others, by a stable hash (module docstring)."""
    from nabrt.services.replay.logic import load_pairs

    chosen = load_pairs(log, pairs, cfg)
    if sample is None:
        return chosen
    if sample < 0:
        raise ValueError("sample must be >= 0")
    must = [p for p in chosen if p in keep]
    rest = sorted(
        (p for p in chosen if p not in keep),
        key=lambda p: zlib.crc32(f"{log.name}:{p[0]}:{p[1]}".encode()),
    )
    return sorted(must + rest[:sample])


def _first_breach_from(verdicts: Sequence[Any], monitor: str, from_ms: float) -> int | None:
    for v in verdicts:
        if int(v.timestamp_ms) < from_ms:
            continue
        for mv in v.monitors:
            if mv.monitor == monitor and mv.breach:
                return int(v.timestamp_ms)
    return None


def _share(a: int, b: int) -> float | None:
    return round(a / b, 4) if b else None


def done_measures(
    runs: Sequence[LogRun],
    contacts: Mapping[str, Mapping[tuple[int, int], int]],
    truth: Mapping[str, Mapping[str, Any]] | None = None,
    *,
    lead_in_s: float = 1.5,
) -> dict[str, Any]:
    """The measures of the module docstring from the evaluated runs.

    ``contacts``: per log (its run name), :func:`contact_pairs` of the log, also for logs that have
    no run (nothing selected: their touching pairs count as not verified); ``truth``: per run name,
    the log's entry of truth.json (or None for real data).
    """
    from nabrt.services.evaluation.roles import role_metric

    nc: dict[str, Any] = {m: {"flagged": 0, "flagged_brt": 0, "flagged_after_lead_in": 0} for m in MONITORS}
    n_nc = 0
    coll: dict[str, Any] = {
        "pairs": 0,
        "verified": 0,
        "not_verified": [],
        "contact_at_first_step": 0,
        **{
            m: {"flagged_before_contact": 0, "missed_or_late": [], "missed_or_late_with_history": []}
            for m in MONITORS
        },
    }
    og: dict[str, dict[str, Any]] = {
        m: {"flagged_pairs": 0, "flagged_outside_grid_only": 0, "outside_grid_breach_steps": 0}
        for m in MONITORS
    }
    yl: dict[str, Any] = {"pairs": 0, **{m: {"flagged": 0, "flagged_from_yield_start": 0} for m in MONITORS}}
    roles: list[dict[str, Any]] = []
    seen = {run.name for run in runs}
    for name, cont in sorted(contacts.items()):  # logs with touching pairs but nothing verified
        if name not in seen:
            coll["pairs"] += len(cont)
            coll["not_verified"] += [[name, *key] for key in sorted(cont)]
    for run in runs:
        by_pair = {(r.ego, r.other): r for r in run.results}
        cont = contacts.get(run.name, {})
        for key, t_contact in sorted(cont.items()):
            coll["pairs"] += 1
            r = by_pair.get(key)
            if r is None:
                coll["not_verified"].append([run.name, *key])
                continue
            coll["verified"] += 1
            vs = run.verdicts.get(key, [])
            # boxes that already touch at the pair's first verified step: no step to flag before
            at_first = bool(vs) and int(vs[0].timestamp_ms) >= t_contact
            coll["contact_at_first_step"] += int(at_first)
            for m in MONITORS:
                o = r.monitors[m]
                if o.flagged and o.first_breach_ms is not None and o.first_breach_ms < t_contact:
                    coll[m]["flagged_before_contact"] += 1
                else:
                    coll[m]["missed_or_late"].append([run.name, *key])
                    if not at_first:
                        coll[m]["missed_or_late_with_history"].append([run.name, *key])
        for r in run.results:
            for m in MONITORS:
                if r.monitors[m].flagged:
                    og[m]["flagged_pairs"] += 1
                    og[m]["flagged_outside_grid_only"] += int(r.first_grid_breach_ms.get(m) is None)
                og[m]["outside_grid_breach_steps"] += int(r.reasons.get(m, {}).get("outside grid", 0))
            if r.truth.collided or (r.ego, r.other) in cont:
                continue
            n_nc += 1
            vs = run.verdicts.get((r.ego, r.other), [])
            t_lead = (
                max(run.log.tracks[r.ego].t_start_ms, run.log.tracks[r.other].t_start_ms) + lead_in_s * 1e3
            )
            for m in MONITORS:
                nc[m]["flagged"] += int(r.monitors[m].flagged)
                nc[m]["flagged_brt"] += int(r.first_grid_breach_ms.get(m) is not None)
                nc[m]["flagged_after_lead_in"] += int(_first_breach_from(vs, m, t_lead) is not None)
        tl = (truth or {}).get(run.name)
        if tl:
            from nabrt.services.evaluation.roles import role_cases

            for case in role_cases(tl):
                r = by_pair.get((case.ego, case.other))
                if case.role != "follower" or r is None or r.truth.collided:
                    continue
                yl["pairs"] += 1
                vs = run.verdicts.get((case.ego, case.other), [])
                for m in MONITORS:
                    yl[m]["flagged"] += int(r.monitors[m].flagged)
                    yl[m]["flagged_from_yield_start"] += int(
                        _first_breach_from(vs, m, case.start_ms) is not None
                    )
            roles.append(role_metric(tl, run.negotiations, log=run.log))
    for m in MONITORS:
        nc[m]["share_of_full"] = _share(nc[m]["flagged"], nc["full"]["flagged"])
        nc[m]["share_of_full_brt"] = _share(nc[m]["flagged_brt"], nc["full"]["flagged_brt"])
        og[m]["outside_grid_share"] = _share(og[m]["flagged_outside_grid_only"], og[m]["flagged_pairs"])
    f, p, n = (nc[m]["flagged"] for m in MONITORS)
    out: dict[str, Any] = {
        "lead_in_s": lead_in_s,
        "non_colliding": {
            "pairs": n_nc,
            **nc,
            "target_met": bool(n_nc and 2 * n <= f and n <= p <= f),
        },
        "colliding": {
            **coll,
            "all_verified_and_flagged_before_contact": bool(
                coll["verified"] == coll["pairs"]
                and all(coll[m]["flagged_before_contact"] == coll["pairs"] for m in MONITORS)
            ),
            # the same, leaving out the contacts already there at the pair's first verified step
            "all_with_history_flagged_before_contact": bool(
                coll["verified"] == coll["pairs"]
                and all(not coll[m]["missed_or_late_with_history"] for m in MONITORS)
            ),
        },
        "outside_grid": og,
    }
    if truth is not None:
        out["yields"] = yl
        out["roles"] = _merge_roles(roles)
    return out


def _merge_roles(per_log: Sequence[Mapping[str, Any]]) -> dict[str, Any]:
    """The per-log role metrics' follower and leader counts added up (shares recomputed)."""
    keys = ("cases", "scored", "correct_at_pass", "correct_before_stop")
    out: dict[str, Any] = {}
    for role in ("follower", "leader"):
        tot: dict[str, Any] = {k: int(sum(m["summary"][role].get(k, 0) for m in per_log)) for k in keys}
        tot["correct_at_pass_share"] = _share(tot["correct_at_pass"], tot["scored"])
        tot["correct_before_stop_share"] = _share(tot["correct_before_stop"], tot["scored"])
        out[role] = tot
    fol = out["follower"]
    out["follower_target_met"] = bool(fol["cases"] and (fol["correct_before_stop"] >= 0.8 * fol["cases"]))
    return out


def run_dataset(
    data_dir: str | Path,
    cfg: Config,
    out_dir: str | Path,
    *,
    pairs: str = "interacting",
    sample: int | None = None,
    only: Sequence[str] = (),
    lead_in_s: float = 1.5,
    progress: bool = True,
    json_path: str | Path | None = None,
) -> dict[str, Any]:
    """Evaluate every log of ``data_dir`` (each with its map) and measure it (module docstring).

    Each log's report goes to ``out_dir/<recording>/<file stem>/``; the returned document (also
    written to ``json_path`` and ``out_dir/dataset.json``) holds the monitors' summary over all
    pairs and :func:`done_measures`.
    """
    from nabrt.brt_cache.cache import cache_dir, ensure_cache
    from nabrt.brt_cache.lookup import BRTSet
    from nabrt.common.identity import safe_log_name
    from nabrt.common.logs import load_log
    from nabrt.services.evaluation.evaluate import _default_stages, run_evaluation
    from nabrt.services.evaluation.metrics import negotiation_narrowing
    from nabrt.services.evaluation.report import build_summary, write_summary

    t0 = time.perf_counter()
    root = Path(data_dir)
    files = dataset_logs(root, only)
    truth_all = None
    if (root / "truth.json").is_file():
        truth_all = json.loads((root / "truth.json").read_text()).get("logs", {})
    brt = BRTSet.open(ensure_cache(cfg, progress=progress))
    stages_by_map: dict[Path | None, tuple[Any, Any]] = {}
    runs: list[LogRun] = []
    contacts: dict[str, dict[tuple[int, int], int]] = {}
    truth_by_run: dict[str, Mapping[str, Any]] = {}
    n_selected = 0
    for path, osm in files:
        log = load_log(path)
        tl = truth_all.get(_log_key(path)) if truth_all is not None else None
        cont = contact_pairs(log, cfg)
        contacts[safe_log_name(log.name)] = cont  # the run's name (runner.LogRun.name)
        chosen = select_pairs(log, cfg, pairs, sample=sample, keep=set(cont) | _yield_pairs(tl))
        n_selected += len(chosen)
        if osm not in stages_by_map:
            same_map = [load_log(p) for p, o in files if o == osm] if osm is not None else [log]
            stages_by_map[osm], _ = _default_stages(cfg, None if osm is None else str(osm), same_map)
        if progress:
            print(f"nabrt eval --data: {_log_key(path)}: {len(chosen)} pair(s)", file=sys.stderr, flush=True)
        if not chosen:
            continue
        pair_file = Path(out_dir) / _log_key(path) / "pairs.txt"
        pair_file.parent.mkdir(parents=True, exist_ok=True)
        pair_file.write_text("".join(f"{e},{o}\n" for e, o in chosen))
        kept: list[LogRun] = []
        run_evaluation(
            [path],
            cfg,
            pair_file.parent,
            map_path=None if osm is None else str(osm),
            pairs=str(pair_file),
            progress=False,
            figures=False,
            stages=stages_by_map[osm],
            brt=brt,
            keep_runs=kept,
        )
        for run in kept:
            runs.append(run)
            if tl is not None:
                truth_by_run[run.name] = tl
    results = [r for run in runs for r in run.results]
    summary = build_summary(results, meta={"data": str(root)})
    doc: dict[str, Any] = {
        "schema_version": DATASET_SCHEMA_VERSION,
        "meta": {
            "data": str(root),
            "logs": len(files),
            "logs_with_pairs": len(runs),
            "pairs_mode": pairs,
            "sample": sample,
            "only": list(only),
            "pairs_selected": n_selected,
            "cache_id": cache_dir(cfg).name,
            "wall_s": round(time.perf_counter() - t0, 1),
        },
        "monitors": summary["monitors"],
        "ordering": summary["ordering"],
        "diagnostics": {
            m: {k: v for k, v in d.items() if k not in ("collided_not_flagged", "flagged_after_contact")}
            for m, d in summary["diagnostics"].items()
        },
        "negotiation_narrowing": negotiation_narrowing(runs, brt.lattice, getattr(brt, "families", None)),
        "done": done_measures(
            runs, contacts, truth_by_run if truth_all is not None else None, lead_in_s=lead_in_s
        ),
    }
    out = Path(out_dir)
    write_summary(out / "dataset.json", doc)
    if json_path is not None:
        write_summary(Path(json_path), doc)
    return doc


def print_done(doc: Mapping[str, Any], file: Any = None) -> None:
    """The data set's table on the terminal: flags per monitor and the done measures."""
    f = file or sys.stdout
    d = doc["done"]
    nc, co, og = d["non_colliding"], d["colliding"], d["outside_grid"]
    print(
        f"{doc['meta']['data']}: {doc['meta']['pairs_selected']} pairs in {doc['meta']['logs']} logs", file=f
    )
    print(
        f"{'monitor':<12} {'flagged':>7} {'outside-grid only':>17} | non-colliding ({nc['pairs']}): "
        f"{'flagged':>7} {'by BRT':>6} {'after lead-in':>13} | colliding ({co['pairs']}, verified "
        f"{co['verified']}): flagged before contact",
        file=f,
    )
    for m in MONITORS:
        print(
            f"{m:<12} {og[m]['flagged_pairs']:>7} {og[m]['flagged_outside_grid_only']:>17} | "
            f"{'':>20}{nc[m]['flagged']:>7} {nc[m]['flagged_brt']:>6} {nc[m]['flagged_after_lead_in']:>13} | "
            f"{co[m]['flagged_before_contact']:>4}",
            file=f,
        )
    if "yields" in d:
        y = d["yields"]
        print(
            f"yields ({y['pairs']} non-colliding): flagged "
            + " / ".join(f"{y[m]['flagged']}" for m in MONITORS)
            + ", from the yield's start "
            + " / ".join(f"{y[m]['flagged_from_yield_start']}" for m in MONITORS),
            file=f,
        )
        fol = d["roles"]["follower"]
        print(
            f"roles: follower before it stops {fol['correct_before_stop']} of {fol['cases']} "
            f"({fol['scored']} scored); at the pass {fol['correct_at_pass']}",
            file=f,
        )
    print(
        f"non-colliding target (negotiation <= 1/2 full, prediction between): {nc['target_met']}; "
        f"every contact verified and flagged before contact: {co['all_verified_and_flagged_before_contact']} "
        f"({co['contact_at_first_step']} touching at their first verified step; the others: "
        f"{co['all_with_history_flagged_before_contact']})",
        file=f,
    )
