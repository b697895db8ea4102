"""summary.json, pairs.csv and report.md from the per-pair results (schema: SCHEMA.md).

The report states what was measured and, from the numbers themselves, whether the paper's
ordering (full >= prediction >= negotiation flagged pairs) held and, where it did not, which pairs
break it and what their verdicts say about why.
"""

from __future__ import annotations

import csv
import json
import math
import os
import tempfile
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from nabrt.services.evaluation.metrics import (
    MONITORS,
    TTC_CAP_S,
    PairResult,
    diagnostics,
    summarise_monitors,
)

__all__ = [
    "SCHEMA_VERSION",
    "build_summary",
    "ordering_check",
    "write_summary",
    "write_pairs_csv",
    "write_report_md",
    "write_all",
    "load_summary",
]

SCHEMA_VERSION = 1


def ordering_check(results: Sequence[PairResult], monitors: Sequence[str] = MONITORS) -> dict[str, Any]:
    """Whether flagged counts are ordered full >= prediction >= negotiation, and the exceptions.

    Beyond counts, the pairs flagged by a less conservative monitor but not by the more
    conservative one before it are listed: the counts can be ordered while the sets are not nested.
    """
    counts = {m: sum(1 for r in results if r.monitors[m].flagged) for m in monitors}
    holds = all(counts[a] >= counts[b] for a, b in zip(monitors, monitors[1:]))
    exceptions = {}
    for a, b in zip(monitors, monitors[1:]):
        exceptions[f"{b}_not_{a}"] = [
            [r.log, r.ego, r.other] for r in results if r.monitors[b].flagged and not r.monitors[a].flagged
        ]
    return {"counts": counts, "holds": bool(holds), "exceptions": exceptions}


def _commentary(
    results: Sequence[PairResult], order: Mapping[str, Any], diag: Mapping[str, Any]
) -> list[str]:
    """Plain statements derived from the results (never canned conclusions)."""
    notes: list[str] = []
    c = order["counts"]
    chain = " >= ".join(f"{m} {c[m]}" for m in c)
    if not results:
        return ["No pair was evaluated."]
    if order["holds"]:
        notes.append(f"The flagged counts are ordered as in the paper: {chain}.")
    else:
        notes.append(f"The flagged counts are NOT ordered as in the paper: {chain}.")
    for key, pairs in order["exceptions"].items():
        if pairs:
            b, a = key.split("_not_")
            deg = diag[b]["degraded_steps"]
            notes.append(
                f"{len(pairs)} pair(s) flagged by '{b}' but not by '{a}' ({', '.join(map(str, pairs[:5]))}"
                f"{', ...' if len(pairs) > 5 else ''}). The BRTs nest on the lattice, so such a pair arises "
                f"from the frames differing (the full BRT is looked up in the Cartesian relative state, "
                f"the others in the human path's Frenet frame), from '{b}' falling back to a wider BRT "
                f"when degraded ({deg} degraded step(s) of {diag[b]['steps']}), or from a different "
                f"first-breach step."
            )
    inside = {m: diag[m]["flagged_inside_grid"] for m in c}
    outside_steps = {m: diag[m]["reasons"].get("outside grid", 0) for m in c}
    if any(outside_steps.values()):
        notes.append(
            "Breaches from the outside-grid fail-safe (a state beyond the BRT grid that the distance bound "
            "cannot prove safe for the monitor's own human bound): "
            + ", ".join(f"{m} {outside_steps[m]}" for m in c)
            + " step(s). "
            "Counting only breaches inside the grid (the BRT itself), the flagged pairs are: "
            + ", ".join(f"{m} {inside[m]}" for m in c)
            + "."
        )
    n = len(results)
    collided = sum(1 for r in results if r.truth.collided)
    danger = sum(1 for r in results if math.isfinite(r.truth.min_ttc_s) and r.truth.min_ttc_s < 2.0)
    notes.append(
        f"{n} pair(s); {collided} with box contact in the log; {danger} with a ground-truth "
        f"minimal TTC under 2 s (the paper's threshold for a dangerous interaction)."
    )
    for m in c:
        missed = diag[m]["collided_not_flagged"]
        late = diag[m]["flagged_after_contact"]
        if missed:
            notes.append(f"'{m}' did not flag {len(missed)} pair(s) whose boxes touched: {missed[:5]}.")
        if late:
            notes.append(f"'{m}' flagged {len(late)} colliding pair(s) only at or after contact: {late[:5]}.")
        reasons = diag[m]["reasons"]
        if reasons:
            top = ", ".join(f"{k} ({v})" for k, v in list(reasons.items())[:4])
            notes.append(f"'{m}' verdict reasons seen: {top}.")
    return notes


def build_summary(
    results: Sequence[PairResult],
    meta: Mapping[str, Any] | None = None,
    closed_loop: Mapping[str, Any] | None = None,
    figures: Sequence[str] = (),
) -> dict[str, Any]:
    """The summary.json document (SCHEMA.md)."""
    diag = diagnostics(results)
    order = ordering_check(results)
    summary: dict[str, Any] = {
        "schema_version": SCHEMA_VERSION,
        "meta": dict(meta or {}),
        "monitors": summarise_monitors(results),
        "pairs": [r.to_json() for r in results],
        "ordering": order,
        "diagnostics": diag,
        "notes": _commentary(results, order, diag),
        "figures": list(figures),
    }
    if closed_loop is not None:
        summary["closed_loop"] = dict(closed_loop)
    return summary


def _atomic_write(path: Path, text: str) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.")
    try:
        with os.fdopen(fd, "w", encoding="utf-8", newline="") as f:
            f.write(text)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def write_summary(path: Path, summary: Mapping[str, Any]) -> None:
    """summary.json, strict JSON (no NaN or Infinity: missing numbers are null)."""
    _atomic_write(Path(path), json.dumps(summary, indent=2, allow_nan=False) + "\n")


def load_summary(path: Path) -> dict[str, Any]:
    """Read a summary.json back, checking its schema version and top-level keys."""
    with open(path, encoding="utf-8") as f:
        data = json.load(f)
    if not isinstance(data, dict) or data.get("schema_version") != SCHEMA_VERSION:
        raise ValueError(f"{path}: not a nabrt summary.json of schema version {SCHEMA_VERSION}")
    for key in ("monitors", "pairs"):
        if key not in data:
            raise ValueError(f"{path}: missing {key!r}")
    return data


PAIR_FIELDS = ("flagged", "first_breach_ms", "rel_distance_m", "rel_speed_mps", "lead_time_s")


def write_pairs_csv(path: Path, summary: Mapping[str, Any]) -> None:
    """One row per pair: ground truth, then ``<monitor>_<field>`` for each monitor."""
    cols = ["log", "ego", "other", "min_ttc_s", "min_distance_m", "collided"]
    cols += [f"{m}_{f}" for m in MONITORS for f in PAIR_FIELDS]
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    with open(path, "w", encoding="utf-8", newline="") as f:
        w = csv.writer(f)
        w.writerow(cols)
        for p in summary["pairs"]:
            row = [
                p["log"],
                p["ego"],
                p["other"],
                _cell(p["min_ttc_s"]),
                _cell(p["min_distance_m"]),
                int(p["collided"]),
            ]
            for m in MONITORS:
                mm = p["monitors"][m]
                row += [int(mm["flagged"]) if f == "flagged" else _cell(mm[f]) for f in PAIR_FIELDS]
            w.writerow(row)


def _cell(x: Any) -> str:
    return "" if x is None else str(x)


def _fmt(x: Any, spec: str = ".2f") -> str:
    if x is None:
        return "–"
    if isinstance(x, bool):
        return "yes" if x else "no"
    if isinstance(x, (int, float)):
        return format(x, spec)
    return str(x)


def write_report_md(path: Path, summary: Mapping[str, Any]) -> None:
    """A human-readable report: the monitors table, commentary, per-pair tables, closed loop."""
    meta = summary.get("meta", {})
    lines = ["# nabrt evaluation report", ""]
    if meta:
        lines += ["| | |", "|---|---|"]
        lines += [
            f"| {k} | {v if not isinstance(v, (list, tuple)) else ', '.join(map(str, v))} |"
            for k, v in meta.items()
        ]
        lines.append("")
    lines += [
        "## Monitors (paper Sec. IV)",
        "",
        "| monitor | pairs | flagged | by the BRT | by the outside-grid fallback only | "
        "mean rel. distance at first breach (m) | mean rel. speed at first breach (m/s) | "
        "mean / median ground-truth min TTC of flagged (s) | flagged with no TTC |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for m, s in summary["monitors"].items():
        lines.append(
            f"| {m} | {s['pairs']} | {s['flagged']} | {_fmt(s.get('flagged_brt'))} | "
            f"{_fmt(s.get('flagged_outside_grid_only'))} | {_fmt(s['mean_rel_distance_m'])} | "
            f"{_fmt(s['mean_rel_speed_mps'])} | {_fmt(s['mean_min_ttc_s'])} / "
            f"{_fmt(s.get('median_min_ttc_s'))} | {_fmt(s.get('n_pairs_inf_ttc'))} |"
        )
    lines += [
        "",
        f"A ground-truth TTC that is infinite or above {TTC_CAP_S:.0f} s (cars that never head for "
        "contact) is left out of the mean and the median and counted in the last column.",
    ]
    lines += ["", "## Commentary", ""]
    lines += [f"- {n}" for n in summary.get("notes", [])]
    diag = summary.get("diagnostics", {})
    if diag:
        lines += [
            "",
            "## Verdict diagnostics",
            "",
            "| monitor | steps | breach steps | degraded steps | pairs flagged inside the grid | top reasons |",
            "|---|---|---|---|---|---|",
        ]
        for m, d in diag.items():
            top = "; ".join(f"{k}: {v}" for k, v in list(d["reasons"].items())[:3]) or "–"
            lines.append(
                f"| {m} | {d['steps']} | {d['breach_steps']} | {d['degraded_steps']} | "
                f"{d.get('flagged_inside_grid', '–')} | {top} |"
            )
    nn = summary.get("negotiation_narrowing")
    if nn and nn.get("steps_compared"):
        kc = nn.get("kept_controllers") or {}
        lines += [
            "",
            "## Negotiation layer against the predictor",
            "",
            f"Of {nn['steps_compared']} pair-steps where both monitors had a valid lookup, the "
            f"negotiation-aware union was the prediction's entry in {nn['same']}, narrower in "
            f"{nn['narrower']} and not narrower in {nn['not_narrower']}; its upper acceleration end "
            f"(what decides whether the human can reach the ego) was below the prediction's in "
            f"{nn['upper_end_below_prediction']}. Algorithm 1 kept a median of "
            f"{_fmt(kc.get('median'), '.0f')} controllers (p10 {_fmt(kc.get('p10'), '.0f')}, "
            f"p90 {_fmt(kc.get('p90'), '.0f')}).",
        ]
    lines += ["", "## Pairs", ""]
    for m in MONITORS:
        lines += [
            f"### {m}",
            "",
            "| log | ego | other | min TTC (s) | min dist (m) | contact | flagged | first breach (ms) | "
            "rel. dist (m) | rel. speed (m/s) | lead time (s) |",
            "|---|---|---|---|---|---|---|---|---|---|---|",
        ]
        for p in summary["pairs"]:
            mm = p["monitors"][m]
            lines.append(
                f"| {p['log']} | {p['ego']} | {p['other']} | {_fmt(p['min_ttc_s'])} | "
                f"{_fmt(p['min_distance_m'])} | {_fmt(p['collided'])} | {_fmt(mm['flagged'])} | "
                f"{_fmt(mm['first_breach_ms'], 'd')} | {_fmt(mm['rel_distance_m'])} | "
                f"{_fmt(mm['rel_speed_mps'])} | {_fmt(mm['lead_time_s'])} |"
            )
        lines.append("")
    cl = summary.get("closed_loop")
    if cl:
        lines += [
            "## Closed-loop counterfactual",
            "",
            "From each monitor's first breach on, the ego follows the safety controller (kinematic "
            "bicycle, maximising control from the BRT gradient) while the other car replays its log.",
            "",
            "| monitor | pairs taken over | contact avoided | contact in the log, avoided | "
            "mean progress lost (m) | hardest braking (m/s^2) |",
            "|---|---|---|---|---|---|",
        ]
        for m, s in cl.get("monitors", {}).items():
            lines.append(
                f"| {m} | {s['overridden']} | {s['contact_avoided']} | "
                f"{s['log_contacts_avoided']}/{s['log_contacts']} | "
                f"{_fmt(s['mean_progress_lost_m'])} | {_fmt(s['hardest_braking_mps2'])} |"
            )
        for n in cl.get("notes", []):
            lines.append(f"\n- {n}")
        lines.append("")
    figs = summary.get("figures", [])
    if figs:
        lines += ["## Figures", ""] + [f"![{Path(f).stem}]({f})" for f in figs] + [""]
    lines += ["Schema of summary.json: services/evaluation/SCHEMA.md.", ""]
    _atomic_write(Path(path), "\n".join(lines))


def write_all(out_dir: Path, summary: Mapping[str, Any]) -> dict[str, Path]:
    """summary.json, pairs.csv and report.md under ``out_dir``."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    paths = {"summary": out / "summary.json", "pairs": out / "pairs.csv", "report": out / "report.md"}
    write_summary(paths["summary"], summary)
    write_pairs_csv(paths["pairs"], summary)
    write_report_md(paths["report"], summary)
    return paths
