"""Map/log mismatch warnings (issue 16): a map whose lanes are far from the log's tracks, and a log
whose origin defaulted to (0, 0), are warnings with the numbers (``nabrt eval``, ``nabrt replay --map``)."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys

from nabrt.common.maps import MAP_MISMATCH_M, map_warnings

from services_helpers import LOG_007, REPO, free_endpoint

MAP_729 = REPO / "data/taf-bw/maps/k729_2022-03-16.osm"
MAP_733 = REPO / "data/taf-bw/maps/k733_2018-05-02.osm"
ENV = {k: v for k, v in os.environ.items() if k != "NABRT_CONFIG"}


def test_the_logs_own_map_gives_no_warning():
    assert map_warnings(LOG_007, MAP_729) == []


def test_another_intersections_map_is_a_warning_with_the_distance():
    (w,) = map_warnings(LOG_007, MAP_733)
    assert "does not match" in w and "median distance" in w
    median = float(w.split("centreline is ")[1].split(" m")[0])
    assert median > 100 * MAP_MISMATCH_M  # k733 is another junction, hundreds of metres away


def test_a_log_without_meta_data_warns_of_the_default_origin(tmp_path):
    copied = tmp_path / "vehicle_tracks_007.csv"
    shutil.copy(LOG_007, copied)
    warnings = map_warnings(copied, MAP_729)
    assert any("no meta_data.csv" in w and "(0, 0)" in w for w in warnings), warnings
    assert any("does not match" in w for w in warnings)  # the map, projected around (0, 0), is far away


def test_replay_and_eval_print_the_warnings(tmp_path):
    out = subprocess.run(
        [
            sys.executable,
            "-m",
            "nabrt",
            "replay",
            str(LOG_007),
            "--map",
            str(MAP_733),
            "--run",
            "m1",
            "--connect",
            free_endpoint(),
        ],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=120,
        env=ENV,
    )
    assert out.returncode == 1  # no router there; the warning comes first
    assert "nabrt replay: warning: map" in out.stderr and "does not match" in out.stderr, out.stderr
    out = subprocess.run(
        [
            sys.executable,
            "-m",
            "nabrt",
            "eval",
            "--tracks",
            str(LOG_007),
            "--map",
            str(MAP_733),
            "--out",
            str(tmp_path / "ev"),
            "--no-build",
            "--cfg",
            f"cache.dir={tmp_path / 'none'}",
        ],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=120,
        env=ENV,
    )
    assert out.returncode == 1, out.stderr  # --no-build: the cache is not there
    assert "nabrt eval: warning: map" in out.stderr and "does not match" in out.stderr, out.stderr
