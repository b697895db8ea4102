"""Lanelet2 maps through both backends, and the recorded cars against them."""

from __future__ import annotations

import math
import sys
from pathlib import Path

import numpy as np
import pytest

from nabrt.common import maps
from nabrt.common.logs import load_log, map_origin
from nabrt.common.maps import MapError, lanelet2_available, load_map, load_map_for_log, utm_project

DATA = Path(__file__).resolve().parents[1] / "data"
TAF = DATA / "taf-bw"
K733_LOG = TAF / "recorded_trackfiles" / "k733_2018-05-02" / "vehicle_tracks_000.csv"
K729_LOG = TAF / "recorded_trackfiles" / "k729_2022-03-16" / "vehicle_tracks_004.csv"
SAMPLE_DIR = DATA / "interaction-format-sample"
SAMPLE_MAP = SAMPLE_DIR / "maps" / ".TestScenarioForScripts.osm"
SAMPLE_LOG = SAMPLE_DIR / "recorded_trackfiles" / ".TestScenarioForScripts" / "vehicle_tracks_000.csv"

BACKENDS = [
    "osm",
    pytest.param(
        "lanelet2", marks=pytest.mark.skipif(not lanelet2_available(), reason="lanelet2 does not import here")
    ),
]
# vehicle lanelets per map (k729 also has 37 crosswalk, walkway and bike lanelets)
LANES = {"k733_2018-05-02": 38, "k729_2022-03-16": 32}


@pytest.fixture(scope="module")
def k733_log():
    return load_log(K733_LOG)


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("log_path", [K733_LOG, K729_LOG], ids=["k733", "k729"])
def test_maps_load_and_cars_lie_on_lanes(backend: str, log_path: Path) -> None:
    lane_map = load_map_for_log(log_path, backend=backend)
    assert lane_map is not None and lane_map.backend == backend
    assert len(lane_map.lanes) == LANES[log_path.parent.name]
    assert len(lane_map.centerlines) == len(lane_map.lane_ids)
    for c in lane_map.centerlines:
        assert c.ndim == 2 and c.shape[1] == 2 and c.shape[0] >= 2 and np.all(np.isfinite(c))
    log = load_log(log_path)
    xs = np.concatenate([t.x for t in log.vehicles()])
    ys = np.concatenate([t.y for t in log.vehicles()])
    dist = lane_map.distance_to_centerlines(xs, ys)
    # measured 0.85 m (k733) and 0.80 m (k729 004) with both backends
    assert np.median(dist) < 1.2
    assert np.percentile(dist, 90) < 2.5


@pytest.mark.parametrize("backend", BACKENDS)
def test_k733_median_distance_under_2m_and_origin_matters(backend: str, k733_log) -> None:
    moving = [(t.v > 3.0) for t in k733_log.vehicles()]
    xs = np.concatenate([t.x[m] for t, m in zip(k733_log.vehicles(), moving)])
    ys = np.concatenate([t.y[m] for t, m in zip(k733_log.vehicles(), moving)])
    ps = np.concatenate([t.psi[m] for t, m in zip(k733_log.vehicles(), moving)])
    lat, lon = map_origin(K733_LOG)
    good = load_map(TAF / "maps" / "k733_2018-05-02.osm", (lat, lon), backend=backend)
    # moving cars lie on a lane that runs their way (measured: median 0.66 m, 90th pct 1.49 m)
    d_good = good.distance_to_centerlines(xs, ys, ps)
    assert np.median(d_good) < 1.0 and np.percentile(d_good, 90) < 2.0
    # a map misplaced by 11 m (1e-4 deg of latitude) does not fit (measured: median 4.2 m); with
    # the heading condition off, the dense intersection hides much of it (any lane is near)
    off = load_map(TAF / "maps" / "k733_2018-05-02.osm", (lat + 1e-4, lon), backend=backend)
    assert np.median(off.distance_to_centerlines(xs, ys, ps)) > np.median(d_good) + 2.0


@pytest.mark.skipif(not lanelet2_available(), reason="lanelet2 does not import here")
@pytest.mark.parametrize(
    "osm,log_path",
    [
        (TAF / "maps" / "k733_2018-05-02.osm", K733_LOG),
        (TAF / "maps" / "k729_2022-03-16.osm", K729_LOG),
        (SAMPLE_MAP, SAMPLE_LOG),
    ],
    ids=["k733", "k729", "sample"],
)
def test_backends_agree(osm: Path, log_path: Path) -> None:
    origin = map_origin(log_path)
    a = load_map(osm, origin, backend="lanelet2")
    b = load_map(osm, origin, backend="osm")
    assert set(a.lanes) == set(b.lanes)
    for k in a.lanes:
        la, lb = a.lanes[k], b.lanes[k]
        # the projection and the orientation of the bounds are the same (to far below 1 mm)
        np.testing.assert_allclose(lb.left, la.left, atol=1e-6)
        np.testing.assert_allclose(lb.right, la.right, atol=1e-6)
        assert lb.successors == la.successors and lb.predecessors == la.predecessors
        # centerlines are computed differently, but lie on each other
        assert np.max(a.distance_to_centerlines(*lb.centerline.T)) < 0.6
    all_b = np.concatenate([a.distance_to_centerlines(*b.lanes[k].centerline.T) for k in b.lanes])
    assert np.median(all_b) < 0.05


@pytest.mark.skipif(not lanelet2_available(), reason="lanelet2 does not import here")
def test_utm_matches_lanelet2_projector() -> None:
    import lanelet2.io
    from lanelet2.projection import UtmProjector

    rng = np.random.default_rng(0)
    origin = map_origin(K733_LOG)
    proj = UtmProjector(lanelet2.io.Origin(*origin))
    lat = origin[0] + rng.uniform(-0.05, 0.05, 50)
    lon = origin[1] + rng.uniform(-0.05, 0.05, 50)
    x, y = utm_project(lat, lon, origin)
    for i in range(50):
        p = proj.forward(lanelet2.core.GPSPoint(lat[i], lon[i], 0.0))
        assert abs(p.x - x[i]) < 1e-3 and abs(p.y - y[i]) < 1e-3


def test_utm_basic_properties() -> None:
    origin = (49.0, 8.4)
    x, y = utm_project(np.array([49.0, 49.001, 49.0]), np.array([8.4, 8.4, 8.401]), origin)
    assert x[0] == pytest.approx(0.0, abs=1e-9) and y[0] == pytest.approx(0.0, abs=1e-9)
    # 0.001 deg of latitude is ~111.2 m north; 0.001 deg of longitude at 49 N ~73.1 m east
    assert y[1] == pytest.approx(111.2, abs=0.3) and abs(x[1]) < 1.0
    assert x[2] == pytest.approx(111.32 * math.cos(math.radians(49.0)), rel=0.01)


@pytest.mark.parametrize("backend", BACKENDS)
def test_lanes_near_successors_and_chains(backend: str, k733_log) -> None:
    lane_map = load_map_for_log(K733_LOG, backend=backend)
    # a car in motion in the middle of the log
    tr = max(k733_log.vehicles(), key=lambda t: float(np.sum(t.v)))
    i = int(np.argmax(tr.v > 5.0)) + 10
    x, y, psi = float(tr.x[i]), float(tr.y[i]), float(tr.psi[i])
    near = lane_map.lanes_near(x, y, psi, radius=3.0)
    assert near and near[0].distance_m <= 3.0 and abs(near[0].heading_diff_rad) < 0.5
    assert [m.distance_m for m in near] == sorted(m.distance_m for m in near)
    assert all(abs(m.heading_diff_rad) <= math.pi / 3 for m in near)
    # facing the other way, the car's own lane is left out
    backwards = lane_map.lanes_near(x, y, psi + math.pi, radius=3.0)
    assert near[0].lane_id not in {m.lane_id for m in backwards}
    assert {m.lane_id for m in lane_map.lanes_near(x, y, None, radius=3.0)} >= {m.lane_id for m in near}
    # successor graph is consistent and chains follow it
    for lid, lane in lane_map.lanes.items():
        for n in lane.successors:
            assert lid in lane_map.predecessors(n)
            # a successor starts where its predecessor ends
            assert np.hypot(*(lane_map.lanes[n].centerline[0] - lane.centerline[-1])) < 1.0
    assert sum(len(lane.successors) for lane in lane_map.lanes.values()) > 10
    chains = lane_map.lane_sequences(near[0].lane_id, 60.0)
    assert chains and all(c[0] == near[0].lane_id for c in chains)
    for c in chains:
        assert all(b in lane_map.successors(a) for a, b in zip(c, c[1:]))
        line = lane_map.centerline_of(c)
        assert line.shape[1] == 2 and np.all(np.hypot(*np.diff(line, axis=0).T) > 0)
    with pytest.raises(MapError):
        lane_map.successors(123456789)
    with pytest.raises(MapError):
        lane_map.lanes_near(float("nan"), 0.0)


@pytest.mark.parametrize("backend", BACKENDS)
def test_non_vehicle_lanelets_kept_on_request(backend: str) -> None:
    full = load_map(
        TAF / "maps" / "k729_2022-03-16.osm", map_origin(K729_LOG), backend=backend, vehicle_only=False
    )
    assert len(full.lanes) == 69
    assert {"crosswalk", "walkway", "bikelane"} <= {lane.subtype for lane in full.lanes.values()}


@pytest.mark.parametrize("backend", BACKENDS)
def test_interaction_sample_map_origin_zero(backend: str) -> None:
    assert load_map_for_log(SAMPLE_LOG, backend=backend) is not None
    lane_map = load_map(SAMPLE_MAP, backend=backend)  # INTERACTION maps: origin (0, 0)
    assert sorted(lane_map.lanes) == [20, 21]
    log = load_log(SAMPLE_LOG)
    tr = log.tracks[1]  # drives east along y = 2.5, in lanelet 20 (between y ~1 m and ~4 m)
    d = lane_map.distance_to_centerlines(tr.x, tr.y)
    assert np.max(d) < 0.05
    assert lane_map.lanes_near(float(tr.x[5]), 2.5, 0.0, radius=1.0)[0].lane_id == 20


def test_auto_falls_back_without_lanelet2(monkeypatch) -> None:
    # make "import lanelet2" fail, as on a machine where the wheel is missing or broken
    for name in [m for m in sys.modules if m == "lanelet2" or m.startswith("lanelet2.")]:
        monkeypatch.delitem(sys.modules, name)
    monkeypatch.setitem(sys.modules, "lanelet2", None)
    assert not lanelet2_available()
    lane_map = load_map(TAF / "maps" / "k733_2018-05-02.osm", map_origin(K733_LOG))
    assert lane_map.backend == "osm" and len(lane_map.lanes) == 38


def test_bad_maps(tmp_path: Path) -> None:
    with pytest.raises(MapError, match="no such map"):
        load_map(tmp_path / "absent.osm")
    (tmp_path / "junk.osm").write_text("this is not xml <")
    with pytest.raises(MapError, match="not valid XML"):
        load_map(tmp_path / "junk.osm", backend="osm")
    (tmp_path / "other.osm").write_text("<gpx></gpx>")
    with pytest.raises(MapError, match="expected <osm>"):
        load_map(tmp_path / "other.osm", backend="osm")
    (tmp_path / "nolanes.osm").write_text("<osm><node id='1' lat='0' lon='0'/></osm>")
    with pytest.raises(MapError, match="no lanelets"):
        load_map(tmp_path / "nolanes.osm", backend="osm")
    (tmp_path / "nobound.osm").write_text(
        "<osm><node id='1' lat='0' lon='0'/><node id='2' lat='0' lon='0.001'/>"
        "<way id='10'><nd ref='1'/><nd ref='2'/></way>"
        "<relation id='20'><member type='way' ref='10' role='left'/><tag k='type' v='lanelet'/></relation></osm>"
    )
    with pytest.raises(MapError, match="lanelet 20 lacks"):
        load_map(tmp_path / "nobound.osm", backend="osm")
    (tmp_path / "badnode.osm").write_text("<osm><node id='1' lat='x' lon='0'/></osm>")
    with pytest.raises(MapError, match="node 1"):
        load_map(tmp_path / "badnode.osm", backend="osm")
    with pytest.raises(MapError, match="origin"):
        load_map(SAMPLE_MAP, (95.0, 0.0))
    with pytest.raises(ValueError):
        load_map(SAMPLE_MAP, backend="shapefile")
    assert maps.load_map_for_log(tmp_path / "rec" / "vehicle_tracks_000.csv") is None
