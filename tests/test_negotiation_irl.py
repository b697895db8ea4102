"""Maximum-entropy IRL: recovery of known weights, and the shipped card on held-out TAF-BW tracks."""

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
    features_for,
    fit_maxent,
    log_likelihood,
    split_demos,
    stack,
)
from nabrt.services.negotiation.rewards import FEATURES, SHIPPED_WEIGHTS, RewardWeights, load_weights

REPO = Path(__file__).resolve().parents[1]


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
        phi = features_for(path, v0, other, prof, cfg, w)
        q = phi @ theta
        p = np.exp(q - q.max())
        p /= p.sum()
        for _ in range(draws):
            phis.append(phi)
            ks.append(int(rng.choice(200, p=p)))
    return np.stack(phis), np.array(ks)


def test_irl_recovers_known_weights() -> None:
    theta = np.array([2.0, -1.0, -0.1, -20.0, -10.0])  # beta * w
    phis, ks = _synthetic_demos(theta, 300, 4, seed=0)
    assert 0.02 < phis[..., 4].mean() < 0.5 and (phis[..., 3] > 0).mean() > 0.2  # informative
    fit, info = fit_maxent(phis, ks, l2=1e-4)
    rel = np.abs(fit - theta) / np.abs(theta)
    print("recovered", dict(zip(FEATURES, np.round(fit, 3))), "relative error", np.round(rel, 3))
    assert info["converged"]
    assert np.all(rel < 0.2), rel
    beta, beta_fit = np.linalg.norm(theta), np.linalg.norm(fit)
    assert abs(beta_fit - beta) / beta < 0.2
    np.testing.assert_allclose(fit / beta_fit, theta / beta, atol=0.2)
    assert log_likelihood(fit, phis, ks) >= log_likelihood(theta, phis, ks)  # the MLE


def test_fit_gradient_and_errors() -> None:
    with pytest.raises(ValueError):
        fit_maxent(np.zeros((0, 200, 5)), np.zeros(0, dtype=int))
    # a constant feature cannot be learned: its weight stays 0 instead of blowing up
    phis, ks = _synthetic_demos(np.array([1.0, -1.0, 0.0, -5.0, -5.0]), 40, 2, seed=1)
    phis = phis.copy()
    phis[..., 2] = 7.0
    fit, _ = fit_maxent(phis, ks)
    assert abs(fit[2]) < 1e-6


def test_fixed_weight_is_held_and_the_rest_fit_around_it() -> None:
    """A feature held out of the fit keeps its theta; the others are still recovered, and on the
    shipped recordings holding the collision weight costs no likelihood (the data cannot see it)."""
    theta = np.array([2.0, -1.0, -0.1, -20.0, -10.0])
    phis, ks = _synthetic_demos(theta, 300, 4, seed=0)
    fit, info = fit_maxent(phis, ks, l2=1e-4, fixed={4: -10.0})
    assert fit[4] == pytest.approx(-10.0) and info["fixed"] == {"collision": -10.0}
    assert np.all(np.abs(fit[:4] - theta[:4]) / np.abs(theta[:4]) < 0.2), fit
    free, _ = fit_maxent(phis, ks, l2=1e-4)
    assert log_likelihood(free, phis, ks) >= log_likelihood(fit, phis, ks) - 1e-6  # fewer free parameters
    card = json.loads(SHIPPED_WEIGHTS.read_text())
    assert card["fit"]["fixed"] == {"collision": COLLISION_THETA}
    demos = build_dataset(default_logs(), load_config(), stride_s=card["data"]["stride_s"])
    phi, k = stack(demos)
    learned, _ = fit_maxent(phi, k, l2=card["fit"]["l2"])
    held, _ = fit_maxent(phi, k, l2=card["fit"]["l2"], fixed={4: COLLISION_THETA})
    print("collision theta learned", learned[4], "held", held[4])
    assert abs(log_likelihood(held, phi, k) - log_likelihood(learned, phi, k)) < 0.05


def test_shipped_card_beats_defaults_on_held_out_tracks() -> None:
    card = json.loads(SHIPPED_WEIGHTS.read_text())
    cfg = load_config()
    w = load_weights(cfg)
    assert w.source == str(SHIPPED_WEIGHTS)
    demos = build_dataset(default_logs(), cfg, stride_s=card["data"]["stride_s"])
    train, test = split_demos(demos, 3)
    assert len(test) >= 20 and len(train) >= 40
    phi, ks = stack(test)
    ll_learned = log_likelihood(w.theta_human, phi, ks) / len(ks)
    ll_default = log_likelihood(RewardWeights.defaults(cfg.negotiation.beta).theta_human, phi, ks) / len(ks)
    ll_uniform = -np.log(phi.shape[1])
    print(
        f"held-out {len(ks)} demos: log-likelihood per demo learned {ll_learned:.3f}, "
        f"defaults {ll_default:.3f}, uniform {ll_uniform:.3f}"
    )
    assert ll_learned > ll_default and ll_learned > ll_uniform
    # (the card records the same figure for the data it was fit on; the log reader may have moved on)
    print("card says", card["log_likelihood"]["test"])
    held = {(d.log, d.human) for d in test}
    assert not held & {(d.log, d.human) for d in train}  # held out by track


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

    r = run("fit", "--tracks", str(tracks), "--out", str(out), "--stride-s", "1.0")
    assert r.returncode == 0, r.stderr
    card = json.loads(out.read_text())
    assert RewardWeights.from_dict(card).beta > 0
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
