"""Synthetic scenes: the yielding human stops where it should, and logs read back as written."""

from __future__ import annotations

import math

import numpy as np
import pytest

from nabrt.common.logs import load_log
from nabrt.services.evaluation.synthetic import (
    CAR_LENGTH_M,
    CAR_WIDTH_M,
    SCENE_SPACING_M,
    YieldScene,
    straight_track,
    write_scenes,
)


@pytest.mark.parametrize(
    "v_h,dec,t_b,gap", [(10.0, 5.0, 0.3, 1.5), (6.0, 3.0, 0.8, 5.0), (12.0, 4.0, 0.0, 0.0)]
)
def test_yielding_human_stops_its_front_gap_short_of_the_ego(v_h, dec, t_b, gap):
    sc = YieldScene(human_speed_mps=v_h, decel_mps2=dec, brake_at_s=t_b, stop_gap_m=gap)
    n = int(math.ceil((t_b + v_h / dec) * 10)) + 20
    ego, human = sc.tracks(1, 2, n)
    assert human.v[-1] == 0.0 and np.all(np.diff(human.v) <= 1e-12)
    front = human.y[-1] + CAR_LENGTH_M / 2.0
    # the trapezoidal integration at 10 Hz is exact for a constant deceleration but for the step it stops in
    assert front == pytest.approx(-CAR_WIDTH_M / 2.0 - gap, abs=0.1 * v_h * 0.1)
    assert np.allclose(human.x, 0.0, atol=1e-9) and np.allclose(ego.y, 0.0, atol=1e-9)
    assert ego.x[10] - ego.x[0] == pytest.approx(sc.ego_speed_mps * 1.0)


@pytest.mark.parametrize(
    "bad",
    [
        dict(human_speed_mps=0.0),
        dict(decel_mps2=-1.0),
        dict(stop_gap_m=-0.5),
        dict(brake_at_s=float("nan")),
        dict(ego_speed_mps=-1.0),
    ],
)
def test_yielding_scene_rejects_nonsense(bad):
    with pytest.raises(ValueError):
        YieldScene(**bad)


def test_scenes_in_one_log_are_apart_and_read_back(tmp_path):
    scenes = [YieldScene().tracks(1, 2, 30), YieldScene(ego_speed_mps=2.0).tracks(3, 4, 30)]
    log_path, pairs = write_scenes(tmp_path / "s" / "vehicle_tracks_000.csv", scenes)
    assert pairs == [(1, 2), (3, 4)]
    log = load_log(log_path)
    tracks = log.tracks
    assert set(tracks) == {1, 2, 3, 4}
    assert tracks[3].x[0] - tracks[1].x[0] == pytest.approx(SCENE_SPACING_M, abs=1e-3)
    assert tracks[4].y[0] == pytest.approx(YieldScene().human_y0_m, abs=1e-3)
    with pytest.raises(ValueError, match="unique"):
        write_scenes(tmp_path / "t.csv", [scenes[0], scenes[0]])


def test_straight_track_integrates_speed():
    tr = straight_track(7, 1.0, 2.0, math.pi / 2, np.full(11, 3.0))
    assert tr.y[-1] - tr.y[0] == pytest.approx(3.0) and tr.x[-1] == pytest.approx(1.0)
