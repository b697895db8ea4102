"""``nabrt scenarios sumo`` end to end on Eclipse SUMO (the ``sim`` extra): determinism, the logs and
maps through the project's readers, the predictor's map features and Frenet paths on the map, the
truth's consistency with the track files, and ``nabrt eval`` on a generated log."""

from __future__ import annotations

import hashlib
import json
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("sumo", reason="needs the sim extra: pip install -e '.[sim]'")

from nabrt.common.frenet import FrenetPath
from nabrt.common.logs import load_log
from nabrt.common.maps import load_map_for_log
from nabrt.services.scenarios.drivers import DRIVER_CLASSES
from nabrt.services.scenarios.generate import GenerateOptions, generate, scenario_name
from nabrt.services.scenarios.lanelet_map import MIN_LANE_M, bound_problems
from nabrt.services.scenarios.networks import KINDS
from nabrt.services.scenarios.sumonet import parse_net
from nabrt.services.scenarios.truth import extract_truth

SHORT = {"logs": 1, "seconds": 20.0, "seed": 3, "warmup_s": 15.0}


def _checksums(root: Path) -> dict[str, str]:
    return {
        str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(root.rglob("*"))
        if p.is_file() and "sumo" not in p.relative_to(root).parts[:1]
    }


@pytest.fixture(scope="module")
def generated(tmp_path_factory):
    a = tmp_path_factory.mktemp("scen_a")
    b = tmp_path_factory.mktemp("scen_b")
    doc = generate(GenerateOptions(kinds=KINDS, out=a, keep_sumo=True, **SHORT), progress=False)
    generate(GenerateOptions(kinds=KINDS, out=b, **SHORT), progress=False)
    return {"a": a, "b": b, "doc": doc}


def _logs(root: Path) -> list[Path]:
    return sorted(root.glob("recorded_trackfiles/*/vehicle_tracks_*.csv"))


def test_generation_is_deterministic(generated):
    sums_a, sums_b = _checksums(generated["a"]), _checksums(generated["b"])
    assert sums_a == sums_b
    assert len([k for k in sums_a if k.endswith(".csv")]) == 2 * len(KINDS)  # a log and meta_data.csv each
    assert {f"maps/{scenario_name(k)}.osm" for k in KINDS} <= set(sums_a)
    assert generated["doc"]["sumo_version"] == "1.28.0"


def test_logs_and_maps_load_with_the_project_readers(generated):
    root = generated["a"]
    for path in _logs(root):
        log = load_log(path)
        assert log.frame_interval_ms == 100 and log.vehicles() and not log.gaps_ms
        scen = path.parent.name
        links = parse_net(root / "sumo" / scen / "net.net.xml")
        for backend in ("osm", "lanelet2"):
            lane_map = load_map_for_log(path, backend=backend)
            xs = np.concatenate([t.x for t in log.vehicles()])
            ys = np.concatenate([t.y for t in log.vehicles()])
            psi = np.concatenate([t.psi for t in log.vehicles()])
            assert np.median(lane_map.distance_to_centerlines(xs, ys, psi)) < 0.5, (scen, backend)
            for lane in lane_map.lanes.values():
                assert bound_problems(lane.left, lane.right, lane.centerline) == [], (scen, lane.id)
            ids = {
                r.find("tag[@k='sumo:lane']").attrib["v"]: int(r.attrib["id"])
                for r in ET.parse(lane_map.path).getroot().iter("relation")
            }
            for a, b in links.links:  # every SUMO connection is a successor (short lanes are contracted)
                if a in ids and b in ids:
                    assert ids[b] in lane_map.successors(ids[a]), (scen, backend, a, b)
                else:
                    short = [k for k in (a, b) if k not in ids]
                    assert all(
                        links.lanes[k].shape.shape[0] >= 2
                        and np.sum(np.hypot(*np.diff(links.lanes[k].shape, axis=0).T)) < MIN_LANE_M
                        for k in short
                    )


def test_predictor_features_and_frenet_paths_on_the_map(generated):
    from nabrt.services.predictor.lanes import candidate_lanes

    for path in _logs(generated["a"]):
        log = load_log(path, kinematics="file")
        lane_map = load_map_for_log(path)
        found, total = 0, 0
        for tr in log.vehicles():
            for i in range(0, len(tr), 10):
                if tr.v[i] < 2.0:
                    continue
                total += 1
                _, ok = candidate_lanes(lane_map, float(tr.x[i]), float(tr.y[i]), float(tr.psi[i]))
                found += bool(ok.any())
                near = lane_map.lanes_near(float(tr.x[i]), float(tr.y[i]), float(tr.psi[i]), 2.0)
                assert near, (path.parent.name, tr.track_id, i)
                seq = lane_map.lane_sequences(near[0].lane_id, 30.0)[0]
                _, d = FrenetPath(lane_map.centerline_of(seq)).project(float(tr.x[i]), float(tr.y[i]))
                assert abs(float(d)) < 0.6
        assert total and found == total, path.parent.name


def test_truth_matches_the_track_files(generated):
    doc = json.loads((generated["a"] / "truth.json").read_text())
    assert doc["rules"]["time_gap_s"] == 5.0 and set(doc["logs"]) == {
        f"{scenario_name(k)}/vehicle_tracks_000" for k in KINDS
    }
    assert sum(log["counts"]["conflicts"] for log in doc["logs"].values()) > 0
    for name, truth in doc["logs"].items():
        log = load_log(generated["a"] / "recorded_trackfiles" / f"{name}.csv", kinematics="file")
        assert set(truth["tracks"]) == {str(k) for k in log.tracks}
        assert all(t["driver"] in DRIVER_CLASSES for t in truth["tracks"].values())
        for c in truth["conflicts"]:
            assert set(c["tracks"]) <= set(log.tracks) and c["first"] in c["tracks"]
        for y in truth["yields"]:
            assert truth["conflicts"][y["conflict"]]["second"] == y["track"]
            assert y["start_ms"] <= y["end_ms"]
        again = extract_truth(list(log.tracks.values()))  # from the file alone
        assert [c["tracks"] for c in again["conflicts"]] == [c["tracks"] for c in truth["conflicts"]]
        assert again["collisions"] == [
            {k: v for k, v in c.items() if k != "sumo_type"} for c in truth["collisions"]
        ]


def test_cli_refuses_bad_arguments(tmp_path, capsys):
    from nabrt.services.cli import main

    with pytest.raises(SystemExit):
        main(["scenarios", "sumo", "--kind", "motorway", "--seed", "1", "--out", str(tmp_path)])
    with pytest.raises(SystemExit):
        main(
            ["scenarios", "sumo", "--kind", "merge", "--seconds", "0", "--seed", "1", "--out", str(tmp_path)]
        )
    (tmp_path / "truth.json").write_text("{not json")
    assert (
        main(
            [
                "scenarios",
                "sumo",
                "--kind",
                "merge",
                "--seconds",
                "5",
                "--warmup",
                "0",
                "--seed",
                "1",
                "--out",
                str(tmp_path),
            ]
        )
        == 2
    )
    assert "not JSON" in capsys.readouterr().err


@pytest.mark.slow
def test_eval_runs_on_a_generated_log(generated, tmp_path):
    from nabrt.services.cli import main

    doc = json.loads((generated["a"] / "truth.json").read_text())
    name, truth = next((n, t) for n, t in sorted(doc["logs"].items()) if t["conflicts"])
    a, b = truth["conflicts"][0]["tracks"]
    pairs = tmp_path / "pairs.txt"
    pairs.write_text(f"{a},{b}\n{b},{a}\n")
    scen = name.split("/")[0]
    tiny = [
        "grid.shape=[9,9,8,5,5]",
        "grid.extent_x_m=15.0",
        "grid.extent_y_m=10.0",
        "cache.a_lattice_step_mps2=4.0",
        "solver.accuracy=low",
        "solver.compile=off",
        "solver.threads=1",
        f"cache.dir={tmp_path / 'cache'}",
    ]
    args = [
        "eval",
        "--tracks",
        str(generated["a"] / "recorded_trackfiles" / f"{name}.csv"),
        "--map",
        str(generated["a"] / "maps" / f"{scen}.osm"),
        "--pairs",
        str(pairs),
        "--out",
        str(tmp_path / "out"),
    ]
    for kv in tiny:
        args += ["--cfg", kv]
    assert main(args) == 0
    summary = json.loads((tmp_path / "out" / "summary.json").read_text())
    assert {(p["ego"], p["other"]) for p in summary["pairs"]} == {(a, b), (b, a)}


def test_shipped_set_is_what_its_command_makes(tmp_path):
    """data/sumo-scenarios/README.md's command for the merge kind, one log: the same bytes as shipped."""
    shipped = Path(__file__).resolve().parents[1] / "data" / "sumo-scenarios"
    doc = generate(
        GenerateOptions(kinds=("merge",), logs=1, seconds=90.0, seed=14, out=tmp_path), progress=False
    )
    for rel in ("recorded_trackfiles/sumo_merge/vehicle_tracks_000.csv", "maps/sumo_merge.osm"):
        assert (tmp_path / rel).read_bytes() == (shipped / rel).read_bytes(), rel
    shipped_truth = json.loads((shipped / "truth.json").read_text())["logs"]["sumo_merge/vehicle_tracks_000"]
    assert doc["logs"]["sumo_merge/vehicle_tracks_000"] == shipped_truth
