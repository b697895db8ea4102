"""Synthetic interactions for the negotiation tests: a robot merging in front of a human."""

from __future__ import annotations

import functools
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from nabrt.services.negotiation.game import speed_profiles
from nabrt.services.negotiation.logic import HumanInput, NegotiationModel, Observation, RobotPlan


@dataclass(frozen=True)
class Merge:
    """Human on y = 0 driving +x from x = 0 at v_h; robot starts dx ahead at lateral offset y0 and
    merges onto y = 0 by ``merge_s`` at constant speed v_r (its plan)."""

    dx_m: float = 3.0
    v_h_mps: float = 10.0
    v_r_mps: float = 10.0
    y0_m: float = 3.5
    merge_s: float = 1.5
    far: bool = False  # move the robot 100 m away: no interaction

    def robot_xy(self, t: np.ndarray) -> np.ndarray:
        y = self.y0_m * np.clip(1.0 - t / self.merge_s, 0.0, 1.0) + (100.0 if self.far else 0.0)
        return np.stack([self.dx_m + self.v_r_mps * t, y], axis=-1)

    def plan(self, t_now_s: float, horizon_s: float = 2.0, dt_s: float = 0.1) -> RobotPlan:
        tau = np.arange(int(round(horizon_s / dt_s)) + 1) * dt_s
        xy = self.robot_xy(t_now_s + tau)
        dxy = np.gradient(xy, dt_s, axis=0)
        return RobotPlan(tau, xy, np.hypot(dxy[:, 0], dxy[:, 1]), heading_rad=0.0)

    def human(self, x_now_m: float, v_now_mps: float, bound=(-5.0, 3.0)) -> HumanInput:
        xs = x_now_m + np.linspace(0.0, 40.0, 41)
        return HumanInput(
            np.stack([xs, np.zeros_like(xs)], axis=1),
            np.full(41, v_now_mps),
            bound,
            (-0.1, 0.1),
            v0_mps=v_now_mps,
            heading_rad=0.0,
        )


def simulate_role(
    model: NegotiationModel,
    scen: Merge,
    role: str,
    rng: np.random.Generator,
    noise_mps2: float = 0.05,
    steps: int = 20,
) -> tuple[list[float], int]:
    """The human draws one controller from ``role``'s policy at t = 0 and drives it; the model
    steps every dt with the observations so far. Returns (belief in the leader per step, k drawn)."""
    dt = model.dt_s
    pair = model.new_pair()
    out0 = model.step(pair, 0, scen.human(0.0, scen.v_h_mps), scen.plan(0.0))
    assert not out0.degraded, out0.degraded
    p = out0.game.p_leader if role == "leader" else out0.game.p_follower
    k = int(rng.choice(p.size, p=p))
    prof = out0.game.controllers.profiles()[k : k + 1]
    v, s, a_eff = speed_profiles(np.array([scen.v_h_mps]), prof, dt, model.v_max)
    obs_a = np.concatenate([a_eff[0], a_eff[0, -1:]]) + rng.normal(0.0, noise_mps2, prof.shape[1])
    beliefs = [pair.belief_leader]
    for j in range(1, steps + 1):
        t_ms = int(round(j * dt * 1000))
        obs = Observation(np.round(np.arange(j + 1) * dt * 1000).astype(np.int64), obs_a[: j + 1])
        out = model.step(pair, t_ms, scen.human(float(s[0, j]), float(v[0, j])), scen.plan(j * dt), obs)
        assert not out.degraded, out.degraded
        beliefs.append(out.belief_leader)
    return beliefs, k


K733 = (
    Path(__file__).resolve().parents[1]
    / "data/taf-bw/recorded_trackfiles/k733_2018-05-02/vehicle_tracks_000.csv"
)


@functools.lru_cache(maxsize=1)
def k733_log():
    from nabrt.common.logs import load_log

    return load_log(K733)


K729_004 = (
    Path(__file__).resolve().parents[1]
    / "data/taf-bw/recorded_trackfiles/k729_2022-03-16/vehicle_tracks_004.csv"
)


@functools.lru_cache(maxsize=4)
def _log(path):
    from nabrt.common.logs import load_log

    return load_log(path)


def k733_stream(cfg, run: str = "r1", t_range_ms=(30000, 36000)):
    """Real inputs from the k733 recording: (pairs, [(frame, {other: Prediction}, {ego: Plan})]).

    The "prediction" of each other car is its logged next 3 s with its logged acceleration range
    widened by 1 m/s^2 (a stand-in for the learned predictor, whose output has the same fields);
    the plans are the replay's (the ego's logged next T s).
    """
    return log_stream(cfg, k733_log(), "interacting", run, t_range_ms)


def log_stream(cfg, log, pairs_spec: str = "auto", run: str = "r1", t_range_ms=None):
    """:func:`k733_stream` for any loaded log (a path is loaded) and pairs spec."""
    from nabrt.common.identity import pair_steps_of_frame
    from nabrt.common.messages import Prediction
    from nabrt.services.replay.logic import frames_of, load_pairs, plans_for_frame

    if isinstance(log, (str, Path)):
        log = _log(str(log))
    pairs = load_pairs(log, pairs_spec, cfg)
    out = []
    for frame in frames_of(log, run, t_range_ms=t_range_ms):
        present = pair_steps_of_frame((a.track_id for a in frame.agents), pairs)
        preds = {}
        for other in sorted({o for _, o in present}):
            tr = log.tracks[other]
            idx = np.nonzero((tr.t_ms >= frame.timestamp_ms) & (tr.t_ms <= frame.timestamp_ms + 3000))[0]
            if idx.size < 2:
                continue
            a = np.gradient(tr.v, tr.t_ms / 1000.0)[idx]
            preds[other] = Prediction(
                run=run,
                log=frame.log,
                track_id=other,
                seq=frame.seq,
                timestamp_ms=frame.timestamp_ms,
                times_s=(tr.t_ms[idx] - frame.timestamp_ms) / 1000.0,
                path_xy=np.stack([tr.x[idx], tr.y[idx]], axis=1),
                speed_mps=tr.v[idx],
                a_bound_mps2=(float(a.min()) - 1.0, float(a.max()) + 1.0),
                omega_bound_radps=(-0.1, 0.1),
                model_version="logged-future",
                margin_version="none",
                used_map=False,
                degraded="",
            )
        plans = {p.track_id: p for p in plans_for_frame(log, frame, present, cfg)}
        out.append((frame, preds, plans))
    return pairs, out
