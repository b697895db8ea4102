"""``nabrt scenarios sumo``: simulate scenario logs on Eclipse SUMO and write them in the INTERACTION layout.

Per kind, one network (``netconvert`` of :mod:`.networks`) and its Lanelet2 map; per log, a demand
and driver mix drawn from ``numpy.random.default_rng([seed, kind index, log index])`` (which also
draws SUMO's ``--seed``), one SUMO run of ``warmup_s + seconds``, the log window converted
(:mod:`.convert`) and its ground truth (:mod:`.truth`). Output under ``DIR``::

    recorded_trackfiles/sumo_<kind>/vehicle_tracks_NNN.csv, .../meta_data.csv
    maps/sumo_<kind>.osm
    truth.json      (per log: tracks' drivers, collisions, conflicts, yields; merged across runs)

Nothing depends on the wall clock or the machine: the same seed and SUMO version give the same bytes.
"""

from __future__ import annotations

import json
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from nabrt.services.scenarios.convert import (
    Trajectory,
    read_collisions,
    read_fcd,
    to_trajectories,
    write_meta_csv,
    write_tracks_csv,
)
from nabrt.services.scenarios.drivers import CLASS_MIX, draw_vehicles, routes_xml
from nabrt.services.scenarios.lanelet_map import LaneGeom, build_lanelets, to_osm_xml
from nabrt.services.scenarios.networks import KINDS, edges_xml, network, nodes_xml
from nabrt.services.scenarios.sumonet import parse_net
from nabrt.services.scenarios.truth import TruthRules, extract_truth

__all__ = ["ORIGIN", "GenerateOptions", "scenario_name", "generate", "summarize", "TRUTH_FORMAT"]

#: (lat, lon) of every scenario map's metric origin (on UTM zone 32's central meridian)
ORIGIN = (49.0, 9.0)
TRUTH_FORMAT = 1


@dataclass(frozen=True)
class GenerateOptions:
    kinds: tuple[str, ...]
    logs: int
    seconds: float
    seed: int
    out: Path
    warmup_s: float = 30.0
    demand_scale: float = 1.0
    keep_sumo: bool = False


def scenario_name(kind: str) -> str:
    return "sumo_" + kind.replace("-", "_")


def _round(obj: Any) -> Any:
    if isinstance(obj, float):
        return round(obj, 4)
    if isinstance(obj, dict):
        return {k: _round(v) for k, v in obj.items()}
    if isinstance(obj, list):
        return [_round(v) for v in obj]
    return obj


def _sumo_collisions(
    path: Path, ids: dict[str, int], warmup_s: float, seconds: float
) -> list[dict[str, Any]]:
    out = []
    for c in read_collisions(path):
        if not warmup_s <= c.time_s < warmup_s + seconds:
            continue
        a, b = ids.get(c.collider), ids.get(c.victim)
        if a is None or b is None:
            continue
        out.append(
            {
                "t_ms": int(round((c.time_s - warmup_s) * 1000)),
                "collider": a,
                "victim": b,
                "type": c.kind,
                "lane": c.lane,
            }
        )
    # SUMO may report a lasting contact again: keep the first report of a pair within 5 s
    kept: list[dict[str, Any]] = []
    for rec in sorted(out, key=lambda c: (c["t_ms"], c["collider"], c["victim"])):
        pair = {rec["collider"], rec["victim"]}
        if any({k["collider"], k["victim"]} == pair and rec["t_ms"] - k["t_ms"] <= 5000 for k in kept):
            continue
        kept.append(rec)
    return kept


def _build_map(kind: str, work: Path, out: Path) -> Path:
    from nabrt.services.scenarios.sumo import netconvert

    net = network(kind)
    (work / "net.nod.xml").write_text(nodes_xml(net))
    (work / "net.edg.xml").write_text(edges_xml(net))
    net_file = netconvert(work / "net.nod.xml", work / "net.edg.xml", work / "net.net.xml")
    sumo_net = parse_net(net_file)
    build = build_lanelets(
        [LaneGeom(ln.id, ln.shape, ln.width_m) for ln in sumo_net.lanes.values()], sumo_net.links
    )
    osm = out / "maps" / f"{scenario_name(kind)}.osm"
    osm.parent.mkdir(parents=True, exist_ok=True)
    osm.write_text(to_osm_xml(build, ORIGIN))
    return net_file


def _one_log(
    kind: str, index: int, opts: GenerateOptions, net_file: Path, work: Path, rules: TruthRules
) -> tuple[list[Trajectory], dict[str, Any], int]:
    from nabrt.services.scenarios.sumo import STEP_S, simulate

    rng = np.random.default_rng([opts.seed, KINDS.index(kind), index])
    sumo_seed = int(rng.integers(1, 2**31 - 1))
    net = network(kind)
    vehicles = draw_vehicles(net, opts.warmup_s + opts.seconds, rng, CLASS_MIX, opts.demand_scale)
    routes = work / f"log{index:03d}.rou.xml"
    routes.write_text(routes_xml(net, vehicles))
    fcd, col = work / f"log{index:03d}.fcd.xml", work / f"log{index:03d}.collisions.xml"
    simulate(net_file, routes, opts.warmup_s + opts.seconds, sumo_seed, fcd, col)
    by_sumo = {v.id: v for v in vehicles}
    tracks = to_trajectories(
        read_fcd(fcd), {v.id: (v.length_m, v.width_m) for v in vehicles}, opts.warmup_s, opts.seconds, STEP_S
    )
    truth = extract_truth(tracks, rules)
    ids = {t.sumo_id: t.track_id for t in tracks}
    truth["sumo_collisions"] = _sumo_collisions(col, ids, opts.warmup_s, opts.seconds)
    for c in truth["collisions"]:  # SUMO's own report of the same contact, if it made one
        seen = [
            s
            for s in truth["sumo_collisions"]
            if {s["collider"], s["victim"]} == set(c["tracks"])
            and c["start_ms"] - 1000 <= s["t_ms"] <= c["end_ms"] + 1000
        ]
        c["sumo_type"] = seen[0]["type"] if seen else None
    truth["tracks"] = {
        str(t.track_id): {
            "sumo_id": t.sumo_id,
            "driver": by_sumo[t.sumo_id].driver,
            "params": by_sumo[t.sumo_id].params,
            "route": by_sumo[t.sumo_id].route,
            "length_m": by_sumo[t.sumo_id].length_m,
            "width_m": by_sumo[t.sumo_id].width_m,
        }
        for t in tracks
    }
    truth["kind"] = kind
    truth["sumo_seed"] = sumo_seed
    truth["counts"]["tracks"] = len(tracks)
    truth["counts"]["sumo_collisions"] = len(truth["sumo_collisions"])
    truth["counts"]["collisions_sumo_confirmed"] = sum(
        c["sumo_type"] is not None for c in truth["collisions"]
    )
    return tracks, truth, sumo_seed


def generate(opts: GenerateOptions, progress: bool = True) -> dict[str, Any]:
    """Simulate and write every log of ``opts`` (layout in the module docstring); returns truth.json's data."""
    from nabrt.services.scenarios.sumo import sumo_home, sumo_version

    sumo_home()  # SumoError before anything is written when the sim extra is missing
    for k in opts.kinds:
        if k not in KINDS:
            raise ValueError(f"unknown scenario kind {k!r}; expected one of {', '.join(KINDS)}")
    if opts.logs < 1 or opts.seconds <= 0 or opts.warmup_s < 0 or opts.logs > 1000:
        raise ValueError("need 1 <= logs <= 1000, seconds > 0 and warmup >= 0")
    rules = TruthRules()
    out = Path(opts.out)
    out.mkdir(parents=True, exist_ok=True)
    truth_path = out / "truth.json"
    doc: dict[str, Any] = {"format": TRUTH_FORMAT, "logs": {}}
    if truth_path.is_file():
        try:
            old = json.loads(truth_path.read_text())
        except json.JSONDecodeError as e:
            raise ValueError(f"{truth_path}: not JSON ({e}); remove it or use another --out") from None
        if old.get("format") == TRUTH_FORMAT and isinstance(old.get("logs"), dict):
            doc["logs"] = {
                k: v
                for k, v in old["logs"].items()
                if k.split("/")[0] not in {scenario_name(kind) for kind in opts.kinds}
            }
    doc["sumo_version"] = sumo_version()
    doc["rules"] = rules.as_dict()
    for kind in opts.kinds:
        scen = scenario_name(kind)
        rec_dir = out / "recorded_trackfiles" / scen
        rec_dir.mkdir(parents=True, exist_ok=True)
        for old_csv in rec_dir.glob("vehicle_tracks_*.csv"):
            old_csv.unlink()
        with tempfile.TemporaryDirectory(prefix=f"nabrt-{scen}-") as tmp:
            work = out / "sumo" / scen if opts.keep_sumo else Path(tmp)
            work.mkdir(parents=True, exist_ok=True)
            net_file = _build_map(kind, work, out)
            meta = []
            for i in range(opts.logs):
                tracks, truth, sumo_seed = _one_log(kind, i, opts, net_file, work, rules)
                write_tracks_csv(rec_dir / f"vehicle_tracks_{i:03d}.csv", tracks)
                truth.update(
                    seed=opts.seed,
                    log_index=i,
                    seconds=opts.seconds,
                    warmup_s=opts.warmup_s,
                    demand_scale=opts.demand_scale,
                )
                doc["logs"][f"{scen}/vehicle_tracks_{i:03d}"] = _round(truth)
                meta.append(
                    {
                        "id": f"{i:03d}",
                        "frameRate_hz": 10,
                        "locationId": scen,
                        "speedLimit_kmh": 50,
                        "duration": f"{opts.seconds:g}",
                        "originLat": ORIGIN[0],
                        "originLon": ORIGIN[1],
                        "simulated": "yes",
                        "simulator": f"sumo-{doc['sumo_version']}",
                        "seed": sumo_seed,
                    }
                )
                if progress:
                    c = truth["counts"]
                    print(
                        f"{scen}/vehicle_tracks_{i:03d}: {c['tracks']} tracks, {c['conflicts']} conflicts, "
                        f"{c['yield_resolved']} resolved by a yield, {c['collisions']} collisions "
                        f"({c['sumo_collisions']} reported by SUMO)",
                        flush=True,
                    )
            write_meta_csv(rec_dir / "meta_data.csv", meta)
    doc["counts"] = summarize(doc)["total"]
    truth_path.write_text(json.dumps(doc, indent=1, sort_keys=True) + "\n")
    return doc


# the counts of summarize(), in order: the logs, then the sums of each log's truth counts
SUMMARY_COUNTS = (
    "logs",
    "tracks",
    "conflicts",
    "yield_resolved",
    "collision_resolved",
    "yields",
    "collisions",
    "collisions_sumo_confirmed",
    "sumo_collisions",
)


def summarize(doc: dict[str, Any]) -> dict[str, Any]:
    """Counts per scenario and in total from truth.json's data."""
    keys = SUMMARY_COUNTS[1:]
    per: dict[str, dict[str, int]] = {}
    for name, log in sorted(doc.get("logs", {}).items()):
        scen = name.split("/")[0]
        acc = per.setdefault(scen, {k: 0 for k in SUMMARY_COUNTS})
        acc["logs"] += 1
        for k in keys:
            acc[k] += int(log.get("counts", {}).get(k, 0))
    total = {k: sum(p[k] for p in per.values()) for k in SUMMARY_COUNTS}
    return {"scenarios": per, "total": total}
