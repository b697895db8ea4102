"""The fitted negotiation policy: the desired-speed and conflict features, the weights card's
compatibility, the free-road optimum inside the bound, and whether the role belief names the
yielding car on the SUMO scenarios' ground truth."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from nabrt.common.config import load_config
from nabrt.services.negotiation.game import Polyline, speed_profiles_tm
from nabrt.services.negotiation.logic import HumanInput, NegotiationModel, RobotPlan
from nabrt.services.negotiation.rewards import (
    FEATURES,
    SHIPPED_WEIGHTS,
    RewardWeights,
    arrival_times,
    box_features,
    conflict_features,
    conflict_point,
    human_first_at_constant_speed,
    own_features_tm,
    pair_conflict_features,
    path_headings,
)

REPO = Path(__file__).resolve().parents[1]
SUMO = REPO / "data" / "sumo-scenarios"


def _line(x0: float, y0: float, x1: float, y1: float) -> Polyline:
    return Polyline.from_xy(np.array([[x0, y0], [x1, y1]], float))


def test_speed_features_are_exact() -> None:
    v, s, a = speed_profiles_tm(np.array([10.0, 10.0]), np.array([[0.0, 1.0]] * 21), 0.1, 30.0)
    f = own_features_tm(v, s, a, 2.0, 0.1)
    assert f.shape == (2, 5)
    assert f[0, 3] == pytest.approx(100.0) and f[0, 4] == pytest.approx(0.0)  # constant speed
    vn = 10.0 + 0.1 * np.arange(1, 21)
    assert f[1, 3] == pytest.approx(np.mean(vn**2)) and f[1, 4] == pytest.approx(np.mean((vn - 10.0) ** 2))


def test_conflict_point_crossing_merge_following_parallel() -> None:
    # crossing at (20, 0): the human along +x from 0, the other along +y from -15
    cp = conflict_point(_line(0, 0, 100, 0), 0.0, 60.0, _line(20, -15, 20, 85), 0.0, 60.0, 1.5)
    assert (
        cp is not None and cp[0] == pytest.approx(18.5, abs=0.51) and cp[1] == pytest.approx(15.0, abs=0.51)
    )
    # already past the crossing: the paths ahead do not meet
    assert conflict_point(_line(0, 0, 100, 0), 30.0, 60.0, _line(20, -15, 20, 85), 0.0, 60.0, 1.5) is None
    # parallel lanes 3.5 m apart never meet
    assert conflict_point(_line(0, 0, 100, 0), 0.0, 60.0, _line(0, 3.5, 100, 3.5), 0.0, 60.0, 1.5) is None
    # following on one lane: the point is where the car ahead is now (its arc length 0)
    cp = conflict_point(_line(0, 0, 100, 0), 0.0, 60.0, _line(12, 0, 100, 0), 0.0, 60.0, 1.5)
    assert cp is not None and cp[0] == pytest.approx(10.5, abs=0.51) and cp[1] == pytest.approx(0.0)
    # out of reach: no conflict
    assert conflict_point(_line(0, 0, 100, 0), 0.0, 5.0, _line(20, -15, 20, 85), 0.0, 5.0, 1.5) is None


def test_arrival_times_and_right_of_way() -> None:
    n = np.arange(21)
    s = np.stack([10.0 * 0.1 * n, 5.0 * 0.1 * n, np.zeros(21)], axis=1)  # 10 m/s, 5 m/s, standing
    v = np.stack([np.full(21, 10.0), np.full(21, 5.0), np.zeros(21)], axis=1)
    t = arrival_times(s, v, 15.0, 0.1)
    assert t[0] == pytest.approx(1.5) and t[1] == pytest.approx(3.0) and t[2] >= 1e3
    assert arrival_times(s, v, 0.0, 0.1)[2] == 0.0
    assert human_first_at_constant_speed(10.0, 10.0, 10.0, 5.0)
    assert not human_first_at_constant_speed(10.0, 0.0, 30.0, 5.0)  # standing: the other is first
    # the other car is first at constant speeds: a human that passes first within T takes the way
    f = conflict_features(np.array([1.0, 3.0]), np.array([1.5]), 20.0, 5.0, 10.0, 10.0, 2.0, 2.0)
    np.testing.assert_allclose(f[:, 0, 0], [0.75, 0.25])
    assert f[0, 0, 1] == 1.0 and f[1, 0, 1] == 0.0 and not f[..., 2].any()
    # the human is first: passing second gives the way
    f = conflict_features(np.array([1.0, 3.0]), np.array([1.5]), 10.0, 10.0, 20.0, 5.0, 2.0, 2.0)
    assert f[1, 0, 2] == 1.0 and f[0, 0, 2] == 0.0 and not f[..., 1].any()


def test_pair_conflict_features_in_the_game_shape() -> None:
    w = RewardWeights.defaults()
    acc = np.array([[-3.0] * 21, [0.0] * 21, [2.0] * 21]).T  # (N+1, K)
    v_h, s_h, _ = speed_profiles_tm(np.full(3, 10.0), acc, 0.1, 30.0)
    v_r, s_r, _ = speed_profiles_tm(np.full(1, 10.0), np.zeros((21, 1)), 0.1, 30.0)
    f = pair_conflict_features(_line(0, 0, 100, 0), s_h, v_h, _line(15, -15, 15, 85), s_r, v_r, 2.0, 0.1, w)
    assert f is not None and f.shape == (3, 1, 3)
    assert f[0, 0, 0] < f[1, 0, 0]  # braking widens the gap in time at the crossing


def test_old_card_loads_with_new_terms_at_zero() -> None:
    old = {
        "format": "nabrt-negotiation-weights/1",
        "features": ["progress", "accel", "jerk", "proximity", "collision"],
        "human": {"progress": 1.0, "accel": -1.0, "jerk": -0.1, "proximity": -5.0, "collision": -9.0},
        "robot": {"progress": 1.0, "accel": -1.0, "jerk": -0.1, "proximity": -5.0, "collision": -9.0},
        "beta": 2.0,
    }
    w = RewardWeights.from_dict(old)
    assert not w.uses_conflict
    assert dict(zip(FEATURES, w.human)) == {
        "progress": 1.0, "accel": -1.0, "jerk": -0.1, "speed_sq": 0.0, "speed_change": 0.0,
        "proximity": -5.0, "collision": -9.0, "conflict": 0.0, "takes_way": 0.0, "gives_way": 0.0,
        "box_proximity": 0.0, "contact": 0.0,
    }  # fmt: skip
    assert not w.uses_box
    with pytest.raises(ValueError):
        RewardWeights.from_dict({**old, "features": ["progress", "unknown"]})
    back = RewardWeights.from_dict(w.to_dict())
    np.testing.assert_array_equal(back.human, w.human)


def test_box_gap_sees_rear_ends_and_not_neighbours() -> None:
    """Centre distance <= 3 m calls cars side by side in adjacent lanes a collision and misses a
    rear-end at 4 m; the box gap (4.5 x 1.8 m cars) does neither, and a perpendicular car is exact."""
    w = RewardWeights.defaults()
    east = np.full((1, 1), 1.0 + 0j)
    north = np.full((1, 1), 1j)

    def contact(dx: float, dy: float, u_r: np.ndarray) -> tuple[float, float]:
        bp, ct = box_features(np.zeros((1, 1), complex), east, np.full((1, 1), dx + 1j * dy), u_r, w)
        return float(bp[0, 0]), float(ct[0, 0])

    assert contact(0.0, 2.9, east)[1] == 0.0  # side by side, 2.9 m between the centres
    assert contact(4.2, 0.0, east)[1] == 1.0  # rear-end: boxes overlap at 4.2 m (< 4.5)
    assert contact(4.6, 0.0, east) == (pytest.approx(1.0 - 0.1 / 2.0), 0.0)  # 0.1 m gap
    # perpendicular: the other's length lies across: touching when |dy| <= 0.9 + 2.25
    assert contact(0.0, 3.1, north)[1] == 1.0 and contact(0.0, 3.2, north)[1] == 0.0
    far = box_features(np.zeros((3, 2), complex), np.ones((3, 2), complex), np.full((3, 1), 50.0 + 0j),
                       np.ones((3, 1), complex), w)  # fmt: skip
    assert not far[0].any() and not far[1].any()
    p = Polyline.from_xy(np.array([[0, 0], [10, 0], [10, 10]], float))
    np.testing.assert_allclose(path_headings(p, np.array([2.0, 15.0, 30.0])), [1.0, 1j, 1j], atol=1e-9)


def _free_road(model: NegotiationModel, v0: float) -> np.ndarray:
    xs = np.linspace(0.0, 80.0, 81)
    human = HumanInput(
        np.stack([xs, np.zeros_like(xs)], 1), np.full(81, v0), (-5.0, 3.0), (-0.1, 0.1), v0_mps=v0
    )
    tau = np.arange(model.n_steps + 1) * model.dt_s
    plan = RobotPlan(
        tau, np.stack([np.full(tau.size, -300.0), np.full(tau.size, 200.0)], 1), np.zeros(tau.size)
    )
    g = model.game(human, plan)
    return g.controllers.profiles()[int(np.argmax(g.p_follower))]


def test_shipped_policy_free_road_optimum_is_not_the_limit() -> None:
    """Alone on the road the most likely controller holds a moderate acceleration (a desired speed),
    not the +3 m/s^2 limit the progress-only reward chose at every speed."""
    model = NegotiationModel(load_config())
    assert model.weights.source == str(SHIPPED_WEIGHTS)
    means = {v: float(_free_road(model, v).mean()) for v in (3.0, 10.0, 16.0)}
    print("free-road most likely mean acceleration by speed", means)
    assert all(-3.0 < m < 2.0 for m in means.values()), means
    assert means[3.0] > means[16.0]  # speeds up when slow, slows down when fast


def test_shipped_card_records_held_out_likelihood_by_recording() -> None:
    card = json.loads(SHIPPED_WEIGHTS.read_text())
    held = card["log_likelihood"]["held_out"]
    assert held["folds"] == "leave one recording out"
    recs = set(held["per_recording"])
    assert any(r.startswith("sumo_") for r in recs) and any(r.startswith("k733") for r in recs)
    assert len(recs) == len(card["data"]["demos_per_recording"])
    pooled = held["pooled"]
    assert pooled["learned"]["per_demo"] > pooled["uniform"]["per_demo"]
    assert pooled["learned"]["per_demo"] > pooled["current"]["per_demo"]
    assert held["n_demos"] == card["data"]["n_demos"] >= 1000


def _merge_roles() -> dict:
    import importlib.util

    spec = importlib.util.spec_from_file_location(
        "negotiation_policy", REPO / "benchmarks" / "negotiation_policy.py"
    )
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    log = SUMO / "recorded_trackfiles" / "sumo_merge" / "vehicle_tracks_000.csv"
    res = mod.run(str(log), {"shipped": str(SHIPPED_WEIGHTS)}, str(SUMO / "truth.json"), "interacting")
    print(json.dumps(res["shipped"], indent=1))
    return res["shipped"]["roles"]["follower"]


@pytest.mark.skipif(not (SUMO / "truth.json").exists(), reason="no SUMO scenarios")
def test_role_belief_names_the_yielding_car_when_the_other_passes() -> None:
    """The yielding car of each yield in one SUMO merge log is on "follower" when the other car
    passes the conflict point (``roles.role_metric``'s ``correct_at_pass``)."""
    fol = _merge_roles()
    assert fol["scored"] >= 3 and fol["correct_at_pass"] >= 0.8 * fol["scored"]


@pytest.mark.xfail(strict=True, reason="issue 19: the belief settles late; measured 3 of 5 before the stop")
@pytest.mark.skipif(not (SUMO / "truth.json").exists(), reason="no SUMO scenarios")
def test_role_belief_names_the_yielding_car_before_it_stops() -> None:
    """Issue 19's bar: "follower" in >= 80% of yields before the yielding car stops."""
    fol = _merge_roles()
    assert fol["scored"] >= 3 and fol["correct_before_stop"] >= 0.8 * fol["scored"]
