"""Log reader and pair extraction on the shipped recordings and on small synthetic files."""

from __future__ import annotations

import csv
import math
from pathlib import Path

import numpy as np
import pytest

from nabrt.common.logs import LogError, find_map, load_log, map_origin, read_meta
from nabrt.common.pairs import PairSpec, driven_path, extract_pairs

DATA = Path(__file__).resolve().parents[1] / "data"
TAF = DATA / "taf-bw" / "recorded_trackfiles"
K733 = TAF / "k733_2018-05-02" / "vehicle_tracks_000.csv"
K729 = sorted((TAF / "k729_2022-03-16").glob("vehicle_tracks_*.csv"))
SAMPLE = (
    DATA
    / "interaction-format-sample"
    / "recorded_trackfiles"
    / ".TestScenarioForScripts"
    / "vehicle_tracks_000.csv"
)
ALL_FILES = [K733, *K729, SAMPLE]

# golden pair counts on k733 with the default rule (range 30 m, min overlap 2 s); a change in the
# reader or the rule must show up here and be looked at. 50 = the 34 crossing/merging pairs and the
# 16 of the 20 ordered pairs whose boxes touch that the crossing/merge rule alone dropped (issue 19)
K733_INTERACTING = 50
K733_ALL = 922

HEADER = [
    "track_id",
    "frame_id",
    "timestamp_ms",
    "agent_type",
    "x",
    "y",
    "vx",
    "vy",
    "psi_rad",
    "length",
    "width",
]


@pytest.fixture(scope="module")
def k733():
    return load_log(K733)


def write_csv(path: Path, rows: list[list], header: list[str] = HEADER) -> Path:
    with path.open("w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(header)
        w.writerows(rows)
    return path


def straight_rows(
    tid: int,
    x0: float,
    y0: float,
    vx: float,
    vy: float,
    n: int,
    t0_ms: int = 0,
    kind: str = "Car",
    dt_ms: int = 100,
) -> list[list]:
    psi = math.atan2(vy, vx)
    return [
        [
            tid,
            i,
            t0_ms + i * dt_ms,
            kind,
            x0 + vx * i * dt_ms / 1000,
            y0 + vy * i * dt_ms / 1000,
            vx,
            vy,
            psi,
            4.5,
            1.8,
        ]
        for i in range(n)
    ]


# ---------------------------------------------------------------- shipped data


@pytest.mark.parametrize("path", ALL_FILES, ids=lambda p: f"{p.parent.name}/{p.stem}")
def test_every_shipped_file_loads(path: Path) -> None:
    log = load_log(path)
    assert log.name == f"{path.parent.name}/{path.stem}"
    assert log.tracks and log.vehicles()
    assert np.all(np.diff(log.timestamps_ms) > 0)
    n_rows = 0
    for tr in log.tracks.values():
        assert np.all(np.diff(tr.t_ms) > 0)
        for a in (tr.x, tr.y, tr.psi, tr.v, tr.length, tr.width):
            assert a.shape == tr.t_ms.shape and np.all(np.isfinite(a))
        assert np.all(tr.v >= 0) and np.all(np.abs(tr.psi) <= math.pi)
        assert tr.agent_type == tr.agent_type.lower()
        n_rows += len(tr)
    seen = 0
    for seq, (s, t, agents) in enumerate(log.frames()):
        assert s == seq and t == log.timestamps_ms[seq]
        assert len({a.track_id for a in agents}) == len(agents)
        seen += len(agents)
    assert seen == n_rows


def test_k729_columns_by_name_and_types() -> None:
    log = load_log(K729[0])
    types = {tr.agent_type for tr in log.tracks.values()}
    assert types == {"car", "pedestrian"}  # "Car", "Pedestrian" in the file
    agent = log.frame(int(log.timestamps_ms[0]))[0]
    assert agent.length_m > 0 and agent.width_m > 0


@pytest.mark.parametrize("mode", ["auto", "derive"])
def test_speeds_plausible(mode: str, k733) -> None:
    logs = [load_log(p, kinematics=mode) for p in K729] + [
        k733 if mode == "auto" else load_log(K733, kinematics=mode)
    ]
    vmax = max(float(tr.v.max()) for log in logs for tr in log.vehicles())
    assert vmax <= 30.0
    moving = np.concatenate([tr.v for log in logs for tr in log.vehicles()])
    assert np.median(moving[moving > 1.0]) > 3.0  # the cars do drive


def test_k729_derived_matches_positions() -> None:
    # derived speed integrates to the distance driven (within smoothing losses)
    log = load_log(K729[3], kinematics="derive")
    for tr in log.vehicles():
        if len(tr) < 30:
            continue
        assert tr.kinematics == "derived"
        dist = np.sum(np.hypot(np.diff(tr.x), np.diff(tr.y)))
        integ = np.sum(0.5 * (tr.v[1:] + tr.v[:-1]) * np.diff(tr.t_ms) / 1000)
        assert integ == pytest.approx(dist, rel=0.1, abs=1.0)


def test_k733_file_velocities_rejected(k733) -> None:
    # k733's vx/vy reach 40 m/s and disagree with the positions: most tracks must be derived
    assert all(tr.kinematics == "derived" for tr in k733.tracks.values())
    assert any("disagree with the positions for 129 of 132" in s for s in k733.issues)
    file_log = load_log(K733, kinematics="file")
    assert max(float(tr.v.max()) for tr in file_log.vehicles()) > 30.0
    assert any("duplicate timestamp" in s for s in k733.issues)
    assert k733.gaps_ms  # two recording gaps with no agents
    assert all(b - a > 1000 for a, b in k733.gaps_ms)


def test_meta_and_map_lookup() -> None:
    meta = read_meta(K733)
    assert meta is not None
    assert meta.origin_lat == pytest.approx(49.005306) and meta.origin_lon == pytest.approx(8.4374089)
    assert find_map(K733) == DATA / "taf-bw" / "maps" / "k733_2018-05-02.osm"
    lat, lon = map_origin(K729[5])
    assert lat == pytest.approx(49.01160993928274)
    assert map_origin(SAMPLE) == (0.0, 0.0)
    assert find_map(SAMPLE) == DATA / "interaction-format-sample" / "maps" / ".TestScenarioForScripts.osm"


def test_bad_meta_is_named(tmp_path: Path) -> None:
    d = tmp_path / "rec"
    d.mkdir()
    log = write_csv(d / "vehicle_tracks_000.csv", straight_rows(1, 0, 0, 5, 0, 5))
    (d / "meta_data.csv").write_text("id,originLat,originLon\n000,abc,8.4\n")
    with pytest.raises(LogError, match=r"meta_data.csv:2: .*originLat"):
        read_meta(log)


# ---------------------------------------------------------------- pairs on k733


def test_k733_pairs_golden_and_stable(k733) -> None:
    pairs = extract_pairs(k733)
    again = extract_pairs(load_log(K733))
    assert pairs == again
    assert len(pairs) == K733_INTERACTING
    everything = extract_pairs(k733, interacting=False)
    assert len(everything) == K733_ALL
    assert set(pairs) <= set(everything)
    assert pairs == sorted(pairs, key=lambda p: (p.t_start_ms, p.ego, p.other, p.t_end_ms))
    ordered = {(p.ego, p.other, p.t_start_ms, p.t_end_ms) for p in pairs}
    assert all((o, e, t0, t1) in ordered for e, o, t0, t1 in ordered)  # both orders


def test_pair_windows_respect_range_and_overlap(k733) -> None:
    for p in extract_pairs(k733, interacting=False)[::17]:
        a, b = k733.tracks[p.ego], k733.tracks[p.other]
        assert p.duration_s >= 2.0
        ts = np.arange(p.t_start_ms, p.t_end_ms + 1, k733.frame_interval_ms)
        ts = np.intersect1d(np.intersect1d(ts, a.t_ms), b.t_ms)
        ia, ib = np.searchsorted(a.t_ms, ts), np.searchsorted(b.t_ms, ts)
        assert np.all(np.hypot(a.x[ia] - b.x[ib], a.y[ia] - b.y[ib]) <= 30.0)


def test_named_ego_and_range(k733) -> None:
    pairs = extract_pairs(k733, interacting=False)
    ego = pairs[0].ego
    mine = extract_pairs(k733, interacting=False, ego=ego)
    assert mine and all(p.ego == ego for p in mine)
    assert set(mine) == {p for p in pairs if p.ego == ego}
    assert len(extract_pairs(k733, range_m=10.0, interacting=False)) < len(pairs)
    with pytest.raises(LogError):
        extract_pairs(k733, ego=999_999)


def test_no_pedestrian_pairs() -> None:
    for path in K729[:6]:
        log = load_log(path)
        for p in extract_pairs(log, interacting=False):
            assert log.tracks[p.ego].is_vehicle and log.tracks[p.other].is_vehicle


# ---------------------------------------------------------------- synthetic scenes


def test_interacting_rule_on_synthetic_scenes(tmp_path: Path) -> None:
    # 1 drives east on y = 0; 2 drives north across it, reaching the crossing 0.5 s after 1
    cross = straight_rows(1, -30, 0, 10, 0, 60) + straight_rows(2, 3.5, -25, 0, 10, 60, kind="car")
    # 3 follows 1 on the same line 20 m behind; 4 drives beside 1 in the next lane (3.5 m left)
    follow = (
        straight_rows(1, -30, 0, 10, 0, 60)
        + straight_rows(3, -50, 0, 10, 0, 60)
        + straight_rows(4, -30, 3.5, 10, 0, 60)
    )
    # 5 merges from the next lane into 1's lane 20 m ahead of it (1 passes there 2 s later)
    merge = straight_rows(1, -60, 0, 10, 0, 90)
    merge += [
        [5, i, i * 100, "Car", -40 + i, 3.5 * max(0.0, 1 - i / 25) if i < 25 else 0.0, 10, 0, 0, 4.5, 1.8]
        for i in range(60)
    ]
    # 6 crosses the same road 20 s later (never near 1 in time) -> no pair at all
    late = straight_rows(1, -30, 0, 10, 0, 60) + straight_rows(6, 0, -25, 0, 10, 60, t0_ms=20_000)

    # 7 follows 1, whose track starts with a 0.3 s hook 3 m to the side (a tracking artefact)
    hook = straight_rows(1, -30, 0, 10, 0, 60) + straight_rows(7, -50, 0, 10, 0, 60)
    for r in hook[0:3]:
        r[5] = 3.0

    def pairs(rows, name, **kw):
        return extract_pairs(load_log(write_csv(tmp_path / f"{name}.csv", rows)), **kw)

    got = pairs(cross, "cross")
    assert {(p.ego, p.other) for p in got} == {(1, 2), (2, 1)}
    assert pairs(follow, "follow") == []
    assert {(p.ego, p.other) for p in pairs(follow, "follow2", interacting=False)} == {
        (1, 3),
        (3, 1),
        (1, 4),
        (4, 1),
        (3, 4),
        (4, 3),
    }
    assert {(p.ego, p.other) for p in pairs(merge, "merge")} == {(1, 5), (5, 1)}
    assert pairs(late, "late", interacting=False) == []
    assert pairs(hook, "hook") == []
    assert len(pairs(hook, "hook2", join_s=0.1)) == 2  # without the hold time it would count
    only = pairs(cross, "cross2", ego=2)
    assert only == [PairSpec(2, 1, only[0].t_start_ms, only[0].t_end_ms)]


def test_column_order_and_case(tmp_path: Path) -> None:
    rows = straight_rows(7, 0, 0, 3, 4, 20, kind="CAR")
    a = load_log(write_csv(tmp_path / "a.csv", rows))
    perm = [9, 5, 0, 10, 3, 2, 4, 1, 8, 6, 7]
    hdr = [HEADER[i] for i in perm] + ["time"]
    b = load_log(write_csv(tmp_path / "b.csv", [[r[i] for i in perm] + ["x"] for r in rows], hdr))
    ta, tb = a.tracks[7], b.tracks[7]
    assert ta.agent_type == tb.agent_type == "car"
    for f in ("t_ms", "x", "y", "psi", "v", "length", "width"):
        np.testing.assert_array_equal(getattr(ta, f), getattr(tb, f))
    assert ta.kinematics == "file"
    np.testing.assert_allclose(ta.v, 5.0)


def test_one_inconsistent_track_derives_the_whole_log(tmp_path: Path) -> None:
    good = straight_rows(1, 0, 0, 8, 0, 40)
    bad = straight_rows(2, 0, 10, 8, 0, 40)
    for r in bad:
        r[6] = 3.0  # vx says 3 m/s, the positions say 8 m/s
    log = load_log(write_csv(tmp_path / "mixed.csv", good + bad))
    assert {t.kinematics for t in log.tracks.values()} == {"derived"}
    np.testing.assert_allclose(log.tracks[2].v, 8.0, atol=1e-6)
    assert any("1 of 2 vehicle tracks (e.g. track 2)" in s for s in log.issues)
    assert {t.kinematics for t in load_log(tmp_path / "mixed.csv", kinematics="file").tracks.values()} == {
        "file"
    }
    assert load_log(write_csv(tmp_path / "good.csv", good)).tracks[1].kinematics == "file"


def test_derived_kinematics_without_velocity_columns(tmp_path: Path) -> None:
    # a car on a circle of radius 20 m at 8 m/s, then standing still with 2 cm jitter
    rng = np.random.default_rng(3)
    w = 8.0 / 20.0
    t = np.arange(0, 100) * 0.1
    rows = [
        [1, i, int(round(ti * 1000)), "car", 20 * math.cos(w * ti), 20 * math.sin(w * ti)]
        for i, ti in enumerate(t)
    ]
    xe, ye = rows[-1][4], rows[-1][5]
    rows += [
        [1, 100 + i, 10_000 + 100 * i, "car", xe + rng.normal(0, 0.02), ye + rng.normal(0, 0.02)]
        for i in range(30)
    ]
    log = load_log(write_csv(tmp_path / "c.csv", rows, HEADER[:6]))
    tr = log.tracks[1]
    assert tr.kinematics == "derived"
    inner = slice(10, 90)
    np.testing.assert_allclose(tr.v[inner], 8.0, rtol=0.02)
    tangent_all = np.arctan2(np.cos(w * t), -np.sin(w * t))
    tangent = tangent_all[inner]
    err = (tr.psi[inner] - tangent + np.pi) % (2 * np.pi) - np.pi
    assert np.max(np.abs(err)) < 0.02
    still = slice(110, 130)
    assert np.all(tr.v[still] < 0.5)
    # standing still keeps the last heading while moving, not the direction of the jitter
    assert np.ptp(tr.psi[still]) == 0.0
    assert abs((tr.psi[still][0] - tangent_all[-1] + np.pi) % (2 * np.pi) - np.pi) < 0.1
    assert tr.length[0] == 4.5  # default size when the file has none


def test_gaps_split_and_duplicates_merged(tmp_path: Path) -> None:
    rows = straight_rows(1, 0, 0, 10, 0, 20) + straight_rows(1, 100, 0, 10, 0, 20, t0_ms=5000)
    rows.append([1, 99, 500, "car", 5.2, 0.0, 10, 0, 0, 4.5, 1.8])  # duplicate of t = 500 ms
    rows += straight_rows(2, 0, 3, 10, 0, 20) + straight_rows(2, 100, 3, 10, 0, 20, t0_ms=5000)
    log = load_log(write_csv(tmp_path / "g.csv", rows[::-1]))  # reversed: sorting is ours
    tr = log.tracks[1]
    assert tr.segments == ((0, 20), (20, 40))
    assert tr.x[5] == pytest.approx(5.1)
    assert any("gap" in s for s in log.issues) and any("duplicate" in s for s in log.issues)
    assert log.gaps_ms == ((1900, 5000),)
    # derived speed never differences across the gap (a jump of 51 m in 3.1 s)
    d = load_log(tmp_path / "g.csv", kinematics="derive").tracks[1]
    assert np.max(d.v) < 12.0
    # pair windows do not span the gap
    spans = [
        (p.t_start_ms, p.t_end_ms)
        for p in extract_pairs(log, interacting=False, min_overlap_s=1.0)
        if p.ego == 1
    ]
    assert spans == [(0, 1900), (5000, 6900)]


BAD_CASES = [
    ("bad number", 3, lambda r: r.__setitem__(4, "1.2.3"), r"column 'x': not a number"),
    ("nan", 4, lambda r: r.__setitem__(5, "nan"), r"column 'y': not finite"),
    ("inf", 2, lambda r: r.__setitem__(6, "inf"), r"column 'vx': not finite"),
    ("float id", 3, lambda r: r.__setitem__(0, "1.5"), r"column 'track_id': not an integer"),
    ("negative id", 2, lambda r: r.__setitem__(0, "-3"), r"'track_id' must be >= 0"),
    ("empty type", 5, lambda r: r.__setitem__(3, " "), r"'agent_type'"),
    ("short row", 4, lambda r: r.pop(), r"10 fields, header has 11"),
    ("empty time", 3, lambda r: r.__setitem__(2, ""), r"column 'timestamp_ms'"),
    ("zero width", 6, lambda r: r.__setitem__(10, "0"), r"column 'width' must be > 0"),
]


@pytest.mark.parametrize("label,line,mutate,pattern", BAD_CASES, ids=[c[0] for c in BAD_CASES])
def test_malformed_rows_name_file_and_line(tmp_path: Path, label, line, mutate, pattern) -> None:
    rows = [[str(v) for v in r] for r in straight_rows(1, 0, 0, 5, 0, 6)]
    mutate(rows[line - 2])  # line 1 is the header
    path = write_csv(tmp_path / "bad.csv", rows)
    with pytest.raises(LogError, match=rf"bad\.csv:{line}: .*{pattern}"):
        load_log(path)


def test_missing_column_empty_and_absent_files(tmp_path: Path) -> None:
    path = write_csv(
        tmp_path / "nox.csv",
        [r[:4] + r[5:] for r in straight_rows(1, 0, 0, 5, 0, 3)],
        HEADER[:4] + HEADER[5:],
    )
    with pytest.raises(LogError, match=r"nox\.csv:1: missing required column\(s\) \['x'\]"):
        load_log(path)
    (tmp_path / "empty.csv").write_text("")
    with pytest.raises(LogError, match="empty file"):
        load_log(tmp_path / "empty.csv")
    (tmp_path / "hdr.csv").write_text(",".join(HEADER) + "\n")
    with pytest.raises(LogError, match="no data rows"):
        load_log(tmp_path / "hdr.csv")
    with pytest.raises(LogError, match="cannot open"):
        load_log(tmp_path / "absent.csv")
    (tmp_path / "bin.csv").write_bytes(b"\xff\xfe\x00garbage")
    with pytest.raises(LogError):
        load_log(tmp_path / "bin.csv")
    with pytest.raises(LogError, match="several agent types"):
        load_log(
            write_csv(
                tmp_path / "types.csv",
                straight_rows(1, 0, 0, 1, 0, 2)
                + straight_rows(1, 0, 0, 1, 0, 2, t0_ms=1000, kind="pedestrian"),
            )
        )


def test_frame_lookup(k733) -> None:
    t = int(k733.timestamps_ms[100])
    agents = k733.frame(t)
    assert agents and all(
        k733.tracks[a.track_id].t_ms[np.searchsorted(k733.tracks[a.track_id].t_ms, t)] == t for a in agents
    )
    with pytest.raises(LogError, match="no frame"):
        k733.frame(t + 1)


def test_driven_path_thins_jitter(k733) -> None:
    tr = k733.vehicles()[0]
    pts = driven_path(tr)
    assert pts.shape[0] >= 1
    assert np.all(np.hypot(*np.diff(pts, axis=0).T) >= 1.0 - 1e-9)
