"""Maximum-entropy IRL: recovery of known weights, held-out likelihood by recording, the CLI."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from nabrt.common.config import load_config
from nabrt.common.logs import shipped_logs as default_logs
from nabrt.services.negotiation.controllers import controller_set
from nabrt.services.negotiation.irl import (
    COLLISION_THETA,
    build_dataset,
    cross_validate,
    features_for,
    fit_maxent,
    log_likelihood,
    recording_folds,
    stack,
)
from nabrt.services.negotiation.rewards import FEATURES, RewardWeights

REPO = Path(__file__).resolve().parents[1]
SUMO_LOGS = REPO / "data" / "sumo-scenarios" / "recorded_trackfiles"
IX = {f: i for i, f in enumerate(FEATURES)}


def _theta(**kw: float) -> np.ndarray:
    t = np.zeros(len(FEATURES))
    for k, v in kw.items():
        t[IX[k]] = v
    return t


def _synthetic_demos(theta: np.ndarray, n_scen: int, draws: int, seed: int):
    """Straight-road human, another car either parallel in the next lane or crossing at random."""
    cfg = load_config()
    w = RewardWeights.defaults(1.0)
    prof = controller_set((-5.0, 3.0), 200, 2.0, 0.1, 0).profiles()
    rng = np.random.default_rng(seed)
    tau = np.arange(21) * 0.1
    path = np.stack([np.linspace(0.0, 60.0, 61), np.zeros(61)], axis=1)
    phis, ks = [], []
    for i in range(n_scen):
        v0 = rng.uniform(4.0, 14.0)
        sp = rng.uniform(3.0, 14.0)
        if i % 2:
            ang = rng.uniform(-np.pi, np.pi)
            start = np.array([rng.uniform(0.0, 30.0), rng.uniform(-10.0, 10.0)])
        else:
            ang = 0.0
            start = np.array([rng.uniform(-10.0, 20.0), rng.choice([-1.0, 1.0]) * rng.uniform(3.2, 5.5)])
        other = start + np.outer(tau * sp, [np.cos(ang), np.sin(ang)])
        phi = features_for(
            path, v0, other, prof, cfg, w, other_v_mps=np.full(tau.size, sp), other_heading_rad=ang
        )
        q = phi @ theta
        p = np.exp(q - q.max())
        p /= p.sum()
        for _ in range(draws):
            phis.append(phi)
            ks.append(int(rng.choice(200, p=p)))
    return np.stack(phis), np.array(ks)


def test_irl_recovers_known_weights() -> None:
    theta = _theta(progress=2.0, accel=-1.0, jerk=-0.1, speed_sq=-0.05, proximity=-20.0, collision=-10.0,
                   conflict=-3.0)  # fmt: skip
    phis, ks = _synthetic_demos(theta, 300, 4, seed=0)
    assert 0.02 < phis[..., IX["collision"]].mean() < 0.5 and (phis[..., IX["proximity"]] > 0).mean() > 0.2
    assert (phis[..., IX["conflict"]] > 0).mean() > 0.05  # informative
    fit, info = fit_maxent(phis, ks, l2=1e-4)
    big = np.abs(theta) > 0
    rel = np.abs(fit[big] - theta[big]) / np.abs(theta[big])
    print("recovered", dict(zip(FEATURES, np.round(fit, 3))), "relative error", np.round(rel, 3))
    assert info["converged"]
    assert np.all(rel < 0.25), rel
    beta, beta_fit = np.linalg.norm(theta), np.linalg.norm(fit)
    assert abs(beta_fit - beta) / beta < 0.2
    np.testing.assert_allclose(fit / beta_fit, theta / beta, atol=0.2)
    assert log_likelihood(fit, phis, ks) >= log_likelihood(theta, phis, ks)  # the MLE


def test_fit_gradient_and_errors() -> None:
    with pytest.raises(ValueError):
        fit_maxent(np.zeros((0, 200, 5)), np.zeros(0, dtype=int))
    # a constant feature cannot be learned: its weight stays 0 instead of blowing up
    phis, ks = _synthetic_demos(
        _theta(progress=1.0, accel=-1.0, proximity=-5.0, collision=-5.0), 40, 2, seed=1
    )
    phis = phis.copy()
    phis[..., 2] = 7.0
    fit, _ = fit_maxent(phis, ks)
    assert abs(fit[2]) < 1e-6


def test_fixed_weight_is_held_and_the_rest_fit_around_it() -> None:
    """A feature held out of the fit keeps its theta; the others are still recovered."""
    theta = _theta(progress=2.0, accel=-1.0, jerk=-0.1, proximity=-20.0, collision=-10.0)
    phis, ks = _synthetic_demos(theta, 300, 4, seed=0)
    ic = IX["collision"]
    fit, info = fit_maxent(phis, ks, l2=1e-4, fixed={ic: -10.0})
    assert fit[ic] == pytest.approx(-10.0) and info["fixed"] == {"collision": -10.0}
    big = np.abs(theta) > 0
    big[ic] = False
    assert np.all(np.abs(fit[big] - theta[big]) / np.abs(theta[big]) < 0.25), fit
    free, _ = fit_maxent(phis, ks, l2=1e-4)
    assert log_likelihood(free, phis, ks) >= log_likelihood(fit, phis, ks) - 1e-6  # fewer free parameters
    # on TAF-BW the centre-distance "collision" fires on demonstrated windows without any collision
    # (cars passing side by side): why the box terms exist and why it is no longer held at -50
    demos = build_dataset(default_logs(), load_config())
    phi, k = stack(demos)
    shown = phi[np.arange(len(k)), k]
    print(
        "demonstrated windows:",
        len(k),
        "centre <= 3 m:",
        shown[:, ic].sum(),
        "boxes touch:",
        shown[:, IX["contact"]].sum(),
    )
    assert shown[:, ic].sum() > shown[:, IX["contact"]].sum()
    learned, _ = fit_maxent(phi, k)
    held, _ = fit_maxent(phi, k, fixed={ic: COLLISION_THETA})
    assert log_likelihood(learned, phi, k) > log_likelihood(held, phi, k)


def test_held_out_by_recording_beats_uniform_and_defaults() -> None:
    """Leave one recording out on a real recording and two SUMO ones: the fits beat the uniform
    policy and the hand-set defaults on the recordings they never saw (pooled), and no recording
    is in its own training set."""
    paths = [
        default_logs()[-1],
        SUMO_LOGS / "sumo_merge" / "vehicle_tracks_000.csv",
        SUMO_LOGS / "sumo_roundabout" / "vehicle_tracks_002.csv",
    ]
    cfg = load_config()
    demos = build_dataset(paths, cfg)
    for rec, train, test in recording_folds(demos):
        assert test and {d.log for d in test} == {rec} and rec not in {d.log for d in train}
    cv = cross_validate(demos, {"defaults": RewardWeights.defaults(cfg.negotiation.beta).theta_human})
    print(json.dumps(cv["pooled"]), {r: row["learned"]["per_demo"] for r, row in cv["per_recording"].items()})
    assert cv["n_demos"] == len(demos) and len(cv["per_recording"]) == 3
    pooled = cv["pooled"]
    assert pooled["learned"]["per_demo"] > pooled["uniform"]["per_demo"] + 0.3
    assert pooled["learned"]["per_demo"] > pooled["defaults"]["per_demo"]


def test_cli_fit_info_controllers(tmp_path: Path) -> None:
    out = tmp_path / "card.json"
    tracks = default_logs()[-1]  # k733: the interacting pairs

    def run(*a: str) -> subprocess.CompletedProcess[str]:
        return subprocess.run(
            [sys.executable, "-m", "nabrt", "negotiation", *a],
            capture_output=True,
            text=True,
            cwd=REPO,
            timeout=120,
        )

    sumo = SUMO_LOGS / "sumo_merge" / "vehicle_tracks_001.csv"
    r = run("fit", "--tracks", str(tracks), "--tracks", str(sumo), "--out", str(out), "--stride-s", "1.0")
    assert r.returncode == 0, r.stderr
    card = json.loads(out.read_text())
    assert RewardWeights.from_dict(card).beta > 0
    assert set(card["log_likelihood"]["held_out"]["per_recording"]) == set(
        card["data"]["demos_per_recording"]
    )
    assert (
        run("fit", "--tracks", str(tracks), "--out", str(tmp_path / "one.json")).returncode == 2
    )  # 1 recording
    r = run("info", "--cfg", f"negotiation.weights={out}")
    assert r.returncode == 0 and json.loads(r.stdout)["weights_source"] == str(out)
    r = run("controllers", "--out", str(tmp_path / "fig1.json"), "--bound=-3,1")
    assert r.returncode == 0, r.stderr
    fig = json.loads((tmp_path / "fig1.json").read_text())
    assert np.asarray(fig["accel_mps2"]).shape == (200, 41) and fig["bound_mps2"] == [-3.0, 1.0]
    assert run("controllers", "--out", str(tmp_path / "x.json"), "--bound", "nope").returncode == 2
    assert run("fit", "--tracks", str(tmp_path / "missing.csv")).returncode == 2
    r = run("info", "--cfg", f"negotiation.weights={tmp_path / 'missing.json'}")
    assert r.returncode == 2 and "does not exist" in r.stderr
