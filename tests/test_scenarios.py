"""The scenarios package's pure parts on hand-built input (no SUMO needed): ground truth of a yield, a
collision and passes without conflict; the Lanelet2 map writer; the FCD conversion; the drivers."""

from __future__ import annotations

import json
import math
import xml.etree.ElementTree as ET

import numpy as np
import pytest

from nabrt.common.logs import load_log
from nabrt.common.maps import load_map, utm_project
from nabrt.services.evaluation.synthetic import straight_track
from nabrt.services.scenarios import cli as scen_cli
from nabrt.services.scenarios.convert import read_fcd, to_trajectories, write_tracks_csv
from nabrt.services.scenarios.drivers import DRIVER_CLASSES, draw_vehicles, routes_xml
from nabrt.services.scenarios.generate import summarize
from nabrt.services.scenarios.lanelet_map import (
    LaneGeom,
    bound_problems,
    build_lanelets,
    latlon_of,
    to_osm_xml,
)
from nabrt.services.scenarios.networks import KINDS, edges_xml, network, nodes_xml
from nabrt.services.scenarios.truth import (
    TruthRules,
    extract_truth,
    find_collisions,
    find_conflicts,
    footprints_overlap,
)


def _profile(*phases: tuple[float, float, float]) -> np.ndarray:
    """Per-step (0.1 s) speeds from (duration_s, v_start, v_end) phases with linear change."""
    out = []
    for dur, v0, v1 in phases:
        n = int(round(dur * 10))
        out.append(np.linspace(v0, v1, n, endpoint=False))
    return np.concatenate(out)


def yield_scene():
    """X (1) along +x at 10 m/s, at the origin at 6 s; Y (2) from the south at 10 m/s brakes at 4 m/s^2
    from 1.9 s to a stop 8.5 m short of X's path, waits until 7 s, then drives on."""
    x = straight_track(1, -60.0, 0.0, 0.0, np.full(160, 10.0))
    v_y = _profile((1.9, 10.0, 10.0), (2.5, 10.0, 0.0), (2.6, 0.0, 0.0), (4.0, 0.0, 10.0), (5.0, 10.0, 10.0))
    y = straight_track(2, 0.0, -40.0, math.pi / 2, v_y)
    return [x, y]


def test_yield_is_found_with_who_passed_first():
    truth = extract_truth(yield_scene())
    assert truth["counts"]["conflicts"] == 1
    c = truth["conflicts"][0]
    assert c["kind"] == "cross" and c["first"] == 1 and c["second"] == 2
    assert c["resolution"] == "yield" and c["collision"] is None
    assert abs(c["x"]) < 0.1 and -1.1 < c["y"] < 0.0
    (y,) = truth["yields"]
    assert y["track"] == 2 and y["for"] == 1 and y["conflict"] == 0 and y["stopped"]
    assert y["min_speed_mps"] == pytest.approx(0.0, abs=1e-6)
    assert y["ref_speed_mps"] == pytest.approx(10.0, abs=1e-6)
    # braking from 1.9 s at 4 m/s^2 has taken 10 % of the drop by 2.15 s: the last sample before is 2.1 s;
    # half regained (5 m/s at 2.5 m/s^2 from 7 s) at 9 s
    assert y["start_ms"] == 2100
    assert 8500 <= y["end_ms"] <= 9200
    assert truth["collisions"] == []


def test_collision_resolves_the_conflict():
    x = straight_track(1, -30.0, 0.0, 0.0, np.full(60, 10.0))
    y = straight_track(2, 0.0, -30.0, math.pi / 2, np.full(60, 10.0))
    truth = extract_truth([x, y])
    (col,) = truth["collisions"]
    assert col["tracks"] == [1, 2]
    # footprints (4.6 x 2.1) first touch when each centre is 3.35 m from the origin: t = 2.665 s
    assert col["start_ms"] == 2700 and col["end_ms"] == 3300
    (c,) = truth["conflicts"]
    assert c["resolution"] == "collision" and c["collision"] == 0


def test_passes_without_conflict():
    # crossing paths 10 s apart, a follower in the same lane, side by side in adjacent lanes
    apart = [
        straight_track(1, -30.0, 0.0, 0.0, np.full(60, 10.0)),
        straight_track(2, 0.0, -130.0, math.pi / 2, np.full(160, 10.0)),
    ]
    follow = [
        straight_track(3, 0.0, 0.0, 0.0, np.full(60, 10.0)),
        straight_track(4, -15.0, 0.0, 0.0, np.full(60, 10.0)),
    ]
    side = [
        straight_track(5, 0.0, 0.0, 0.0, np.full(60, 10.0)),
        straight_track(6, 0.0, 3.5, 0.0, np.full(60, 10.0)),
    ]
    for tracks in (apart, follow, side):
        truth = extract_truth(tracks)
        assert truth["conflicts"] == [] and truth["yields"] == [] and truth["collisions"] == []


def test_no_slowdown_is_no_yield():
    x = straight_track(1, -30.0, 0.0, 0.0, np.full(80, 10.0))  # at the origin at 3 s
    y = straight_track(2, 0.0, -60.0, math.pi / 2, np.full(80, 10.0))  # there at 6 s, never slows
    (c,) = find_conflicts([x, y])
    assert (c.first, c.second) == (1, 2) and c.gap_s == pytest.approx(3.0, abs=0.15)
    truth = extract_truth([x, y])
    assert truth["conflicts"][0]["resolution"] == "none" and truth["yields"] == []


def test_merge_is_a_merge():
    ang = math.radians(20.0)
    main = straight_track(1, -40.0, 0.0, 0.0, np.full(80, 10.0))
    # the ramp car reaches y = 0 at x = 0 at 4 s, then drives on along the main road
    ramp_in = straight_track(2, -40.0 * math.cos(ang), -40.0 * math.sin(ang), ang, np.full(41, 10.0))
    ramp = type(ramp_in)(
        2,
        np.arange(80) * 100,
        np.concatenate([ramp_in.x, np.arange(1, 40) * 1.0]),
        np.concatenate([ramp_in.y, np.zeros(39)]),
        np.zeros(80),
        np.full(80, 10.0),
    )
    (c,) = find_conflicts([main, ramp], TruthRules(time_gap_s=5.0))
    assert c.kind == "merge"


def test_footprint_overlap_and_truth_input_checks():
    def rect(x, y, psi, length=4.0, width=2.0):
        from nabrt.services.scenarios.truth import _corners

        return _corners(np.array([x]), np.array([y]), np.array([psi]), np.array([length]), np.array([width]))

    assert footprints_overlap(rect(0, 0, 0), rect(3.9, 0, 0))[0]
    assert not footprints_overlap(rect(0, 0, 0), rect(4.1, 0, 0))[0]
    assert not footprints_overlap(rect(0, 0, 0), rect(3.0, 2.2, math.pi / 2 * 0))[0]
    assert footprints_overlap(rect(0, 0, 0), rect(2.5, 2.5, math.pi / 4))[0]
    assert find_collisions([]) == []
    bad = straight_track(1, 0.0, 0.0, 0.0, np.full(10, 1.0))
    bad.t_ms = bad.t_ms[::-1].copy()
    with pytest.raises(ValueError, match="times must increase"):
        extract_truth([bad])
    with pytest.raises(ValueError, match="duplicate"):
        extract_truth([straight_track(1, 0, 0, 0, np.ones(5)), straight_track(1, 0, 9, 0, np.ones(5))])


# ----------------------------------------------------------------------------- the map writer


def _arc(cx, cy, r, a0, a1, n=12):
    a = np.linspace(a0, a1, n)
    return np.stack([cx + r * np.cos(a), cy + r * np.sin(a)], axis=1)


def _lanes():
    return [
        LaneGeom("A", np.array([[0.0, 0.0], [30.0, 0.0], [50.0, 0.0]]), 3.2),
        LaneGeom("B", _arc(50.0, 10.0, 10.0, -math.pi / 2, 0.0), 3.2),  # a left turn
        LaneGeom("C", np.array([[50.0, 0.0], [80.0, 0.0]]), 3.5),
        LaneGeom("D", np.array([[80.0, 0.0], [80.2, 0.0]]), 3.5),  # too short: contracted
        LaneGeom("E", np.array([[80.2, 0.0], [120.0, 0.0]]), 3.5),
    ]


@pytest.mark.parametrize("backend", ["osm", "lanelet2"])
def test_lanelet_map_connected_and_bounds_valid(tmp_path, backend):
    origin = (49.0, 9.0)
    build = build_lanelets(_lanes(), [("A", "B"), ("A", "C"), ("C", "D"), ("D", "E")])
    assert set(build.bounds) == {"A", "B", "C", "E"} and ("C", "E") in build.links
    osm = tmp_path / "m.osm"
    osm.write_text(to_osm_xml(build, origin))
    lane_map = load_map(osm, origin, backend=backend)
    ids = {
        r.find("tag[@k='sumo:lane']").attrib["v"]: int(r.attrib["id"])
        for r in ET.parse(osm).getroot().iter("relation")
    }
    assert set(lane_map.successors(ids["A"])) == {ids["B"], ids["C"]}
    assert lane_map.successors(ids["C"]) == (ids["E"],)
    assert lane_map.successors(ids["B"]) == () and lane_map.predecessors(ids["A"]) == ()
    for lane in lane_map.lanes.values():
        assert bound_problems(lane.left, lane.right, lane.centerline) == []
    # the centre line is the lane shape: points of the arc lie on it, the bounds are half a width off
    arc = _arc(50.0, 10.0, 10.0, -math.pi / 2, 0.0, 50)
    assert np.max(lane_map.distance_to_centerlines(arc[:, 0], arc[:, 1])) < 0.15  # the chords of 12 points
    b = lane_map.lanes[ids["B"]]
    assert np.allclose(np.hypot(b.left[:, 0] - 50.0, b.left[:, 1] - 10.0), 8.4, atol=0.3)
    assert np.allclose(np.hypot(b.right[:, 0] - 50.0, b.right[:, 1] - 10.0), 11.6, atol=0.3)


def test_bound_problems_and_writer_errors():
    left = np.array([[0.0, 1.0], [10.0, 1.0]])
    right = np.array([[0.0, -1.0], [10.0, -1.0]])
    assert bound_problems(left, right) == []
    assert "left bound not left" in " ".join(bound_problems(right, left))
    assert "cross" in " ".join(bound_problems(np.array([[0.0, 1.0], [10.0, -2.0]]), right))
    with pytest.raises(ValueError, match="unknown lane"):
        build_lanelets(_lanes()[:1], [("A", "Z")])
    with pytest.raises(ValueError, match="apart"):
        build_lanelets(
            [
                LaneGeom("A", np.array([[0.0, 0.0], [10.0, 0.0]]), 3.2),
                LaneGeom("B", np.array([[20.0, 0.0], [30.0, 0.0]]), 3.2),
            ],
            [("A", "B")],
        )
    with pytest.raises(ValueError, match="width"):
        build_lanelets([LaneGeom("A", np.array([[0.0, 0.0], [10.0, 0.0]]), 0.0)], [])


def test_latlon_inverts_the_projection():
    x = np.array([-250.0, 0.0, 13.37, 400.0])
    y = np.array([120.0, 0.0, -77.7, -300.0])
    lat, lon = latlon_of(x, y, (49.0, 9.0))
    bx, by = utm_project(lat, lon, (49.0, 9.0))
    assert np.max(np.abs(bx - x)) < 1e-5 and np.max(np.abs(by - y)) < 1e-5


# ----------------------------------------------------------------------------- FCD conversion

FCD = """<fcd-export>
<timestep time="0.90"><vehicle id="b" x="0.00" y="5.00" angle="0.00" speed="2.00" lane="N_0"/></timestep>
<timestep time="1.00">
 <vehicle id="b" x="0.00" y="5.20" angle="0.00" speed="2.00" lane="N_0"/>
 <vehicle id="a" x="10.00" y="0.00" angle="90.00" speed="5.00" lane="E_0"/>
</timestep>
<timestep time="1.10">
 <vehicle id="b" x="0.00" y="5.40" angle="0.00" speed="2.00" lane="N_0"/>
 <vehicle id="a" x="10.50" y="0.00" angle="90.00" speed="5.00" lane="E_0"/>
</timestep>
<timestep time="1.20"><vehicle id="a" x="11.00" y="0.00" angle="90.00" speed="5.00" lane="E_0"/></timestep>
</fcd-export>
"""


def test_fcd_to_interaction_tracks(tmp_path):
    fcd = tmp_path / "f.xml"
    fcd.write_text(FCD)
    tracks = to_trajectories(read_fcd(fcd), {"a": (4.0, 1.8), "b": (5.0, 2.0)}, warmup_s=1.0, seconds=0.2)
    # window [1.0, 1.2): both appear at 1.0 s; ties by SUMO id, so a is 1
    assert [(t.track_id, t.sumo_id) for t in tracks] == [(1, "a"), (2, "b")]
    a, b = tracks
    assert a.t_ms.tolist() == [0, 100] and a.lanes == ("E_0", "E_0")
    assert np.allclose(a.x, [8.0, 8.5]) and np.allclose(a.y, 0.0) and np.allclose(a.psi, 0.0)  # 2 m behind
    assert np.allclose(b.y, [2.7, 2.9]) and np.allclose(b.psi, math.pi / 2, atol=5e-4)  # north, 3 decimals
    path = write_tracks_csv(tmp_path / "rec" / "s" / "vehicle_tracks_000.csv", tracks)
    log = load_log(path, kinematics="file")
    assert log.frame_interval_ms == 100 and sorted(log.tracks) == [1, 2]
    assert np.allclose(log.tracks[1].v, 5.0, atol=0.01) and np.allclose(log.tracks[2].length, 5.0)
    assert (
        path.read_text().splitlines()[0]
        == "track_id,frame_id,timestamp_ms,agent_type,x,y,vx,vy,psi_rad,length,width"
    )


def test_fcd_errors(tmp_path):
    from nabrt.services.scenarios.convert import ConvertError

    bad = tmp_path / "bad.xml"
    bad.write_text("<fcd-export><timestep time='x'>")
    with pytest.raises(ConvertError, match="bad.xml"):
        read_fcd(bad)
    fcd = tmp_path / "f.xml"
    fcd.write_text(FCD)
    with pytest.raises(ConvertError, match="no size"):
        to_trajectories(read_fcd(fcd), {"a": (4.0, 1.8)}, 1.0, 0.2)


# ----------------------------------------------------------------------------- drivers, networks, CLI


def test_drivers_deterministic_and_bounded():
    net = network("intersection")
    a = draw_vehicles(net, 120.0, np.random.default_rng([5, 1]))
    b = draw_vehicles(net, 120.0, np.random.default_rng([5, 1]))
    c = draw_vehicles(net, 120.0, np.random.default_rng([6, 1]))
    assert a == b and a != c and len(a) > 30
    assert {v.driver for v in a} == set(DRIVER_CLASSES)
    for v in a:
        assert v.route in net.routes and 0.0 <= v.depart_s < 120.0
        assert all(0.0 <= v.params[k] <= 1.0 for k in ("sigma", "impatience", "jmIgnoreFoeProb"))
        base = DRIVER_CLASSES[v.driver]
        assert all(abs(v.params[k] - base[k]) <= 0.151 * base[k] + 1e-3 for k in base)
    root = ET.fromstring(routes_xml(net, a))
    assert len(root.findall("vType")) == len(a) == len(root.findall("vehicle"))
    with pytest.raises(ValueError, match="mix"):
        draw_vehicles(net, 10.0, np.random.default_rng(0), {"wild": 1.0})


def test_networks_are_plain_xml_with_routes_on_their_edges():
    assert scen_cli.KINDS == KINDS
    for kind in KINDS:
        net = network(kind)
        nodes = {n.attrib["id"] for n in ET.fromstring(nodes_xml(net)).iter("node")}
        edges = {
            e.attrib["id"]: (e.attrib["from"], e.attrib["to"])
            for e in ET.fromstring(edges_xml(net)).iter("edge")
        }
        assert {n for ft in edges.values() for n in ft} <= nodes
        for route in net.routes.values():  # consecutive edges meet at a node
            assert all(edges[a][1] == edges[b][0] for a, b in zip(route[:-1], route[1:]))
        assert set(net.demand_vph) == set(net.routes) and all(v > 0 for v in net.demand_vph.values())
    with pytest.raises(ValueError, match="unknown scenario kind"):
        network("motorway")


def test_summary_command(tmp_path, capsys):
    doc = {
        "format": 1,
        "logs": {
            "sumo_merge/vehicle_tracks_000": {
                "counts": {"tracks": 5, "conflicts": 3, "yield_resolved": 2, "collisions": 1}
            },
            "sumo_merge/vehicle_tracks_001": {"counts": {"tracks": 4, "conflicts": 1, "yield_resolved": 1}},
        },
    }
    assert summarize(doc)["total"]["conflicts"] == 4
    (tmp_path / "truth.json").write_text(json.dumps(doc))
    from nabrt.services.cli import main

    assert main(["scenarios", "summary", str(tmp_path)]) == 0
    out = capsys.readouterr().out
    assert "sumo_merge" in out and "total" in out
    assert main(["scenarios", "summary", str(tmp_path / "nowhere")]) == 2


# ----------------------------------------------------------------------------- the shipped set

SHIPPED = __import__("pathlib").Path(__file__).resolve().parents[1] / "data" / "sumo-scenarios"


def test_shipped_set_meets_its_counts_and_loads():
    from nabrt.common.maps import load_map_for_log

    doc = json.loads((SHIPPED / "truth.json").read_text())
    total = summarize(doc)["total"]
    assert total == doc["counts"]
    assert total["conflicts"] >= 200 and total["yield_resolved"] >= 150
    assert total["collisions"] >= 10 and total["collision_resolved"] >= 10
    logs = sorted(SHIPPED.glob("recorded_trackfiles/*/vehicle_tracks_*.csv"))
    assert {f"{p.parent.name}/{p.stem}" for p in logs} == set(doc["logs"])
    for path in logs:
        log = load_log(path, kinematics="file")
        lane_map = load_map_for_log(path, backend="osm")
        xs = np.concatenate([t.x[::10] for t in log.vehicles()])  # every second of every car
        ys = np.concatenate([t.y[::10] for t in log.vehicles()])
        psi = np.concatenate([t.psi[::10] for t in log.vehicles()])
        assert np.median(lane_map.distance_to_centerlines(xs, ys, psi)) < 0.5
        assert set(doc["logs"][log.name]["tracks"]) == {str(k) for k in log.tracks}


def test_shipped_truth_follows_from_the_track_files():
    doc = json.loads((SHIPPED / "truth.json").read_text())
    name = "sumo_intersection/vehicle_tracks_001"
    log = load_log(SHIPPED / "recorded_trackfiles" / f"{name}.csv", kinematics="file")
    again = extract_truth(list(log.tracks.values()))
    shipped = doc["logs"][name]
    assert [(c["tracks"], c["first"]) for c in again["conflicts"]] == [
        (c["tracks"], c["first"]) for c in shipped["conflicts"]
    ]
    assert again["counts"]["conflicts"] == shipped["counts"]["conflicts"]
