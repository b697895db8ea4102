"""The negotiation model's pure API: one step per (ego, other) pair (paper Sec. III-B, Alg. 1).

Used unchanged by the in-process pipeline, the arbiter and the Zenoh service::

    from nabrt.services.negotiation.logic import (NegotiationModel, HumanInput, RobotPlan, Observation)

    model = NegotiationModel(cfg)                 # weights: cfg.negotiation.weights (shipped card)
    pair = model.new_pair()                       # PairNegotiation: belief b(leader) = 0.5
    out = model.step(pair, timestamp_ms,
                     HumanInput(path_xy, speed_mps, a_bound_mps2, omega_bound_radps,
                                v0_mps=v_now, heading_rad=psi_now),
                     RobotPlan(times_s, path_xy, speed_mps),
                     Observation(t_ms, accel_mps2))   # the human's observed accelerations, last T s
    out.belief_leader, out.kept, out.kept_mass, out.entries, out.a_intervals, out.degraded
    msg = out.to_message(run, log, ego, other, seq, timestamp_ms)   # common.messages.NegotiationResult

    outs = model.step_batch([(pair, timestamp_ms, human, plan, obs), ...])   # same, many pairs
    outs = model.step_sequence([...])   # same, a pair any number of times (in time order)

    stage = NegotiationStage(model)              # frames + predictions + plans -> NegotiationResult
    stage.step(frame, pairs, predictions, plans)           # one frame
    stage.step_many([(frame, pairs, predictions, plans), ...])   # many frames/logs, same results

What one step does:

1. The human controller set Pi_h: the unit set (:mod:`.controllers`) mapped onto the predictor's
   widened bound intersected with ``limits.a_h_mps2``. The robot's Pi_r spans ``limits.a_r_mps2``.
2. Rollouts along the paths (:mod:`.game`): the human from the start of its predicted path
   (``HumanInput.path_xy[0]``, or the projection of ``position_xy`` when given) at ``v0_mps``
   (default ``speed_mps[0]``); the robot's plan as given, and Pi_r from the plan's start.
3. Follower (eqs. 5-6): P_f(pi_h) ∝ exp(beta Q_h(pi_h, plan)). Leader (eq. 7):
   P_l(pi_h) ∝ exp(beta Q_h(pi_h, BR(pi_h))), BR(pi_h) = argmax over Pi_r of Q_r(pi_h, pi_r).
4. Role inference (eqs. 8-9): the stored step whose horizon began at or after ``now - T`` (the
   oldest such, so the longest observed window) is matched to the observations made since it
   began: the closest of *its* controllers (eq. 9; "s_{t-1}" read as the state when the observed
   window began, so the controller is one that could have produced the window); its probability
   under each role updates b (eq. 8), kept within [floor, 1 - floor]. Fewer than two observations
   in the window: no update. Then this step's P_f, P_l are stored for later updates.
5. Algorithm 1: P(pi) = b_l P_l + b_f P_f; kept = the most probable controllers until their mass
   >= ``negotiation.delta`` (minimal); each kept controller's acting range — [min a, max a] over
   the times its command moves the car (``ControllerSet.acting_intervals``: a car stopped under a
   braking command stays stopped, in the rollout and in the BRT's speed box alike) — is rounded
   outward onto the BRT lattice (``Lattice.round_outward``, omega bound = max |omega| of the
   prediction's bound); entries deduplicated in order of first use.

Bad input (NaN, a path too short to carry a car, an empty plan, a bound outside the limits, time
going backwards) gives ``degraded`` = the reason, ``kept = ()``, ``entries = ()`` — the arbiter then
falls back to the prediction-based BRT (docs/DESIGN.md §2) — and never raises nor touches the belief.
"""

from __future__ import annotations

import collections
import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from nabrt.brt_cache.lattice import FULL, Lattice
from nabrt.brt_cache.profile_bands import families_from_config
from nabrt.common.config import Config
from nabrt.common.identity import run_log_key
from nabrt.services.negotiation import kernel as nego_kernel
from nabrt.services.negotiation import rewards as _rewards
from nabrt.services.negotiation.belief import algorithm1, closest_controller, quantal_response, update_belief
from nabrt.services.negotiation.controllers import BoundError, ControllerSet, clip_bound, controller_set
from nabrt.services.negotiation.game import (
    PathError,
    Polyline,
    Rollout,
    interaction_features_tm,
    plan_rollout,
    speed_profiles_tm,
)
from nabrt.services.negotiation.rewards import (
    FEATURES,
    OWN_FEATURES,
    RewardWeights,
    load_weights,
    own_features_tm,
)

__all__ = [
    "NegotiationModel",
    "PairNegotiation",
    "NegotiationOut",
    "HumanInput",
    "RobotPlan",
    "Observation",
    "GameOut",
    "MIN_OBSERVATIONS",
    "NegotiationStage",
    "SpeedHistory",
    "inputs_from_messages",
    "log_key",
]

MIN_OBSERVATIONS = 2
_GAME_CHUNK = 48  # pair-steps per games call in step_sequence (a few frames' worth)
_MIN_PATH_POINTS = 2


@dataclass(frozen=True)
class HumanInput:
    """What the first layer says about the human-driven car (helper D's PredictionOut fields)."""

    path_xy: np.ndarray  # (N, 2) most-likely path, map frame, starting at (or near) the car
    speed_mps: np.ndarray  # (N,) predicted speeds (only [0] is used, as v0, unless v0_mps is given)
    a_bound_mps2: tuple[float, float]  # widened acceleration bound
    omega_bound_radps: tuple[float, float]  # widened heading-rate bound (its max |.| picks entries)
    v0_mps: float | None = None  # current speed (from the frame); default speed_mps[0]
    heading_rad: float | None = None  # current heading: lets a stopped car's zero-length path work
    position_xy: tuple[float, float] | None = None  # current position: start = its projection


@dataclass(frozen=True)
class RobotPlan:
    """The ego's plan: positions and speeds at ``times_s`` seconds from now (common.messages.Plan)."""

    times_s: np.ndarray
    path_xy: np.ndarray
    speed_mps: np.ndarray
    heading_rad: float | None = None  # the ego's heading: direction of a standing plan


@dataclass(frozen=True)
class Observation:
    """The human's observed accelerations: absolute times ``t_ms`` (J,), values ``accel_mps2`` (J,)."""

    t_ms: np.ndarray
    accel_mps2: np.ndarray

    @classmethod
    def uniform(cls, accel_mps2: Sequence[float], dt_s: float, end_ms: int) -> Observation:
        """Evenly spaced samples ending at ``end_ms`` (the last one observed now)."""
        a = np.asarray(accel_mps2, dtype=np.float64)
        t = end_ms - np.round(np.arange(a.size)[::-1] * dt_s * 1000.0)
        return cls(t.astype(np.int64), a)

    @classmethod
    def empty(cls) -> Observation:
        return cls(np.zeros(0, dtype=np.int64), np.zeros(0))


@dataclass(frozen=True)
class GameOut:
    """One evaluation of the game (no state): the human set and both role policies over it."""

    controllers: ControllerSet
    p_follower: np.ndarray  # (K,)
    p_leader: np.ndarray  # (K,)
    q_follower: np.ndarray  # (K,) beta Q_h(pi_h, plan)
    q_leader: np.ndarray  # (K,) beta Q_h(pi_h, BR(pi_h))
    best_response: np.ndarray  # (K,) robot controller index BR(pi_h)
    robot_controllers: ControllerSet
    human_v0_mps: float = 0.0  # the human's speed at the start of its rollouts


@dataclass(frozen=True)
class NegotiationOut:
    """One pair-step's result; ``to_message`` makes the wire ``NegotiationResult``."""

    belief_leader: float
    kept: tuple[int, ...]
    kept_mass: float
    entries: tuple[str, ...]
    a_intervals: np.ndarray  # (len(kept), 2) each kept controller's acting range (step 5)
    degraded: str  # "" when fine, else why (then kept/entries are empty)
    updated: bool = False  # whether this step's observations updated the belief
    observed_index: int = -1  # eq. 9's matched controller (of the stored step), -1 if none
    game: GameOut | None = field(default=None, repr=False)
    # negotiation.union = "value": each entry's probability (the arbiter forms the union); () = all
    entry_mass: tuple[float, ...] = ()

    def to_message(self, run: str, log: str, ego: int, other: int, seq: int, timestamp_ms: int) -> Any:
        from nabrt.common.messages import NegotiationResult

        return NegotiationResult(
            run=run,
            log=log,
            ego=int(ego),
            other=int(other),
            seq=int(seq),
            timestamp_ms=int(timestamp_ms),
            belief_leader=float(min(max(self.belief_leader, 0.0), 1.0)),
            kept=tuple(map(int, self.kept)),
            kept_mass=float(min(max(self.kept_mass, 0.0), 1.0)),
            entries=tuple(self.entries),
            a_intervals=np.asarray(self.a_intervals, dtype=np.float64).reshape(-1, 2),
            degraded=self.degraded,
            entry_mass=tuple(float(min(max(m, 0.0), 1.0)) for m in self.entry_mass),
        )


@dataclass
class _Stored:
    """One past step, compactly: the set is the unit set on ``bound_mps2`` (regenerated for eq. 9),
    the policies in float32 (about 1.6 kB per step)."""

    timestamp_ms: int
    bound_mps2: tuple[float, float]
    p_follower: np.ndarray
    p_leader: np.ndarray


@dataclass
class PairNegotiation:
    """Per-pair state: the belief b(leader) and the recent steps' policies (for eq. 9)."""

    belief_leader: float = 0.5
    history: collections.deque = field(default_factory=collections.deque)
    last_timestamp_ms: int | None = None
    n_steps: int = 0
    n_updates: int = 0
    n_degraded: int = 0
    last_degraded: str = ""


class NegotiationModel:
    """Controller sets, rewards and Delta from the configuration; stateless across pairs."""

    def __init__(self, cfg: Config, weights: RewardWeights | None = None, backend: str = "auto") -> None:
        """``backend``: ``"kernel"`` (the compiled frame kernel, :mod:`.kernel`), ``"numpy"`` (the
        reference, :meth:`games_reference`) or ``"auto"`` (the kernel where numba is importable and
        computes the weights' features, else the reference)."""
        if backend not in ("auto", "kernel", "numpy"):
            raise ValueError(f"backend must be 'auto', 'kernel' or 'numpy', got {backend!r}")
        self.cfg = cfg
        neg = cfg.negotiation
        self.n = int(neg.n_controllers)
        self.horizon_s = float(neg.horizon_s)
        self.dt_s = float(neg.dt_s)
        self.n_steps = int(round(self.horizon_s / self.dt_s))
        if abs(self.n_steps * self.dt_s - self.horizon_s) > 1e-6 or self.n_steps < 1:
            raise ValueError(
                f"negotiation.horizon_s ({self.horizon_s}) must be a whole number of "
                f"negotiation.dt_s ({self.dt_s})"
            )
        self.delta = float(neg.delta)
        self.floor = float(neg.belief_floor)
        self.seed = int(neg.seed)
        self.v_max = float(cfg.limits.v_max_mps)
        a_h = cfg.limits.a_h_mps2
        self.a_h_limits: tuple[float, float] = (a_h[0], a_h[1])
        self.weights = weights if weights is not None else load_weights(cfg)
        self.lattice = Lattice.from_config(cfg)
        self._lattice_pts = np.asarray(self.lattice.a_points_mps2)
        self._entry_cache: dict[tuple[int, float], str] = {}
        # profile bands (issue 19): the fixed set Pi over the full bound, filtered by the predictor's
        # bound widened by the band margin; None: the interval lattice as in the paper
        self.families = families_from_config(cfg)
        self.filter_margin_mps2 = float(cfg.cache.profile_margin_mps2)
        # "value": every family the human may be in goes out with its probability, and the arbiter
        # takes the least conservative union of mass >= delta (belief.credible_union)
        self.union_by_value = str(neg.union) == "value"
        self._family_onehot = (
            None
            if self.families is None
            else np.eye(self.families.n_families)[np.asarray(self.families.family_of, dtype=np.int64)]
        )
        self.robot_set = controller_set(cfg.limits.a_r_mps2, self.n, self.horizon_s, self.dt_s, self.seed + 1)
        self._robot_tm = np.ascontiguousarray(self.robot_set.profiles().T)  # (N+1, M)
        unit = controller_set((0.0, 1.0), self.n, self.horizon_s, self.dt_s, self.seed)
        # the fixed set Pi over the full bound (profile bands), made once: every step's set shares it
        self._fixed = controller_set(self.a_h_limits, self.n, self.horizon_s, self.dt_s, self.seed)
        self._fixed.coeffs_mps2.setflags(write=False)
        self._coeffs_by_bound: dict[tuple[float, float], np.ndarray] = {}  # eq. 9's regenerated sets
        self._unit_tm = np.ascontiguousarray(unit.profiles().T)  # (N+1, K): lo + (hi - lo) u
        fits = nego_kernel.available() and nego_kernel.kernel_matches(
            FEATURES, OWN_FEATURES, (self.weights.human, self.weights.robot)
        )
        if backend == "kernel" and not fits:
            raise ValueError("the compiled negotiation kernel is unavailable or lacks this model's features")
        self.backend = "kernel" if backend == "kernel" or (backend == "auto" and fits) else "numpy"

    # ----------------------------------------------------------------- state
    def new_pair(self) -> PairNegotiation:
        """A pair's state with the uniform prior over {leader, follower}."""
        return PairNegotiation()

    # ----------------------------------------------------------------- the game (pure)
    def human_set(self, a_bound_mps2: tuple[float, float]) -> ControllerSet:
        """Pi_h for the predictor's widened bound (``BoundError`` when it misses the physical limits).

        With profile bands: the fixed set over the full bound, carrying the bound as its filter
        (``select`` applies it), so the game and eq. 9 see one set Pi at every step. Without: the
        unit set mapped onto the bound intersected with the limits (the paper's interval form)."""
        bound = clip_bound(a_bound_mps2, self.a_h_limits)
        if self.families is None:
            return controller_set(bound, self.n, self.horizon_s, self.dt_s, self.seed)
        fixed = self._fixed
        return ControllerSet(fixed.coeffs_mps2, fixed.horizon_s, fixed.dt_s, fixed.bound_mps2, bound)

    def _human_start(self, human: HumanInput) -> tuple[Polyline, float, float]:
        """(path, s0, v0) of the human; ``PathError`` on anything unusable."""
        xy = np.asarray(human.path_xy, dtype=np.float64)
        if xy.ndim != 2 or xy.shape[-1] != 2 or xy.shape[0] < _MIN_PATH_POINTS:
            raise PathError(f"human path must be (N >= {_MIN_PATH_POINTS}, 2), got shape {xy.shape}")
        heading = None if human.heading_rad is None else float(human.heading_rad)
        path = Polyline.from_xy(xy, heading_rad=heading)
        if human.v0_mps is not None:
            v0 = float(human.v0_mps)
        else:
            sp = np.asarray(human.speed_mps, dtype=np.float64).reshape(-1)
            if sp.size == 0:
                raise PathError("human speed profile is empty and no v0_mps is given")
            v0 = float(sp[0])
        if not math.isfinite(v0) or v0 < -1e-6:
            raise PathError(f"human speed must be finite and >= 0, got {v0}")
        s0 = 0.0
        if human.position_xy is not None:
            p = np.asarray(human.position_xy, dtype=np.float64).reshape(2)
            if not np.all(np.isfinite(p)):
                raise PathError("human position is not finite")
            s0 = path.project_s(p)
        return path, s0, v0

    def game(self, human: HumanInput, plan: RobotPlan) -> GameOut:
        """Evaluate both role policies (raises ``PathError``/``BoundError`` on bad input)."""
        out = self.games([(human, plan)])[0]
        if isinstance(out, Exception):
            raise out
        return out

    def games(self, items: Sequence[tuple[HumanInput, RobotPlan]]) -> list[GameOut | Exception]:
        """The game for many pairs at once (the pairs of one frame): per item a :class:`GameOut`, or
        the exception that its input raised. Runs :meth:`games_frame` (the compiled kernel) or
        :meth:`games_reference` (numpy) as ``backend`` says; both give the same results."""
        if self.backend == "kernel":
            return self.games_frame(items)
        return self.games_reference(items)

    def games_frame(self, items: Sequence[tuple[HumanInput, RobotPlan]]) -> list[GameOut | Exception]:
        """The kernel path: each human (one ``HumanInput`` object: the stage makes one per other car
        and frame) and each plan (one ``RobotPlan`` object: one ego) is rolled out, placed on its
        path and given its own features once, shared by every pair it is in; then one kernel call
        plays all pairs."""
        w = self.weights
        th_h, th_r = w.theta_human, w.theta_robot
        results: list[GameOut | Exception] = [ValueError("not evaluated")] * len(items)
        h_of: dict[int, int | Exception] = {}
        e_of: dict[int, int | Exception] = {}
        humans: list[tuple[ControllerSet, Polyline, float, float]] = []
        egos: list[tuple[Polyline, Rollout]] = []
        ok: list[tuple[int, int, int]] = []
        # one object shared by pairs (the stage makes one per car and frame) is prepared once; a
        # pair's numbers depend on its two cars alone, so equal inputs in two objects (prepared
        # twice) give the same results
        for idx, (human, plan) in enumerate(items):
            hk = id(human)
            hi = h_of.get(hk)
            if hi is None:
                try:
                    cs = self.human_set(human.a_bound_mps2)
                    humans.append((cs, *self._human_start(human)))
                    hi = h_of[hk] = len(humans) - 1
                except _INPUT_ERRORS as exc:
                    hi = h_of[hk] = exc
            ek = id(plan)
            ei = e_of.get(ek)
            if ei is None:
                try:
                    egos.append(
                        plan_rollout(
                            plan.times_s,
                            plan.path_xy,
                            plan.speed_mps,
                            self.n_steps,
                            self.dt_s,
                            self.v_max,
                            heading_rad=plan.heading_rad,
                        )
                    )
                    ei = e_of[ek] = len(egos) - 1
                except _INPUT_ERRORS as exc:
                    ei = e_of[ek] = exc
            if isinstance(hi, Exception):
                results[idx] = hi
            elif isinstance(ei, Exception):
                results[idx] = ei
            else:
                ok.append((idx, hi, ei))
        if not ok:
            return results
        H, E, K, M, n1 = len(humans), len(egos), self.n, self.robot_set.n, self.n_steps + 1
        lo = np.array([h[0].bound_mps2[0] for h in humans])
        width = np.array([h[0].bound_mps2[1] for h in humans]) - lo
        v0h = np.array([h[3] for h in humans])
        # rollouts and their own features (rewards.own_features_tm) in one compiled pass
        T = self.horizon_s
        v_h, s_h, f_h = nego_kernel.speed_profiles_own(
            v0h, lo, width, self._unit_tm, self.dt_s, self.v_max, T
        )
        own_h = (f_h @ th_h[:OWN_FEATURES]).reshape(H, K)
        v0r = np.array([float(ro.v[0, 0]) for _, ro in egos])
        v_r, s_r, f_r = nego_kernel.speed_profiles_own(
            v0r, np.zeros(E), np.ones(E), self._robot_tm, self.dt_s, self.v_max, T
        )
        own_r = (f_r @ th_r[:OWN_FEATURES]).reshape(E, M)
        s_h = s_h.reshape(n1, H, K)
        s_r = s_r.reshape(n1, E, M)
        use_box = self._uses_box()
        # positions along the paths as the kernel takes them: float32, each car's less its first
        # position (rollout 0 at time 0; the origins float64), and per time the sets' boxes
        f32 = np.float32
        hx = np.empty((H, n1, K), f32)
        hy = np.empty((H, n1, K), f32)
        hb = np.empty((H, n1, 4))
        off_x = np.empty(E + H)  # the egos' origins first, then the humans'
        off_y = np.empty(E + H)
        s_abs_h = np.empty((H, n1, K))
        for i, (_, path_h, s0_h, _) in enumerate(humans):  # s_h[:, i] + s0 and its positions
            off_x[E + i], off_y[E + i] = nego_kernel.place(
                s_h, i, s0_h, path_h, hx, hy, i, s_abs_h[i], relative=True, bounds=hb
            )
        rx = np.empty((E, n1, M + 1), f32)
        ry = np.empty((E, n1, M + 1), f32)
        rb = np.empty((E, n1, 4))
        s_abs_r = np.empty((E, n1, M))
        for i, (plan_path, ro_plan) in enumerate(egos):  # the robot set, and the plan as column M
            o = nego_kernel.place(
                s_r, i, float(ro_plan.s[0, 0]), plan_path, rx, ry, i, s_abs_r[i], relative=True, bounds=rb
            )
            off_x[i], off_y[i] = o
            px, py = ro_plan.xy[0, :, 0], ro_plan.xy[0, :, 1]
            rx[i, :, M], ry[i, :, M] = px - o[0], py - o[1]
            np.minimum(rb[i, :, 0], px, out=rb[i, :, 0])
            np.maximum(rb[i, :, 1], px, out=rb[i, :, 1])
            np.minimum(rb[i, :, 2], py, out=rb[i, :, 2])
            np.maximum(rb[i, :, 3], py, out=rb[i, :, 3])
        box = None
        if use_box:  # unit headings along the paths (rewards.path_headings), plan as column M
            need_h, need_r = self._box_times(hb, rb, ok)
            uh = (np.empty((H, n1, K), f32), np.empty((H, n1, K), f32))
            ur = (np.empty((E, n1, M + 1), f32), np.empty((E, n1, M + 1), f32))
            if nego_kernel.headings_exact():
                every = np.ones(n1, np.bool_)
                for i, (_, path_h, _, _) in enumerate(humans):
                    nego_kernel.headings(s_abs_h[i], need_h[i], path_h, uh, i)
                for i, (plan_path, ro_plan) in enumerate(egos):
                    nego_kernel.headings(s_abs_r[i], need_r[i], plan_path, ur, i)
                    nego_kernel.headings(ro_plan.s[0][:, None], every, plan_path, ur, i, M)
            else:
                u = np.empty((n1, M + 1), np.complex128)
                for i, (_, path_h, _, _) in enumerate(humans):
                    _headings_at(u[:, :K], path_h, s_abs_h[i], need_h[i])
                    uh[0][i], uh[1][i] = u[:, :K].real, u[:, :K].imag
                for i, (plan_path, ro_plan) in enumerate(egos):
                    _headings_at(u[:, :M], plan_path, s_abs_r[i], need_r[i])
                    u[:, M] = _rewards.path_headings(plan_path, ro_plan.s[0])
                    ur[0][i], ur[1][i] = u.real, u.imag
            box = (*uh, *ur, float(w.car_length_m), float(w.car_width_m), float(w.box_gap_m))
        conflict = None
        if self._uses_conflict():
            v_h, v_r = v_h.reshape(n1, H, K), v_r.reshape(n1, E, M)
            flags = np.zeros(len(ok), np.int64)
            t_h = np.zeros((len(ok), K))
            t_r = np.zeros((len(ok), M + 1))
            eps, never, v_min = float(w.conflict_eps_m), _rewards._NEVER_S, _rewards._MIN_SPEED_MPS
            if nego_kernel.headings_exact():  # compiled, the distances as numpy's np.abs gives them
                # every car's samples once (kernel.conflict_samples), then every pair in one call
                tau, step, reach = float(w.conflict_tau_s), _rewards._CONFLICT_STEP_M, _rewards._MAX_REACH_M
                s_rb = np.empty((E, n1, M + 1))  # the egos' robot sets and plans (column M)
                v_rb = np.empty((E, n1, M + 1))
                s_rb[:, :, :M] = s_abs_r
                v_rb[:, :, :M] = v_r.transpose(1, 0, 2)
                for i, (_, ro_plan) in enumerate(egos):
                    s_rb[i, :, M], v_rb[i, :, M] = ro_plan.s[0], ro_plan.v[0]
                samples_h = [
                    nego_kernel.conflict_samples(s_abs_h[i], v_h[:, i], humans[i][1], tau, step, reach)
                    for i in range(H)
                ]
                samples_r = [
                    nego_kernel.conflict_samples(s_rb[i], v_rb[i], egos[i][0], tau, step, reach)
                    for i in range(E)
                ]
                nego_kernel.conflict_frame(
                    np.array([o[1] for o in ok], np.int64), np.array([o[2] for o in ok], np.int64),
                    samples_h, samples_r, s_abs_h, v_h, s_rb, v_rb, eps, self.dt_s, v_min, never, flags, t_h, t_r,
                )  # fmt: skip
            else:
                sides_h: dict[int, tuple[Any, ...]] = {}  # what depends on one car, once per car
                sides_r: dict[int, tuple[Any, ...]] = {}
                for j, (_, hi, ei) in enumerate(ok):
                    side_h = sides_h.get(hi)
                    if side_h is None:
                        _, path_h, _, _ = humans[hi]  # s_abs_h[hi] = s_h[:, hi] + s0
                        side_h = sides_h[hi] = self._conflict_side(path_h, s_abs_h[hi], v_h[:, hi])
                    side_r = sides_r.get(ei)
                    if side_r is None:
                        plan_path, ro_plan = egos[ei]
                        s_1 = np.empty((n1, M + 1))
                        v_1 = np.empty((n1, M + 1))
                        s_1[:, :M], s_1[:, M] = s_abs_r[ei], ro_plan.s[0]
                        v_1[:, :M], v_1[:, M] = v_r[:, ei], ro_plan.v[0]
                        side_r = sides_r[ei] = self._conflict_side(plan_path, s_1, v_1)
                    ct = self._conflict_times_of(side_h, side_r)
                    if ct is not None:
                        flags[j] = nego_kernel.HUMAN_FIRST if ct[2] else nego_kernel.ROBOT_FIRST
                        t_h[j], t_r[j] = ct[0], ct[1]
            conflict = (flags, t_h, t_r, float(w.conflict_tau_s), self.horizon_s)
        ti = [FEATURES.index(f) if f in FEATURES else -1 for f in nego_kernel.INTERACTION_FEATURES]
        # the robot's weights seen from the human's side: its takes_way weighs the human's gives_way
        tr_i = ti[:3] + [ti[4], ti[3]] + ti[5:]
        q_f, q_l, br = nego_kernel.frame_games_f32(
            hx,
            hy,
            rx,
            ry,
            off_x,
            off_y,
            own_h,
            own_r,
            np.array([o[1] for o in ok]),
            np.array([o[2] for o in ok]),
            np.array([th_h[i] if i >= 0 else 0.0 for i in ti]),
            np.array([th_r[i] if i >= 0 else 0.0 for i in tr_i]),
            w.prox_radius_m,
            w.collision_radius_m,
            conflict=conflict,
            box=box,
        )
        p_f, p_l = quantal_response(q_f), quantal_response(q_l)
        for j, (idx, hi, _) in enumerate(ok):
            cs, _, _, v0 = humans[hi]
            results[idx] = GameOut(cs, p_f[j], p_l[j], q_f[j], q_l[j], br[j], self.robot_set, float(v0))
        return results

    def _box_times(
        self, hb: np.ndarray, rb: np.ndarray, ok: Sequence[tuple[int, int, int]]
    ) -> tuple[np.ndarray, np.ndarray]:
        """(H, N+1) and (E, N+1): the times at which some pair of each car may add a box term. The
        kernel skips a time at which the two sets' boxes are more than L + G apart along x or y
        (and never reads the headings there); this is that test in float64 with 1 m to spare for
        the kernel's float32 coordinates, so a time it is False at is one the kernel skips.
        ``hb`` (H, N+1, 4), ``rb`` (E, N+1, 4): each set's (min x, max x, min y, max y) per time."""
        w = self.weights
        reach = float(w.car_length_m) + float(w.box_gap_m) + 1.0
        ph = np.array([o[1] for o in ok], np.int64)
        pe = np.array([o[2] for o in ok], np.int64)
        hx0, hx1, hy0, hy1 = hb[..., 0], hb[..., 1], hb[..., 2], hb[..., 3]
        rx0, rx1, ry0, ry1 = rb[..., 0], rb[..., 1], rb[..., 2], rb[..., 3]
        gx = np.maximum(rx0[pe] - hx1[ph], hx0[ph] - rx1[pe])
        gy = np.maximum(ry0[pe] - hy1[ph], hy0[ph] - ry1[pe])
        act = ~((gx > reach) | (gy > reach))  # NaN: needed
        need_h = np.zeros(hb.shape[:2], bool)
        need_r = np.zeros(rb.shape[:2], bool)
        np.logical_or.at(need_h, ph, act)
        np.logical_or.at(need_r, pe, act)
        return need_h, need_r

    def _uses_box(self) -> bool:
        """Whether the box terms (rewards.py's box_proximity, contact) weigh anything."""
        return _HAS_BOX and bool(getattr(self.weights, "uses_box", False))

    def _uses_conflict(self) -> bool:
        """Whether the conflict terms (rewards.py's conflict, takes_way, gives_way) weigh anything."""
        return _HAS_CONFLICT and bool(getattr(self.weights, "uses_conflict", False))

    def _conflict_times(
        self,
        path_h: Polyline,
        s_h: np.ndarray,
        v_h: np.ndarray,
        path_r: Polyline,
        s_r: np.ndarray,
        v_r: np.ndarray,
    ) -> tuple[np.ndarray, np.ndarray, bool] | None:
        """(t_h (K,), t_r (M+1,), human first at constant speeds) at the pair's conflict point, or
        None: the inputs of ``rewards.pair_conflict_features`` (time-major absolute arc lengths and
        speeds, one start per car), computed as it does; the kernel turns them into the features."""
        return self._conflict_times_of(
            self._conflict_side(path_h, s_h, v_h), self._conflict_side(path_r, s_r, v_r)
        )

    def _conflict_side(
        self, path: Polyline, s: np.ndarray, v: np.ndarray, parts: bool = False
    ) -> tuple[Any, ...]:
        """One car's part of :meth:`_conflict_times`: (s, v, its path samples (arc lengths,
        positions), their box), the samples reaching as far as ``rewards.conflict_reach`` says;
        ``parts``: ``kernel.conflict_pair``'s form (the samples' x, y and box as arrays at 5-7, no
        complex samples at 3), from ``kernel.conflict_samples`` (the same numbers, compiled)."""
        if parts:
            ss, zx, zy, box_a = nego_kernel.conflict_samples(
                s,
                v,
                path,
                float(self.weights.conflict_tau_s),
                _rewards._CONFLICT_STEP_M,
                _rewards._MAX_REACH_M,
            )
            return (s, v, ss, None, tuple(box_a.tolist()), zx, zy, box_a)
        s0 = float(s[0, 0])
        reach = float(s[-1].max()) - s0 + float(self.weights.conflict_tau_s) * float(v[-1].max())
        ss, zs = _rewards.conflict_samples(path, s0, reach)
        return (s, v, ss, zs, _rewards.samples_box(zs))

    def _conflict_times_of(
        self, side_h: tuple[Any, ...], side_r: tuple[Any, ...]
    ) -> tuple[np.ndarray, np.ndarray, bool] | None:
        s_h, v_h, sh, zh, box_h = side_h[:5]
        s_r, v_r, sr, zr, box_r = side_r[:5]
        cp = _rewards.conflict_point_sampled(sh, zh, sr, zr, self.weights.conflict_eps_m, box_h, box_r)
        if cp is None:
            return None
        s0_h, s0_r = float(s_h[0, 0]), float(s_r[0, 0])
        t_h = _rewards.arrival_times(s_h, v_h, cp[0], self.dt_s)
        t_r = _rewards.arrival_times(s_r, v_r, cp[1], self.dt_s)
        cv = _rewards._cv_time
        return t_h, t_r, bool(cv(cp[0] - s0_h, float(v_h[0, 0])) < cv(cp[1] - s0_r, float(v_r[0, 0])))

    def games_reference(self, items: Sequence[tuple[HumanInput, RobotPlan]]) -> list[GameOut | Exception]:
        """The numpy reference of the game, pair by pair (rollouts vectorised across pairs): the
        oracle of the kernel's parity test, and the path where numba is missing.

        Per item the result is a :class:`GameOut`, or the exception that its input raised.
        """
        w = self.weights
        th_h, th_r = w.theta_human, w.theta_robot
        results: list[GameOut | Exception] = [ValueError("not evaluated")] * len(items)
        ok: list[tuple[int, ControllerSet, Polyline, float, float, Polyline, Rollout]] = []
        for idx, (human, plan) in enumerate(items):
            try:
                cs = self.human_set(human.a_bound_mps2)
                path_h, s0_h, v0_h = self._human_start(human)
                plan_path, ro_plan = plan_rollout(
                    plan.times_s,
                    plan.path_xy,
                    plan.speed_mps,
                    self.n_steps,
                    self.dt_s,
                    self.v_max,
                    heading_rad=plan.heading_rad,
                )
            except (PathError, BoundError, ValueError, TypeError, IndexError, AttributeError) as exc:
                results[idx] = exc
                continue
            ok.append((idx, cs, path_h, s0_h, v0_h, plan_path, ro_plan))
        if not ok:
            return results
        B, K, M, n1 = len(ok), self.n, self.robot_set.n, self.n_steps + 1
        # every pair's human set is the unit set mapped onto its bound: (N+1, B, K), time-major
        lo = np.array([it[1].bound_mps2[0] for it in ok])
        width = np.array([it[1].bound_mps2[1] for it in ok]) - lo
        prof_h = self._unit_tm[:, None, :] * width[None, :, None]
        prof_h += lo[None, :, None]
        v0h = np.repeat([it[4] for it in ok], K)
        v_h, s_h, a_h = speed_profiles_tm(v0h, prof_h.reshape(n1, B * K), self.dt_s, self.v_max)
        prof_r = np.broadcast_to(self._robot_tm[:, None, :], (n1, B, M)).reshape(n1, B * M)
        v0r = np.repeat([float(it[6].v[0, 0]) for it in ok], M)
        v_r, s_r, a_r = speed_profiles_tm(v0r, prof_r, self.dt_s, self.v_max)
        own_h = (own_features_tm(v_h, s_h, a_h, self.horizon_s, self.dt_s) @ th_h[:OWN_FEATURES]).reshape(
            B, K
        )
        own_r32 = (
            (own_features_tm(v_r, s_r, a_r, self.horizon_s, self.dt_s) @ th_r[:OWN_FEATURES])
            .reshape(B, M)
            .astype(np.float32)
        )
        s_h = s_h.reshape(n1, B, K)
        s_r = s_r.reshape(n1, B, M)
        v_h, v_r = v_h.reshape(n1, B, K), v_r.reshape(n1, B, M)
        rows = np.arange(K)
        ip, ic = _IX_PROX, _IX_COLL
        conflict = self._uses_conflict()
        box = self._uses_box()
        for b, (idx, cs, path_h, s0_h, v0_h, plan_path, ro_plan) in enumerate(ok):
            z_h = path_h.positions_complex(s_h[:, b] + s0_h)  # (N+1, K), x + i y
            z_r = np.empty((n1, M + 1), np.complex128)
            z_r[:, :M] = plan_path.positions_complex(s_r[:, b] + float(ro_plan.s[0, 0]))
            z_r[:, M] = ro_plan.xy[0, :, 0] + 1j * ro_plan.xy[0, :, 1]
            # the plan rides along as robot column M: one kernel call serves leader and follower
            prox, coll = interaction_features_tm(z_h, z_r, w.prox_radius_m, w.collision_radius_m)
            q_f = own_h[b] + th_h[ip] * prox[:, M] + th_h[ic] * coll[:, M]
            # robot: Q_r = own_r + th_r . (prox, coll), in float32 and in place
            q_r = prox[:, :M] * np.float32(th_r[ip])
            q_r += own_r32[b][None, :]
            q_r += coll[:, :M].astype(np.float32) * np.float32(th_r[ic])  # (3x faster than where=)
            qc_h = None
            if conflict:  # the conflict terms (rewards.pair_conflict_features), plan as column M
                s_rb = np.empty((n1, M + 1))
                v_rb = np.empty((n1, M + 1))
                s_rb[:, :M], s_rb[:, M] = s_r[:, b] + float(ro_plan.s[0, 0]), ro_plan.s[0]
                v_rb[:, :M], v_rb[:, M] = v_r[:, b], ro_plan.v[0]
                feats = _rewards.pair_conflict_features(
                    path_h, s_h[:, b] + s0_h, v_h[:, b], plan_path, s_rb, v_rb, self.horizon_s, self.dt_s, w
                )
                if feats is not None:
                    qc_h, qc_r = _rewards.conflict_q(th_h, th_r, feats)
                    q_f = q_f + qc_h[:, M]
                    q_r = q_r + qc_r[:, :M]
            qb_h = None
            if box:  # the box terms (rewards.box_q), headings along the paths, plan as column M
                u_h = _rewards.path_headings(path_h, s_h[:, b] + s0_h)
                u_r = np.empty((n1, M + 1), np.complex128)
                u_r[:, :M] = _rewards.path_headings(plan_path, s_r[:, b] + float(ro_plan.s[0, 0]))
                u_r[:, M] = _rewards.path_headings(plan_path, ro_plan.s[0])
                qb_h, qb_r = _rewards.box_q(th_h, th_r, z_h, u_h, z_r, u_r, w)
                q_f = q_f + qb_h[:, M]
                q_r = q_r + qb_r[:, :M]
            br = np.argmax(q_r, axis=1)
            q_l = own_h[b] + th_h[ip] * prox[rows, br] + th_h[ic] * coll[rows, br]
            if qc_h is not None:
                q_l = q_l + qc_h[rows, br]
            if qb_h is not None:
                q_l = q_l + qb_h[rows, br]
            results[idx] = GameOut(
                cs, quantal_response(q_f), quantal_response(q_l), q_f, q_l, br, self.robot_set, float(v0_h)
            )
        return results

    # ----------------------------------------------------------------- Algorithm 1
    def select(
        self, p: np.ndarray, cs: ControllerSet, omega_max_radps: float, v0_mps: float | None = None
    ) -> tuple[tuple[int, ...], float, tuple[str, ...], np.ndarray, tuple[float, ...]]:
        """Algorithm 1 plus the cache entries: (kept, mass, entries, a_intervals of kept, entry masses).

        With the human's speed ``v0_mps`` a kept controller's interval is its acting range
        (``ControllerSet.acting_intervals``: what it commands while the car moves), else its
        whole range over T.

        A fixed set with a filter (profile bands): P is conditioned on the controllers whose acting
        range lies within the predictor's bound widened by the band margin (the first layer filters
        Pi), Algorithm 1 runs on that, and the entries are the kept controllers' families (each
        family's band holds its members' whole profiles +- m: outward). With ``negotiation.union =
        "value"`` the entries are every family of an allowed controller instead, each with its
        conditioned probability (the entry masses; else empty), and the arbiter forms the union. No
        controller consistent with the bound, or an omega bound above the families': ``("full",)``.
        """
        if cs.filter_bound_mps2 is not None and self.families is not None:
            return self._select_families(p, cs, omega_max_radps, v0_mps)
        kept, mass = algorithm1(p, self.delta)
        iv = cs.intervals()[kept] if v0_mps is None else cs.acting_intervals(v0_mps, kept)
        return tuple(kept.tolist()), mass, self.entries_for(iv, omega_max_radps), iv, ()

    def _select_families(
        self, p: np.ndarray, cs: ControllerSet, omega_max_radps: float, v0_mps: float | None
    ) -> tuple[tuple[int, ...], float, tuple[str, ...], np.ndarray, tuple[float, ...]]:
        assert self.families is not None and cs.filter_bound_mps2 is not None
        iv_all = cs.intervals() if v0_mps is None else cs.acting_intervals(v0_mps)
        lo, hi = cs.filter_bound_mps2
        m = self.filter_margin_mps2
        allowed = (iv_all[:, 0] >= lo - m - 1e-9) & (iv_all[:, 1] <= hi + m + 1e-9)
        pm = np.where(allowed, np.asarray(p, dtype=np.float64), 0.0)
        total = float(pm.sum())
        if not (total > 0.0 and math.isfinite(total)) or len(pm) != len(self.families.family_of):
            return (), 0.0, (FULL,), np.zeros((0, 2)), ()
        kept, mass = algorithm1(pm / total, self.delta)
        kept = kept[allowed[kept]]  # delta = 1 keeps every index; the filtered-out ones stay out
        entries, entry_mass = self._family_entries(kept, pm / total, omega_max_radps)
        return tuple(kept.tolist()), float(min(mass, 1.0)), entries, iv_all[kept], entry_mass

    def _family_entries(
        self, kept: np.ndarray, q: np.ndarray, omega_max_radps: float
    ) -> tuple[tuple[str, ...], tuple[float, ...]]:
        """The entries of one selection: Algorithm 1's kept families, or (``union_by_value``) every
        family with probability under ``q`` (K,) (the conditioned policy), in family order, with it."""
        fam = self.families
        assert fam is not None and self._family_onehot is not None
        entries = fam.entries_for(kept, omega_max_radps)
        if not self.union_by_value or entries == (FULL,):
            return entries, ()
        fm = q @ self._family_onehot
        live = np.flatnonzero(fm > 0.0)
        if live.size == 0:
            return entries, ()
        return tuple(fam.entry_id(int(f)) for f in live), tuple(fm[live].tolist())

    def entries_for(self, intervals: np.ndarray, omega_max_radps: float) -> tuple[str, ...]:
        """Cache entries for (K, 2) intervals, rounded outward, deduplicated in first-use order.

        The lattice cell containing each interval is found vectorised; the id itself always comes
        from ``Lattice.round_outward`` on the cell's ends, so the contract's rule decides.
        """
        pts = self._lattice_pts
        eps = 1e-9
        lo, hi = intervals[:, 0], intervals[:, 1]
        outside = (lo < pts[0] - eps) | (hi > pts[-1] + eps) | ~np.isfinite(lo) | ~np.isfinite(hi)
        i = np.clip(np.searchsorted(pts, lo + eps, side="right") - 1, 0, len(pts) - 1)
        j = np.clip(np.searchsorted(pts, hi - eps, side="left"), 0, len(pts) - 1)
        degenerate = j <= i
        j = np.where(degenerate & (i + 1 < len(pts)), i + 1, j)
        i = np.where(degenerate & (i + 1 >= len(pts)), j - 1, i)
        key = np.where(outside, -1, i * len(pts) + j)
        uniq, first = np.unique(key, return_index=True)
        out: list[str] = []
        e: str | None
        for u in uniq[np.argsort(first)]:  # first-use order
            if u < 0:
                e = FULL
            else:
                ck = (int(u), float(omega_max_radps))
                e = self._entry_cache.get(ck)
                if e is None:
                    a, b = divmod(int(u), len(pts))
                    e = self.lattice.round_outward(float(pts[a]), float(pts[b]), omega_max_radps)
                    if len(self._entry_cache) > 4096:
                        self._entry_cache.clear()
                    self._entry_cache[ck] = e
            if e not in out:
                out.append(e)
        return tuple(out)

    # ----------------------------------------------------------------- one pair-step
    def step(
        self,
        pair: PairNegotiation,
        timestamp_ms: int,
        human: HumanInput,
        plan: RobotPlan,
        observed: Observation | None = None,
    ) -> NegotiationOut:
        """Update the pair's belief from the observations, then run the game and Algorithm 1."""
        return self.step_batch([(pair, timestamp_ms, human, plan, observed)])[0]

    def step_batch(
        self, items: Sequence[tuple[PairNegotiation, int, HumanInput, RobotPlan, Observation | None]]
    ) -> list[NegotiationOut]:
        """Many pair-steps at once (the game vectorised across pairs); same results as ``step``.

        A pair may appear once per batch (its steps must be in time order across batches).
        """
        outs: list[NegotiationOut | None] = [None] * len(items)
        rest: list[int] = []
        seen: set[int] = set()
        for i, item in enumerate(items):
            pair = item[0]
            if id(pair) in seen:  # before any step of the batch (the belief it reports)
                outs[i] = self._degraded(pair, "pair appears twice in one batch")
                continue
            seen.add(id(pair))
            rest.append(i)
        for i, out in zip(rest, self.step_sequence([tuple(items[i]) for i in rest])):
            outs[i] = out
        return outs  # type: ignore[return-value]

    def step_sequence(self, entries: Sequence[tuple[Any, ...]]) -> list[NegotiationOut]:
        """Pair-steps in order, a pair any number of times (its steps in time order): each entry
        ``(pair, timestamp_ms, human, plan, observed)``, or ``(pair, reason)`` for a step already
        known to be degraded (it still takes its place in the pair's sequence). Same results as
        ``step`` on each entry in order; the games of all entries are one :meth:`games` call and
        Algorithm 1 of all of them one vectorised selection."""
        n = len(entries)
        outs: list[NegotiationOut | None] = [None] * n
        pre: list[tuple[int | None, float | None, str]] = [(None, None, "")] * n
        todo: list[int] = []
        for i, e in enumerate(entries):
            if len(e) == 2:
                pre[i] = (None, None, str(e[1]))
                continue
            _pair, timestamp_ms, human = e[0], e[1], e[2]
            try:
                ts = int(timestamp_ms)
            except (TypeError, ValueError):
                pre[i] = (None, None, f"bad timestamp {timestamp_ms!r}")
                continue
            try:
                omega = _omega_max(human.omega_bound_radps)
            except (ValueError, TypeError, AttributeError) as exc:
                pre[i] = (ts, None, f"bad input: {exc}")
                continue
            pre[i] = (ts, omega, "")
            todo.append(i)
        games: list[GameOut | Exception] = []
        for c in range(0, len(todo), _GAME_CHUNK):  # bounded temporaries: (cars, N+1, K) arrays
            games += self.games([(entries[i][2], entries[i][3]) for i in todo[c : c + _GAME_CHUNK]])
        game_of: dict[int, GameOut | Exception] = dict(zip(todo, games))
        chosen: list[tuple[int, float, GameOut, float, bool, int]] = []
        seen: dict[int, Any] = {}
        for i, e in enumerate(entries):  # in order: the checks and beliefs depend on the pair's past
            pair = e[0]
            ts_i, omega_i, reason = pre[i]
            if ts_i is None:
                outs[i] = self._degraded(pair, reason)
                continue
            ts = ts_i
            if pair.last_timestamp_ms is not None and ts <= pair.last_timestamp_ms:
                outs[i] = self._degraded(
                    pair, f"time went backwards or repeated: {ts} ms after {pair.last_timestamp_ms} ms"
                )
                continue
            if omega_i is None:
                outs[i] = self._degraded(pair, reason)
                continue
            omega = omega_i
            g = game_of[i]
            if isinstance(g, Exception):
                outs[i] = self._degraded(pair, f"bad input: {g}")
                continue
            if not (np.isfinite(g.p_follower).all() and np.isfinite(g.p_leader).all()):
                outs[i] = self._degraded(pair, "policies are not finite (check the weights card)")
                continue
            updated, k_obs = self._update_belief(pair, ts, e[4], seen)
            self._store(pair, ts, g)
            pair.n_steps += 1
            chosen.append((i, pair.belief_leader, g, omega, updated, k_obs))
        for (i, b, g, _, updated, k_obs), (kept, mass, ents, iv, em) in zip(
            chosen, self._select_many(chosen)
        ):
            outs[i] = NegotiationOut(b, kept, mass, ents, iv, "", updated, k_obs, g, em)
        return outs  # type: ignore[return-value]

    def _select_many(
        self, chosen: Sequence[tuple[int, float, GameOut, float, bool, int]]
    ) -> list[tuple[tuple[int, ...], float, tuple[str, ...], np.ndarray, tuple[float, ...]]]:
        """``select`` of every chosen step, P = b P_l + (1 - b) P_f: the fixed sets' (profile
        bands) in one vectorised pass with the same operations per row, the others one by one."""
        res: list[Any] = [None] * len(chosen)
        rows: list[int] = []
        for r, (_, b, g, omega, _, _) in enumerate(chosen):
            if g.controllers.filter_bound_mps2 is not None and self.families is not None:
                rows.append(r)
            else:
                p = b * g.p_leader + (1.0 - b) * g.p_follower
                res[r] = self.select(p, g.controllers, omega, g.human_v0_mps)
        if not rows:
            return res
        fam = self.families
        assert fam is not None
        R = len(rows)
        K = chosen[rows[0]][2].p_leader.shape[0]
        if any(chosen[r][2].p_leader.shape[0] != K for r in rows):  # cannot happen: one model, one K
            for r in rows:
                _, b_r, g, omega, _, _ = chosen[r]
                res[r] = self._select_families(
                    b_r * g.p_leader + (1.0 - b_r) * g.p_follower, g.controllers, omega, g.human_v0_mps
                )
            return res
        bl = np.array([chosen[r][1] for r in rows])
        pl = np.stack([chosen[r][2].p_leader for r in rows])
        pf = np.stack([chosen[r][2].p_follower for r in rows])
        P = bl[:, None] * pl + (1.0 - bl)[:, None] * pf
        iv_of: dict[tuple[int, float | None], np.ndarray] = {}
        IV = np.empty((R, K, 2))
        lo = np.empty(R)
        hi = np.empty(R)
        for j, r in enumerate(rows):
            cs = chosen[r][2].controllers
            v0 = chosen[r][2].human_v0_mps
            key = (id(cs.coeffs_mps2), None if v0 is None else float(v0))
            iv = iv_of.get(key)
            if iv is None:
                iv = iv_of[key] = cs.intervals() if v0 is None else cs.acting_intervals(v0)
            IV[j] = iv
            assert cs.filter_bound_mps2 is not None
            lo[j], hi[j] = cs.filter_bound_mps2
        m = self.filter_margin_mps2
        allowed = (IV[:, :, 0] >= (lo - m - 1e-9)[:, None]) & (IV[:, :, 1] <= (hi + m + 1e-9)[:, None])
        pm = np.where(allowed, P, 0.0)
        total = np.add.reduce(pm, axis=1)  # per row as pm[j].sum(): pairwise on contiguous rows
        good = (total > 0.0) & np.isfinite(total) & (K == len(fam.family_of))
        q = pm / np.where(good, total, 1.0)[:, None]
        order = np.argsort(-q, axis=1, kind="stable")
        csum = np.cumsum(np.take_along_axis(q, order, axis=1), axis=1)
        hit = csum >= self.delta
        n_kept = np.where(hit.any(axis=1), hit.argmax(axis=1) + 1, K)
        mass = np.minimum(csum[np.arange(R), n_kept - 1], 1.0).tolist()
        allowed_sorted = np.take_along_axis(allowed, order, axis=1)
        n_kept_l = n_kept.tolist()
        good_l = good.tolist()
        for j, r in enumerate(rows):
            if not good_l[j]:
                res[r] = ((), 0.0, (FULL,), np.zeros((0, 2)), ())
                continue
            nk = n_kept_l[j]
            kept = order[j, :nk][
                allowed_sorted[j, :nk]
            ]  # delta = 1 keeps every index; the filtered-out ones stay out
            entries, entry_mass = self._family_entries(kept, q[j], chosen[r][3])
            res[r] = (tuple(kept.tolist()), mass[j], entries, IV[j, kept], entry_mass)
        return res

    # ----------------------------------------------------------------- internals
    def _degraded(self, pair: PairNegotiation, reason: str) -> NegotiationOut:
        pair.n_degraded += 1
        pair.last_degraded = reason
        return NegotiationOut(pair.belief_leader, (), 0.0, (), np.zeros((0, 2)), reason)

    def _store(self, pair: PairNegotiation, ts: int, g: GameOut) -> None:
        pair.history.append(
            _Stored(
                ts, g.controllers.bound_mps2, g.p_follower.astype(np.float32), g.p_leader.astype(np.float32)
            )
        )
        pair.last_timestamp_ms = ts
        horizon_ms = self.horizon_s * 1000.0
        # keep what a later window can still start at: steps within the last T
        while len(pair.history) > 1 and pair.history[0].timestamp_ms < ts - horizon_ms - 1e-6:
            pair.history.popleft()

    def _update_belief(
        self, pair: PairNegotiation, ts: int, observed: Observation | None, seen: dict | None = None
    ) -> tuple[bool, int]:
        """Eq. 8-9 on the pair's belief; ``seen``: the checked arrays of observation objects by id
        (one ``Observation`` is shared by the pairs of one other car in a frame: checked once)."""
        if observed is None or not pair.history:
            return False, -1
        got = None if seen is None else seen.get(id(observed))
        if got is None:
            t = np.asarray(observed.t_ms, dtype=np.float64).reshape(-1)
            a = np.asarray(observed.accel_mps2, dtype=np.float64).reshape(-1)
            usable = t.shape == a.shape and bool(np.isfinite(t).all() and np.isfinite(a).all())
            got = (t, a, usable)
            if seen is not None:
                seen[id(observed)] = (got, observed)  # the object kept: its id stays its own
        else:
            got = got[0]
        t, a, usable = got
        if not usable:
            return False, -1
        horizon_ms = self.horizon_s * 1000.0
        start = None
        for rec in pair.history:  # oldest first: the longest window still within T
            if rec.timestamp_ms >= ts - horizon_ms - 1e-6:
                start = rec
                break
        if start is None:
            return False, -1
        sel = (t >= start.timestamp_ms) & (t <= ts)
        if np.count_nonzero(sel) < MIN_OBSERVATIONS:
            return False, -1
        tau = (t[sel] - start.timestamp_ms) / 1000.0
        c = self._coeffs_by_bound.get(start.bound_mps2)
        if c is None:
            c = controller_set(start.bound_mps2, self.n, self.horizon_s, self.dt_s, self.seed).coeffs_mps2
            c.setflags(write=False)
            if len(self._coeffs_by_bound) > 4096:
                self._coeffs_by_bound.clear()
            self._coeffs_by_bound[start.bound_mps2] = c
        acc = c[:, :1] + c[:, 1:2] * tau[None, :] + c[:, 2:3] * (tau * tau)[None, :]
        k = closest_controller(acc, a[sel])
        pair.belief_leader = update_belief(
            pair.belief_leader, float(start.p_leader[k]), float(start.p_follower[k]), self.floor
        )
        pair.n_updates += 1
        return True, k


_IX_PROX = FEATURES.index("proximity")
_IX_COLL = FEATURES.index("collision")
_HAS_CONFLICT = all(f in FEATURES for f in ("conflict", "takes_way", "gives_way"))
_HAS_BOX = all(f in FEATURES for f in ("box_proximity", "contact"))
_INPUT_ERRORS = (PathError, BoundError, ValueError, TypeError, IndexError, AttributeError)


def _headings_at(out: np.ndarray, path: Polyline, s: np.ndarray, rows: np.ndarray) -> None:
    """``out[:] = rewards.path_headings(path, s)`` (N+1, K) at the times ``rows`` says are needed
    (elementwise the same numbers: np.interp's form is kept, so every time when the fewer queries
    would change it), a unit +x elsewhere (never read: the kernel skips those times)."""
    n = int(np.count_nonzero(rows))
    if n == rows.shape[0] or n * s.shape[1] < len(path.s) + 2:
        out[:] = _rewards.path_headings(path, s)
        return
    out[:] = 1.0 + 0j
    if n:
        out[rows] = _rewards.path_headings(path, s[rows])


def _omega_max(bound: Any) -> float:
    try:
        lo, hi = float(bound[0]), float(bound[1])
    except (TypeError, IndexError, ValueError):
        raise ValueError(f"omega bound must be (lo, hi), got {bound!r}") from None
    if not (math.isfinite(lo) and math.isfinite(hi)) or lo > hi:
        raise ValueError(f"omega bound must be finite with lo <= hi, got ({lo}, {hi})")
    return max(abs(lo), abs(hi))


# --------------------------------------------------------------------------------------------
# frames and messages in, NegotiationResult out: the pipeline stage and the service's core


def log_key(frame: Any) -> str:
    """Speeds and beliefs are kept per (run, log): two runs of one log never mix."""
    return run_log_key(getattr(frame, "run", "") or "", frame.log)


class SpeedHistory:
    """Recent speeds of every track of every log (from frames), and the accelerations they imply.

    Accelerations are causal two-step differences, ``(v_i - v_{i-2}) / (t_i - t_{i-2})`` placed at
    the middle time: less noisy than one-step differences, and never looking ahead.
    """

    def __init__(self, keep_s: float) -> None:
        self.keep_ms = keep_s * 1000.0
        self._data: dict[tuple[str, int], collections.deque] = {}
        self.rejected = 0

    def add(self, log: str, track: int, t_ms: int, v_mps: float) -> None:
        dq = self._data.setdefault((log, int(track)), collections.deque())
        if dq and t_ms <= dq[-1][0]:
            if t_ms < dq[-1][0]:
                self.rejected += 1
            return
        if not math.isfinite(v_mps):
            self.rejected += 1
            return
        dq.append((int(t_ms), float(v_mps)))
        while dq and dq[0][0] < t_ms - self.keep_ms:
            dq.popleft()

    def add_frame(self, frame: Any) -> None:
        lk = log_key(frame)
        for a in frame.agents:
            self.add(lk, a.track_id, int(frame.timestamp_ms), float(a.v_mps))

    def drop_log(self, log: str) -> None:
        for key in [k for k in self._data if k[0] == log]:
            del self._data[key]

    def prune(self, now_ms: int, log: str | None = None) -> None:
        """Forget tracks not seen within ``keep_s`` (of one log, or of all)."""
        for key in [
            k
            for k, dq in self._data.items()
            if (log is None or k[0] == log) and (not dq or dq[-1][0] < now_ms - self.keep_ms)
        ]:
            del self._data[key]

    def observation(self, log: str, track: int, t_now_ms: int, window_s: float) -> Observation:
        dq = self._data.get((log, int(track)))
        if not dq or len(dq) < 3:
            return Observation.empty()
        t = np.fromiter((s[0] for s in dq), dtype=np.float64, count=len(dq))
        v = np.fromiter((s[1] for s in dq), dtype=np.float64, count=len(dq))
        keep = (t <= t_now_ms) & (t >= t_now_ms - window_s * 1000.0 - 250.0)
        t, v = t[keep], v[keep]
        if t.size < 3:
            return Observation.empty()
        a = (v[2:] - v[:-2]) / ((t[2:] - t[:-2]) / 1000.0)
        tm = 0.5 * (t[2:] + t[:-2])
        sel = tm >= t_now_ms - window_s * 1000.0
        return Observation(tm[sel], a[sel])

    def __len__(self) -> int:
        return len(self._data)


def inputs_from_messages(
    frame: Any, ego: int, other: int, prediction: Any, plan: Any, agents: dict[int, Any] | None = None
) -> tuple[HumanInput, RobotPlan]:
    """HumanInput/RobotPlan from the wire ``Prediction`` of ``other`` and ``Plan`` of ``ego``.

    The current speed, heading and position come from the frame (they are measured; the
    prediction's first sample is a model output). Raises ``ValueError`` if a car is not in the frame.
    ``agents``: the frame's agents by track id, when the caller has it (one dict per frame).
    """
    if agents is None:
        agents = {a.track_id: a for a in frame.agents}
    if other not in agents or ego not in agents:
        raise ValueError(f"pair ({ego}, {other}) is not in frame {frame.seq}")
    h, r = agents[other], agents[ego]
    human = HumanInput(
        np.asarray(prediction.path_xy),
        np.asarray(prediction.speed_mps),
        tuple(prediction.a_bound_mps2),
        tuple(prediction.omega_bound_radps),
        v0_mps=float(h.v_mps),
        heading_rad=float(h.psi_rad),
        position_xy=(float(h.x_m), float(h.y_m)),
    )
    robot = RobotPlan(
        np.asarray(plan.times_s),
        np.asarray(plan.path_xy),
        np.asarray(plan.speed_mps),
        heading_rad=float(r.psi_rad),
    )
    return human, robot


class NegotiationStage:
    """Frames, predictions and plans in, ``NegotiationResult`` messages out.

    What the Zenoh service runs and what the in-process pipeline calls
    (``services.pipeline.NegotiationStage`` protocol), so both negotiate identically. Feed it every
    frame (``step`` with no pairs still records the speeds); pairs keep their belief across frames.
    A pair whose prediction or plan is missing gets a degraded result saying so (no entries: the
    arbiter falls back to the prediction-based BRT).
    """

    def __init__(self, model: NegotiationModel, run: str = "inprocess", max_pairs: int = 100_000) -> None:
        self.model = model
        self.run = run
        self.history = SpeedHistory(keep_s=model.horizon_s + 1.0)
        self.pairs: collections.OrderedDict[tuple[str, int, int], PairNegotiation] = collections.OrderedDict()
        self.max_pairs = max_pairs
        self.counts = {"steps": 0, "degraded": 0, "updates": 0}

    @classmethod
    def from_config(cls, cfg: Config, run: str = "inprocess") -> NegotiationStage:
        return cls(NegotiationModel(cfg), run)

    def pair_state(self, log: str, ego: int, other: int) -> PairNegotiation:
        key = (log, int(ego), int(other))
        st = self.pairs.get(key)
        if st is None:
            st = self.pairs[key] = self.model.new_pair()
            while len(self.pairs) > self.max_pairs:
                self.pairs.popitem(last=False)
        else:
            self.pairs.move_to_end(key)
        return st

    def observe(self, frame: Any) -> None:
        self.history.add_frame(frame)

    def end_log(self, log: str, run: str = "") -> None:
        """A log ended: forget its speeds and pairs (``log``/``run`` as in the frames)."""
        lk = run_log_key(run, log)
        self.history.drop_log(lk)
        for key in [k for k in self.pairs if k[0] == lk]:
            del self.pairs[key]

    def negotiate(
        self, frame: Any, pairs: Sequence[tuple[int, int]], predictions: Any, plans: Any
    ) -> dict[tuple[int, int], tuple[NegotiationOut, Any]]:
        """(NegotiationOut, NegotiationResult) per pair; the frame must have been observed.

        What depends on one car is built once per frame: the agents by id, each other car's
        observations and ``HumanInput`` (one object, so the game shares its rollouts at once)."""
        entries: list[tuple[Any, ...]] = []
        keys_ = self._entries(frame, pairs, predictions, plans, entries)
        return self._results(frame, keys_, self.model.step_sequence(entries))

    def _entries(
        self, frame: Any, pairs: Sequence[tuple[int, int]], predictions: Any, plans: Any, entries: list
    ) -> list[tuple[int, int, bool]]:
        """Append the frame's pair-steps to ``entries`` (``step_sequence``'s form: a missing input
        is a step degraded in its place); the (ego, other, degraded already) of each, in order. A
        pair listed twice in a frame is stepped once, where it was first listed."""
        keys_: list[tuple[int, int, bool]] = []
        at: dict[tuple[int, int], int] = {}
        agents = {a.track_id: a for a in frame.agents}
        humans: dict[int, HumanInput] = {}
        robots: dict[int, RobotPlan] = {}
        observations: dict[int, Observation] = {}
        lk = log_key(frame)
        ts = int(frame.timestamp_ms)
        for ego, other in pairs:
            ego, other = int(ego), int(other)
            pair = self.pair_state(lk, ego, other)
            if (ego, other) in at:  # as the dict of results did: the last computation wins, once
                continue
            at[(ego, other)] = len(keys_)
            pred, plan = predictions.get(other), plans.get(ego)
            if pred is None or plan is None:
                missing = "prediction of the other car" if pred is None else "plan of the ego"
                keys_.append((ego, other, True))
                entries.append((pair, f"no {missing} for this step"))
                continue
            try:
                human, robot = inputs_from_messages(frame, ego, other, pred, plan, agents)
            except (ValueError, TypeError, AttributeError) as exc:
                keys_.append((ego, other, True))
                entries.append((pair, f"bad input: {exc}"))
                continue
            keys_.append((ego, other, False))
            human = humans.setdefault(other, human)
            robot = robots.setdefault(ego, robot)
            obs = observations.get(other)
            if obs is None:
                obs = observations[other] = self.history.observation(lk, other, ts, self.model.horizon_s)
            entries.append((pair, ts, human, robot, obs))
        return keys_

    def _results(
        self, frame: Any, keys_: Sequence[tuple[int, int, bool]], outs: Sequence[NegotiationOut]
    ) -> dict[tuple[int, int], tuple[NegotiationOut, Any]]:
        """The results by pair: those degraded for a missing input first, then the others (each in
        the frame's order), the dict's order since the stage had it."""
        out: dict[tuple[int, int], tuple[NegotiationOut, Any]] = {}
        ordered = [j for j, k in enumerate(keys_) if k[2]] + [j for j, k in enumerate(keys_) if not k[2]]
        for j in ordered:
            ego, other, _ = keys_[j]
            res = outs[j]
            self.counts["steps"] += 1
            self.counts["degraded"] += bool(res.degraded)
            self.counts["updates"] += bool(res.updated)
            out[(ego, other)] = (
                res,
                res.to_message(frame.run, frame.log, ego, other, frame.seq, frame.timestamp_ms),
            )
        return out

    def step_many(
        self, items: Sequence[tuple[Any, Sequence[tuple[int, int]], Any, Any]]
    ) -> list[dict[tuple[int, int], Any]]:
        """``step`` of many frames at once: ``items`` = ``(frame, pairs, predictions, plans)`` in
        order (frames of several logs, or consecutive frames of one log); per item the dict that
        ``step`` returns, identical to calling ``step`` on each in order. The games of all items are
        one kernel call and Algorithm 1 one vectorised selection; the speeds, beliefs and checks
        run in order (each frame is observed before its pairs' observations are read)."""
        entries: list[tuple[Any, ...]] = []
        spans: list[tuple[Any, list[tuple[int, int, bool]], int]] = []
        for frame, pairs, predictions, plans in items:
            self.observe(frame)
            start = len(entries)
            keys_ = self._entries(frame, pairs, predictions, plans, entries) if pairs else []
            spans.append((frame, keys_, start))
        outs = self.model.step_sequence(entries) if entries else []
        result: list[dict[tuple[int, int], Any]] = []
        for frame, keys_, start in spans:
            if not keys_:
                result.append({})
                continue
            done = self._results(frame, keys_, outs[start : start + len(keys_)])
            result.append({k: msg for k, (_, msg) in done.items()})
        return result

    def step(
        self, frame: Any, pairs: Sequence[tuple[int, int]], predictions: Any, plans: Any
    ) -> dict[tuple[int, int], Any]:
        """The pipeline's protocol: observe the frame, then one ``NegotiationResult`` per pair."""
        self.observe(frame)
        if not pairs:
            return {}
        return {k: msg for k, (_, msg) in self.negotiate(frame, pairs, predictions, plans).items()}
