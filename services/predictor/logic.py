"""The predictor's pure logic: load the shipped (or a given) model and predict batches.

Stable API (the arbiter, the in-process pipeline and the Zenoh service call only this)::

    pred = Predictor.load(weights=None, cfg=None)       # shipped weights + their margins
    h = history_from_track(track, t_now_ms, history_s=cfg.predictor.history_s, dt_s=cfg.predictor.dt_s)
    outs = pred.predict([h, ...], lane_map=None)        # list[PredictionOut], same order

A :class:`PredictionOut` holds the most-likely trajectory at ``times_s`` = 0, dt, …, horizon_s
(``path_xy[0]`` is the current position), its speed profile, the widened bounds ``D_a`` and
``D_omega`` (Frenet frame of the path), the model and margin versions, whether map features were
used, and ``degraded``: empty when the bound comes from the model, otherwise why it is the full
physical bound (short or non-finite history, stationary, reversing, not a car, off map, …).
``reference_path(...)`` turns the path into the Frenet reference (smoothed, extended to cover the
horizon); it takes only message fields, so a consumer of a ``Prediction`` message gets the same.
"""

from __future__ import annotations

import json
import logging
import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from nabrt.common.config import Config, load_config
from nabrt.common.identity import run_log_key
from nabrt.services.predictor.features import (
    History,
    Inputs,
    encode_histories,
    from_agent_frame,
    history_from_states,
    history_from_track,
    smooth_kinematics,
    wrap_angle,
)
from nabrt.services.predictor.margins import ConditionalMargins, Conditions, Margins, full_bound, widen

__all__ = [
    "Predictor",
    "PredictionOut",
    "PredictionStage",
    "TrackBuffer",
    "reference_path",
    "monotone_path",
    "monotone_paths",
    "lane_maps_for_logs",
    "to_message",
    "history_from_states",
    "history_from_track",
    "DEFAULT_WEIGHTS",
    "WeightsError",
]

log = logging.getLogger(__name__)

DEFAULT_WEIGHTS = Path(__file__).resolve().parent / "weights" / "model.safetensors"


#: torch's CPU matmul (MKL) takes another kernel for a batch of fewer rows, whose results differ in
#: the last bits from the same rows in a larger batch (measured: N <= 5 differs, every N >= 6 up to
#: 3,000 is the same). The forward pads a smaller batch with zero rows to this many, so an agent's
#: prediction does not depend on which other agents (frames, logs) share its batch.
MODEL_INVARIANT_ROWS = 16


def _pad_rows(a: np.ndarray, rows: int) -> np.ndarray:
    out = np.zeros((rows,) + a.shape[1:], dtype=a.dtype)
    out[: a.shape[0]] = a
    return out


class WeightsError(ValueError):
    """A weights file is missing, malformed or does not match the configuration."""


@dataclass(frozen=True, eq=False)
class PredictionOut:
    """One agent's prediction (map frame; seconds, metres, m/s, m/s^2, rad/s)."""

    track_id: int
    t_now_ms: int
    times_s: np.ndarray  # (T+1,) 0 … horizon_s
    path_xy: np.ndarray  # (T+1, 2) most-likely positions, path_xy[0] = current position
    speed_mps: np.ndarray  # (T+1,) >= 0
    a_bound_mps2: tuple[float, float]
    omega_bound_radps: tuple[float, float]
    model_version: str
    margin_version: str
    used_map: bool
    degraded: str
    mode_probs: np.ndarray  # (K,) probabilities of the modes (most likely first is not implied)
    modes_xy: np.ndarray  # (K, T, 2) every mode's future positions
    heading_rad: float = 0.0  # the agent's current heading (the path's initial direction)


def reference_path(
    path_xy: np.ndarray,
    speed_mps: np.ndarray,
    a_hi_mps2: float,
    horizon_s: float,
    v_max_mps: float = 18.0,
    min_length_m: float = 5.0,
    spacing_m: float = 1.0,
) -> np.ndarray:
    """The Frenet reference of a prediction: the path smoothed and extended so that it covers the
    distance the agent could travel within ``horizon_s`` under the bound (plus ``min_length_m``).

    Smoothing: points closer than ``spacing_m / 4`` are merged and a 3-point moving average is
    applied; extension: a straight line along the last direction of travel. Returns (M, 2) with
    M >= 2 and strictly positive segment lengths, even for a stationary prediction.
    """
    p = np.asarray(path_xy, dtype=np.float64)
    v0 = float(speed_mps[0]) if len(speed_mps) else 0.0
    reach = min(v_max_mps * horizon_s, v0 * horizon_s + 0.5 * max(a_hi_mps2, 0.0) * horizon_s**2)
    need = max(reach, 0.0) + min_length_m
    keep = [p[0]]
    for q in p[1:]:
        if np.hypot(*(q - keep[-1])) >= spacing_m / 4:
            keep.append(q)
    pts = np.array(keep)
    if len(pts) >= 3:
        sm = pts.copy()
        sm[1:-1] = (pts[:-2] + pts[1:-1] + pts[2:]) / 3.0
        pts = sm
    if len(pts) >= 2:
        d = pts[-1] - pts[-2]
        direction = d / max(np.hypot(*d), 1e-9)
    else:
        direction = None
    seg = np.hypot(*np.diff(pts, axis=0).T) if len(pts) >= 2 else np.zeros(0)
    length = float(seg.sum())
    if direction is None:
        # a stationary prediction: the heading of the path is unknown here; the caller's
        # heading is not in the message, so use the x axis of the first point's frame
        direction = np.array([1.0, 0.0])
    extra = max(need - length, spacing_m)
    n_ext = max(1, int(math.ceil(extra / spacing_m)))
    ext = pts[-1] + direction[None, :] * (np.arange(1, n_ext + 1)[:, None] * (extra / n_ext))
    return np.vstack([pts, ext])


class Predictor:
    """A loaded model with its margins, ready for batched prediction (thread-compatible, no state
    between calls)."""

    def __init__(
        self, net: Any, card: dict, margins: Margins, cfg: Config, margins_map: Margins | None = None
    ) -> None:
        self.net = net
        self.card = card
        self.margins = margins  # for predictions without map features
        self.margins_map = margins_map or margins  # for predictions with map features
        self.cfg = cfg
        self.model_version = str(card.get("model_version", "unknown"))
        self.calibration: Any = None  # calibration.CalibrationSet of the weights file, if it has one
        self.margin_version = margins.version
        self.conditional: ConditionalMargins | None = None  # set by set_calibration
        spec = net.spec
        self.history_steps = spec.history_steps
        self.horizon_steps = spec.horizon_steps
        self.dt_s = spec.dt_s

    # ------------------------------------------------------------------ loading
    @classmethod
    def load(cls, weights: str | Path | None = None, cfg: Config | None = None) -> Predictor:
        """Weights from ``weights``, else ``cfg.predictor.weights``, else the shipped model.

        The margins are re-derived from the validation errors stored in the file at
        ``cfg.predictor.margin_percentile`` (so a different percentile needs no retraining), one set
        for predictions without map features and one for predictions with them.
        Raises :class:`WeightsError` when the file is missing, malformed, or its history, horizon
        or time step differ from the configuration.
        """
        from safetensors import safe_open
        from safetensors.torch import load_file

        from nabrt.services.predictor.margins import margins_from_errors
        from nabrt.services.predictor.model import ModelSpec, TrajectoryNet

        cfg = cfg or load_config()
        path = Path(weights or cfg.predictor.weights or DEFAULT_WEIGHTS).expanduser()
        if not path.is_file():
            raise WeightsError(f"predictor weights not found: {path}")
        try:
            with safe_open(str(path), framework="pt") as fh:
                meta = fh.metadata() or {}
            card = json.loads(meta["card"])
            state = load_file(str(path))
        except Exception as exc:  # safetensors raises several types for a bad file
            raise WeightsError(f"{path}: not a predictor safetensors file ({exc})") from exc
        errs = {k: state.pop(k) for k in list(state) if k.startswith("margin_errors.")}
        calib_t = {k: state.pop(k) for k in list(state) if k.startswith("calib.")}
        spec_d = dict(card["spec"])
        spec_d.setdefault("output", "residual")  # files written before the kinematic output
        spec = ModelSpec(**spec_d)
        want = (
            int(round(cfg.predictor.history_s / cfg.predictor.dt_s)) + 1,
            int(round(cfg.predictor.horizon_s / cfg.predictor.dt_s)),
            cfg.predictor.dt_s,
        )
        have = (spec.history_steps, spec.horizon_steps, spec.dt_s)
        if want[0] != have[0] or want[1] != have[1] or abs(want[2] - have[2]) > 1e-9:
            raise WeightsError(
                f"{path}: trained for history {have[0]} steps, horizon {have[1]} steps, "
                f"dt {have[2]} s; the configuration asks for {want} — retrain with "
                "`nabrt predictor train` or use matching predictor.* settings"
            )
        net = TrajectoryNet(spec)
        try:
            net.load_state_dict(state, strict=True)
        except RuntimeError as exc:
            raise WeightsError(f"{path}: weights do not fit the model: {exc}") from exc
        net.eval()
        p = cfg.predictor.margin_percentile
        if "margin_errors.a" in errs and "margin_errors.omega" in errs:
            margins = margins_from_errors(
                errs["margin_errors.a"].numpy(), errs["margin_errors.omega"].numpy(), p
            )
        else:
            margins = Margins.from_dict(card["margins"])
        margins_map = None
        if "margin_errors.map_a" in errs and "margin_errors.map_omega" in errs:
            margins_map = margins_from_errors(
                errs["margin_errors.map_a"].numpy(), errs["margin_errors.map_omega"].numpy(), p
            )
        out = cls(net, card, margins, cfg, margins_map)
        if calib_t:
            from nabrt.services.predictor.calibration import CalibrationSet

            try:
                out.calibration = CalibrationSet.from_tensors(calib_t, meta)
            except (ValueError, KeyError) as exc:
                raise WeightsError(f"{path}: malformed calibration set ({exc})") from exc
        cs = getattr(out, "calibration", None)
        if cs is not None:
            try:
                out.set_calibration(cs)
            except ValueError as exc:
                raise WeightsError(f"{path}: conditional margins cannot be fitted: {exc}") from exc
        return out

    def set_calibration(self, calibration: Any) -> None:
        """Bound every later prediction by conditional conformal margins fitted on ``calibration`` (a
        held-out ``CalibrationSet``) at ``predictor.coverage_target`` over the BRT horizon
        (``grid.horizon_s``: the bound must hold for as long as the BRTs assume it, no longer)."""
        from nabrt.services.predictor.margins import fit_conditional_margins

        if abs(float(calibration.dt_s) - self.dt_s) > 1e-9:
            raise ValueError(f"calibration time step {calibration.dt_s} s, the model's {self.dt_s} s")
        pc = self.cfg.predictor
        steps = min(int(round(self.cfg.grid.horizon_s / self.dt_s)), self.horizon_steps)
        self.conditional = fit_conditional_margins(
            calibration,
            pc.coverage_target,
            steps * self.dt_s,
            pc.margin_min_samples,
            tuple(pc.speed_bands_mps),
            over=pc.coverage_over,
        )
        self.margin_version = self.conditional.version

    def conditions(self, inputs: Inputs, modes_xy: np.ndarray) -> Conditions:
        """What the conditional margins condition on, for a batch: current speed, map use, observed
        history (from the first valid sample, as the calibration set counts it) and mode spread at 2 s."""
        valid = inputs.hist[:, :, 5] > 0.5
        first = np.where(valid.any(1), valid.argmax(1), valid.shape[1] - 1)
        hist_s = (valid.shape[1] - 1 - first) * self.dt_s
        step = min(self.horizon_steps, int(round(2.0 / self.dt_s))) - 1
        from nabrt.services.predictor.calibration import mode_spread_at

        spread = mode_spread_at(modes_xy, step)  # as the calibration set measures it
        return Conditions(
            np.asarray(inputs.v0, np.float64),
            np.asarray(inputs.map_flag > 0, bool),
            hist_s.astype(np.float64),
            np.asarray(spread, np.float64),
        )

    def bounds(
        self, accel_mps2: np.ndarray, used_map: np.ndarray, conditions: Conditions | None = None
    ) -> tuple[np.ndarray, np.ndarray, list[str]]:
        """Widened (N, 2) D_a and D_omega of (N, T+1) predicted accelerations (t = 0 … horizon), and
        the margin version per row.

        With conditional margins (``set_calibration``) and ``conditions``: each row's cell's margins
        over the BRT horizon, version ``"<margins>:<cell>"``; a row without a cell gets the full bound
        and version ``"<margins>:full"``. Otherwise the global margins of its kind (with or without map
        features) over the model's whole horizon.
        """
        lim = self.cfg.limits
        if self.conditional is not None and conditions is not None:
            cm = self.conditional
            d_a, d_om, cells = cm.bounds(
                np.asarray(accel_mps2, np.float64)[:, 1:], conditions, lim.a_h_mps2, lim.omega_h_max_radps
            )
            version = self.margin_version  # the content hash, taken once (it hashes every cell)
            return d_a, d_om, [f"{version}:{c or 'full'}" for c in cells]
        d_a, d_om = widen(accel_mps2, self.margins, lim.a_h_mps2, lim.omega_h_max_radps)
        versions = [self.margins.version] * len(d_a)
        m = np.asarray(used_map, bool)
        if m.any() and self.margins_map is not self.margins:
            a2, o2 = widen(accel_mps2[m], self.margins_map, lim.a_h_mps2, lim.omega_h_max_radps)
            d_a[m], d_om[m] = a2, o2
            for i in np.nonzero(m)[0]:
                versions[i] = self.margins_map.version
        return d_a, d_om, versions

    # ------------------------------------------------------------------ prediction
    def run_model(self, inputs: Inputs) -> tuple[np.ndarray, np.ndarray]:
        """Raw forward pass: (N, K, T, 2) agent-frame mode positions and (N, K) probabilities."""
        import torch

        if inputs.hist.shape[0] == 0:
            k, t = self.net.spec.n_modes, self.horizon_steps
            return np.zeros((0, k, t, 2), np.float32), np.zeros((0, k), np.float32)
        n = inputs.hist.shape[0]
        arrays = [inputs.hist, inputs.lanes, inputs.lane_valid, inputs.map_flag]
        if n < MODEL_INVARIANT_ROWS:  # see MODEL_INVARIANT_ROWS: zero rows, cut off below
            arrays = [_pad_rows(a, MODEL_INVARIANT_ROWS) for a in arrays]
        with torch.inference_mode():
            modes, logits = self.net(*(torch.from_numpy(np.ascontiguousarray(a)) for a in arrays))
            probs = torch.softmax(logits, dim=-1)
        return modes.numpy()[:n], probs.numpy()[:n]

    def most_likely_xy(self, inputs: Inputs) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Most-likely future positions in the map frame (N, T, 2), all modes (N, K, T, 2), probs."""
        modes, probs = self.run_model(inputs)
        n = modes.shape[0]
        best = probs.argmax(axis=1) if n else np.zeros(0, int)
        ml = modes[np.arange(n), best]
        x, y = from_agent_frame(
            ml[..., 0].astype(np.float64),
            ml[..., 1].astype(np.float64),
            inputs.anchor[:, 0],
            inputs.anchor[:, 1],
            inputs.anchor[:, 2],
        )
        mx, my = from_agent_frame(
            modes[..., 0].astype(np.float64),
            modes[..., 1].astype(np.float64),
            inputs.anchor[:, None, 0],
            inputs.anchor[:, None, 1],
            inputs.anchor[:, None, 2],
        )
        return np.stack([x, y], -1), np.stack([mx, my], -1), probs

    def kinematics(self, inputs: Inputs, future_xy: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Speed, acceleration and heading rate (N, T+1) at t = 0 … horizon of predicted positions,
        differentiated together with the history (the same filter as the recorded truth)."""
        xy = np.concatenate([inputs.hist_xy_map, future_xy], axis=1)
        speed, accel, omega = smooth_kinematics(xy[..., 0], xy[..., 1], self.dt_s)
        h = inputs.hist_xy_map.shape[1] - 1
        return speed[:, h:], accel[:, h:], omega[:, h:]

    def predict(
        self, histories: Sequence[History], lane_map: Any = None, *, lane_maps: Sequence[Any] | None = None
    ) -> list[PredictionOut]:
        """Batched prediction; never raises for bad histories (they come back degraded).

        ``lane_map`` serves every history; ``lane_maps`` (one map or ``None`` per history) lets one
        batch hold agents of different logs (each row is computed independently of the others).
        Raises ``ValueError`` only when a history's length does not match the model (a caller bug:
        build histories with this predictor's ``history_s`` and ``dt_s``).
        """
        if not histories:
            return []
        for i, h in enumerate(histories):
            if h.x.shape[0] != self.history_steps:
                raise ValueError(
                    f"history {i} has {h.x.shape[0]} samples; this model takes "
                    f"{self.history_steps} (history_s / dt_s + 1)"
                )
        inputs = encode_histories(histories, lane_map, lane_maps=lane_maps)
        future, modes, probs = self.most_likely_xy(inputs)
        speed, accel, _ = self.kinematics(inputs, future)
        lim = self.cfg.limits
        cond = self.conditions(inputs, modes) if self.conditional is not None else None
        valid = inputs.hist[:, :, 5] > 0.5
        first = np.where(valid.any(1), valid.argmax(1), valid.shape[1])
        gaps = valid.sum(1) < valid.shape[1] - first  # a missing sample after the first valid one
        d_a, d_om, versions = self.bounds(accel, inputs.map_flag > 0, cond)
        full_a, full_om = full_bound(lim.a_h_mps2, lim.omega_h_max_radps)
        times = np.arange(self.horizon_steps + 1) * self.dt_s
        paths = np.concatenate([inputs.anchor[:, None, :2], future], axis=1)
        bad_out = ~np.isfinite(paths).all(axis=(1, 2)) | ~np.isfinite(speed).all(axis=1)
        if bad_out.any():
            paths[bad_out] = np.nan_to_num(inputs.anchor[bad_out, None, :2])
            speed = speed.copy()
            speed[bad_out] = 0.0
        paths = monotone_paths(paths, np.nan_to_num(inputs.anchor[:, 2]))
        speeds = np.clip(speed, 0.0, lim.v_max_mps)
        outs: list[PredictionOut] = []
        for i, h in enumerate(histories):
            reason = inputs.reasons[i]
            if bad_out[i]:
                reason = (reason + "; " if reason else "") + "non-finite model output"
            if cond is not None:
                if reason and gaps[i]:
                    reason += "; gap inside the history"  # only a track's start is calibrated
                reason = _calibrated_reason(reason, bool(cond.used_map[i]), versions[i])
            path = paths[i]
            sp = speeds[i]
            if reason:
                a_b, om_b = full_a, full_om
                if cond is not None:
                    versions[i] = f"{self.margin_version}:full"
                log.debug("track %s at %d ms: full bound (%s)", h.track_id, h.t_now_ms, reason)
            else:
                a_b = (float(d_a[i, 0]), float(d_a[i, 1]))
                om_b = (float(d_om[i, 0]), float(d_om[i, 1]))
            outs.append(
                PredictionOut(
                    track_id=int(h.track_id),
                    t_now_ms=int(h.t_now_ms),
                    times_s=times.copy(),
                    path_xy=path,
                    speed_mps=sp,
                    a_bound_mps2=a_b,
                    omega_bound_radps=om_b,
                    model_version=self.model_version,
                    margin_version=versions[i],
                    used_map=bool(inputs.map_flag[i] > 0),
                    degraded=reason,
                    mode_probs=probs[i].copy(),
                    modes_xy=modes[i],
                    heading_rad=float(inputs.anchor[i, 2]),
                )
            )
        return outs

    def history(self, track: Any, t_now_ms: int) -> History:
        """:func:`history_from_track` with this predictor's history length and time step."""
        return history_from_track(
            track, t_now_ms, history_s=(self.history_steps - 1) * self.dt_s, dt_s=self.dt_s
        )


#: Reasons the conditional margins calibrate (a stopped car on a mapped lane, a new track); every
#: other reason (off map, reversing, implausible, not a car, gaps, non-finite output) keeps the full bound.
_CALIBRATED_REASONS = ("stationary", "short history")


def _calibrated_reason(reason: str, used_map: bool, version: str) -> str:
    """The degraded reason left once conditional margins apply ('' = the calibrated bound stands).

    A stopped car needs map features (its start-up is calibrated along its lane) and a cell must have
    been found (``version`` ends in ``:full`` otherwise); any other reason stays and the bound is full.
    """
    parts = [p.strip() for p in reason.split(";") if p.strip()]
    if any(not p.startswith(_CALIBRATED_REASONS) for p in parts):
        return reason
    cell = version.rsplit(":", 1)[-1]
    if cell == "full":
        why = "no calibrated condition (history too short or too few calibration samples)"
        return (reason + "; " if reason else "") + why
    stopped = cell.startswith(("v0|", "stopped|")) or any(p.startswith("stationary") for p in parts)
    if stopped and not used_map:
        return (reason + "; " if reason else "") + "stopped without map features"
    return ""


# ---------------------------------------------------------------------- streaming (service and pipeline)


def monotone_paths(paths_xy: np.ndarray, psi0_rad: np.ndarray, min_step_m: float = 0.02) -> np.ndarray:
    """Time-aligned paths (N, T, 2) made valid Frenet references, vectorised over N: the future
    points get a 3-point moving average, and a step shorter than ``min_step_m`` or turning back
    (negative along the previous direction) is replaced by a ``min_step_m`` step along the previous
    direction (initially the heading). A stationary prediction thus becomes a short segment along
    the car's heading, never a point."""
    p = np.asarray(paths_xy, dtype=np.float64).copy()
    n, t = p.shape[0], p.shape[1]
    if t >= 4:
        q = p.copy()
        q[:, 1:-1] = (p[:, :-2] + p[:, 1:-1] + p[:, 2:]) / 3.0
        p = q
    psi0 = np.asarray(psi0_rad, dtype=np.float64).reshape(n)
    direction = np.stack([np.cos(psi0), np.sin(psi0)], -1)
    return _monotone_steps(np.ascontiguousarray(p), direction, float(min_step_m))


def _monotone_steps_reference(p: np.ndarray, direction: np.ndarray, min_step_m: float) -> np.ndarray:
    """The step rule of :func:`monotone_paths` on smoothed paths (N, T, 2) from initial directions
    (N, 2), vectorised over N with numpy (the definition; ``_monotone_steps`` is it compiled)."""
    out = p.copy()
    t = p.shape[1]
    for k in range(1, t):
        d = p[:, k] - out[:, k - 1]
        dist = np.hypot(d[:, 0], d[:, 1])
        bad = (dist < min_step_m) | ((d * direction).sum(-1) < 0.0)
        step = np.where(bad[:, None], out[:, k - 1] + min_step_m * direction, p[:, k])
        out[:, k] = step
        new_dir = d / np.maximum(dist, 1e-12)[:, None]
        direction = np.where(bad[:, None], direction, new_dir)
    return out


def _compile_monotone() -> Any:
    """The step rule compiled (numba, disk cache): one pass instead of T numpy calls on tiny arrays
    (the same float operations in the same order, so the same bits; a test checks it)."""
    try:
        import numba
    except ImportError:  # pragma: no cover - numba is a dependency
        return _monotone_steps_reference

    def steps(p, direction, min_step_m):  # pragma: no cover - compiled
        n, t = p.shape[0], p.shape[1]
        out = p.copy()
        for i in range(n):
            c0, c1 = direction[i, 0], direction[i, 1]
            for k in range(1, t):
                d0 = p[i, k, 0] - out[i, k - 1, 0]
                d1 = p[i, k, 1] - out[i, k - 1, 1]
                dist = math.hypot(d0, d1)
                if dist < min_step_m or d0 * c0 + d1 * c1 < 0.0:
                    out[i, k, 0] = out[i, k - 1, 0] + min_step_m * c0
                    out[i, k, 1] = out[i, k - 1, 1] + min_step_m * c1
                else:
                    m = max(dist, 1e-12)
                    c0, c1 = d0 / m, d1 / m
        return out

    try:
        return numba.njit(cache=True, nogil=True)(steps)
    except RuntimeError:  # no writable cache directory: compile once per process
        return numba.njit(nogil=True)(steps)


_monotone_steps = _compile_monotone()


def monotone_path(path_xy: np.ndarray, psi0_rad: float, min_step_m: float = 0.02) -> np.ndarray:
    """:func:`monotone_paths` for one (T, 2) path."""
    return monotone_paths(np.asarray(path_xy, dtype=np.float64)[None], np.array([psi0_rad]), min_step_m)[0]


class TrackBuffer:
    """Recent samples of every (log, track) from streamed frames, for :func:`history_from_states`.

    A sample older than or as old as the track's latest is rejected (time going backwards) and
    counted; non-finite values are stored as NaN and surface as a degraded history. Samples older
    than ``keep_s`` before the newest of their log are dropped, and so are tracks not seen for that
    long.
    """

    def __init__(self, keep_s: float) -> None:
        self.keep_ms = keep_s * 1000.0
        self._data: dict[tuple[str, int], list[list[float]]] = {}
        self._type: dict[tuple[str, int], str] = {}
        self._latest: dict[str, int] = {}
        self.rejected = 0

    def add(
        self,
        log_name: str,
        track_id: int,
        t_ms: int,
        x: float,
        y: float,
        psi: float,
        v: float,
        agent_type: str = "car",
    ) -> bool:
        key = (log_name, int(track_id))
        rows = self._data.setdefault(key, [])
        if rows and t_ms <= rows[-1][0]:
            self.rejected += 1
            return False

        def num(a: Any) -> float:
            try:
                f = float(a)
            except (TypeError, ValueError):
                return float("nan")
            return f if math.isfinite(f) else float("nan")

        rows.append([float(t_ms), num(x), num(y), num(psi), num(v)])
        self._type[key] = str(agent_type)
        if t_ms > self._latest.get(log_name, -1):
            self._latest[log_name] = int(t_ms)
        while rows and rows[0][0] < t_ms - self.keep_ms:
            rows.pop(0)
        return True

    def add_frame(self, frame: Any, key: str | None = None) -> None:
        """Every agent of a ``Frame`` message (or any object with ``log``, ``timestamp_ms``, ``agents``),
        buffered under ``key`` (default: the frame's log name)."""
        name = frame.log if key is None else key
        for a in frame.agents:
            self.add(
                name, a.track_id, int(frame.timestamp_ms), a.x_m, a.y_m, a.psi_rad, a.v_mps, a.agent_type
            )
        self.prune(name)

    def prune(self, log_name: str) -> None:
        latest = self._latest.get(log_name)
        if latest is None:
            return
        stale = [
            k
            for k, rows in self._data.items()
            if k[0] == log_name and (not rows or rows[-1][0] < latest - self.keep_ms)
        ]
        for k in stale:
            del self._data[k]
            self._type.pop(k, None)

    def drop_log(self, log_name: str) -> None:
        for k in [k for k in self._data if k[0] == log_name]:
            del self._data[k]
            self._type.pop(k, None)
        self._latest.pop(log_name, None)

    def history(self, log_name: str, track_id: int, t_now_ms: int, history_s: float, dt_s: float) -> History:
        key = (log_name, int(track_id))
        rows = np.asarray(self._data.get(key, []), dtype=np.float64).reshape(-1, 5)
        return history_from_states(
            rows[:, 0],
            rows[:, 1],
            rows[:, 2],
            rows[:, 3],
            rows[:, 4],
            t_now_ms=int(t_now_ms),
            history_s=history_s,
            dt_s=dt_s,
            track_id=int(track_id),
            agent_type=self._type.get(key, "car"),
        )

    def histories(
        self, log_name: str, track_ids: Sequence[int], t_now_ms: int, history_s: float, dt_s: float
    ) -> list[History]:
        """:meth:`history` of several tracks at one time, with one resampling pass for all.

        The same histories (value for value): a track's buffered samples always have finite,
        strictly increasing times (``add`` rejects the rest), so only ``history_from_states``' grid
        step is left, here compiled over every track at once; a track without samples, or whose
        times are not so (never from ``add``), goes through :meth:`history` itself."""
        if _grid_gather is None or len(track_ids) < 2:
            return [self.history(log_name, t, t_now_ms, history_s, dt_s) for t in track_ids]
        n_steps = int(round(history_s / dt_s))
        dt_ms = dt_s * 1000.0
        grid = int(t_now_ms) - dt_ms * np.arange(n_steps, -1, -1)
        fast: list[int] = []
        flat: list[list[float]] = []
        offs = [0]
        for i, t in enumerate(track_ids):
            rows = self._data.get((log_name, int(t)))
            if rows:
                fast.append(i)
                flat.extend(rows)
                offs.append(len(flat))
        out: list[History | None] = [None] * len(track_ids)
        if fast:
            a = np.asarray(flat, dtype=np.float64).reshape(-1, 5)
            off = np.asarray(offs, dtype=np.int64)
            tt = np.ascontiguousarray(a[:, 0])
            inc = np.ones(tt.shape[0], dtype=bool)
            inc[1:] = np.diff(tt) > 0
            inc[off[:-1]] = True  # a track's first sample starts its own sequence
            if np.isfinite(tt).all() and inc.all():
                best, hit = _grid_gather(tt, off, grid, dt_ms / 4.0)
                cols = [np.where(hit, a[best, c], np.nan) for c in (1, 2, 3, 4)]
                psi = wrap_angle(cols[2])
                for j, i in enumerate(fast):
                    key = (log_name, int(track_ids[i]))
                    out[i] = History(
                        int(t_now_ms),
                        dt_s,
                        cols[0][j],
                        cols[1][j],
                        psi[j],
                        cols[3][j],
                        int(track_ids[i]),
                        self._type.get(key, "car"),
                        "",
                    )
        return [
            h if h is not None else self.history(log_name, t, t_now_ms, history_s, dt_s)
            for h, t in zip(out, track_ids)
        ]

    def __len__(self) -> int:
        return len(self._data)


def _compile_grid_gather() -> Any:
    """``history_from_states``' nearest-sample choice on the history grid for many tracks (numba):
    per track (samples ``t[off[i]:off[i+1]]``, increasing) and grid time ``g``, the index of the
    sample chosen (``searchsorted`` left, then the nearer of the two neighbours, ties to the
    earlier) and whether it lies within ``tol`` of ``g``; ``None`` where numba is missing."""
    try:
        import numba
    except ImportError:  # pragma: no cover - numba is a dependency
        return None

    def gather(t, off, grid, tol):  # pragma: no cover - compiled
        b, k = off.shape[0] - 1, grid.shape[0]
        best = np.empty((b, k), np.int64)
        hit = np.empty((b, k), np.bool_)
        for i in range(b):
            lo, size = off[i], off[i + 1] - off[i]
            for q in range(k):
                g = grid[q]
                a, e = 0, size
                while a < e:  # searchsorted(t, g, side="left")
                    mid = (a + e) // 2
                    if t[lo + mid] < g:
                        a = mid + 1
                    else:
                        e = mid
                idx = min(max(a, 1), max(size - 1, 1))
                j2 = min(idx, size - 1)
                bb = idx - 1 if abs(t[lo + idx - 1] - g) <= abs(t[lo + j2] - g) else j2
                best[i, q] = lo + bb
                hit[i, q] = abs(t[lo + bb] - g) <= tol
        return best, hit

    try:
        return numba.njit(cache=True, nogil=True)(gather)
    except RuntimeError:  # no writable cache directory: compile once per process
        return numba.njit(nogil=True)(gather)


_grid_gather = _compile_grid_gather()


def to_message(out: PredictionOut, run: str, log_name: str, seq: int, timestamp_ms: int) -> Any:
    """The wire ``Prediction`` of one :class:`PredictionOut` (its path is already Frenet-valid)."""
    from nabrt.common.messages import Prediction

    path = np.asarray(out.path_xy, np.float64)
    return Prediction(
        run=run,
        log=log_name,
        track_id=int(out.track_id),
        seq=int(seq),
        timestamp_ms=int(timestamp_ms),
        times_s=np.asarray(out.times_s, np.float64),
        path_xy=path,
        speed_mps=np.asarray(out.speed_mps, np.float64),
        a_bound_mps2=out.a_bound_mps2,
        omega_bound_radps=out.omega_bound_radps,
        model_version=out.model_version[:64],
        margin_version=out.margin_version[:64],
        used_map=bool(out.used_map),
        degraded=out.degraded,
    )


class PredictionStage:
    """Frames in, ``Prediction`` messages out: what the Zenoh service runs and what the in-process
    pipeline calls (``services.pipeline.PredictionStage`` protocol), so both predict identically.

    ``lane_maps`` maps a log name to its ``LaneMap`` (or is one ``LaneMap`` for every log, or None).
    Samples are buffered per (run, log) (``identity.run_log_key``; a frame without a run counts as
    ``run``), so two runs of one log never mix. ``keep_s`` is how long samples are kept beyond the
    history (default 1 s); a caller that predicts for older frames (the service's takeover) keeps
    more.
    """

    def __init__(
        self, predictor: Predictor, lane_maps: Any = None, run: str = "inprocess", keep_s: float = 1.0
    ) -> None:
        self.predictor = predictor
        self.lane_maps = lane_maps
        self.run = run
        self.history_s = (predictor.history_steps - 1) * predictor.dt_s
        self.buffer = TrackBuffer(keep_s=self.history_s + keep_s)
        self.counts = {"predicted": 0, "degraded": 0, "batches": 0}

    @classmethod
    def from_config(cls, cfg: Config, lane_maps: Any = None, run: str = "inprocess") -> PredictionStage:
        return cls(Predictor.load(None, cfg), lane_maps, run)

    def _map_for(self, log_name: str) -> Any:
        m = self.lane_maps
        if m is None:
            return None
        if isinstance(m, dict):
            return m.get(log_name)
        return m

    def run_of(self, frame: Any) -> str:
        """The run a frame belongs to (``self.run`` for a frame without one)."""
        return getattr(frame, "run", self.run) or self.run

    def observe(self, frame: Any) -> int:
        """Buffer a frame's agents (every agent, so that a track's history is there when asked);
        returns how many samples were rejected (time going backwards)."""
        before = self.buffer.rejected
        self.buffer.add_frame(frame, key=run_log_key(self.run_of(frame), frame.log))
        return self.buffer.rejected - before

    def predict_frame(self, frame: Any, tracks: Sequence[int]) -> list[PredictionOut]:
        """The predictions of ``tracks`` at ``frame``'s time from the buffered samples, one batch
        (the frame must have been observed; it may be older than the latest one)."""
        key = run_log_key(self.run_of(frame), frame.log)
        t_now_ms = int(frame.timestamp_ms)
        hs = self.buffer.histories(key, list(tracks), t_now_ms, self.history_s, self.predictor.dt_s)
        outs = self.predictor.predict(hs, self._map_for(frame.log)) if hs else []
        self.counts["predicted"] += len(outs)
        self.counts["degraded"] += sum(1 for o in outs if o.degraded)
        self.counts["batches"] += 1 if outs else 0
        return outs

    def message(self, out: PredictionOut, frame: Any) -> Any:
        """The wire ``Prediction`` of ``out``, predicted at ``frame``."""
        return to_message(out, self.run_of(frame), frame.log, frame.seq, frame.timestamp_ms)

    def drop_log(self, run: str, log_name: str) -> None:
        """A log of a run ended: forget its samples."""
        self.buffer.drop_log(run_log_key(run, log_name))

    def step(self, frame: Any, tracks: Sequence[int]) -> dict[int, Any]:
        """Observe ``frame`` and return ``{track_id: Prediction}`` for the requested tracks present."""
        return self.step_many([(frame, tracks)])[0]

    def step_many(self, items: Sequence[tuple[Any, Sequence[int]]]) -> list[dict[int, Any]]:
        """:meth:`step` for each ``(frame, tracks)`` in order (frames of different logs, or consecutive
        frames of one log), with one model forward for all of them.

        Each item's histories are taken right after its frame is observed, so the result is what
        ``[step(f, t) for f, t in items]`` returns (the model's rows are computed independently).
        """
        hs: list[History] = []
        maps: list[Any] = []
        spans: list[tuple[int, int]] = []
        dt = self.predictor.dt_s
        for frame, tracks in items:
            self.observe(frame)
            present = {a.track_id for a in frame.agents}
            want = [int(t) for t in tracks if int(t) in present]
            key = run_log_key(self.run_of(frame), frame.log)
            t_now_ms = int(frame.timestamp_ms)
            lo = len(hs)
            hs.extend(self.buffer.histories(key, want, t_now_ms, self.history_s, dt))
            maps.extend([self._map_for(frame.log)] * len(want))
            spans.append((lo, len(hs)))
        if not hs:
            return [{} for _ in items]
        single = all(m is maps[0] for m in maps)
        if single:
            outs = self.predictor.predict(hs, maps[0])
        else:
            outs = self.predictor.predict(hs, lane_maps=maps)
        self.counts["predicted"] += len(outs)
        self.counts["degraded"] += sum(1 for o in outs if o.degraded)
        result: list[dict[int, Any]] = []
        for (frame, _), (lo, hi) in zip(items, spans):
            if hi > lo:
                self.counts["batches"] += 1
            result.append({o.track_id: self.message(o, frame) for o in outs[lo:hi]})
        return result


def lane_maps_from_config(cfg: Config) -> dict[str, Any] | None:
    """``predictor.maps_from``: the maps of every log under that dataset root (``None`` when unset).

    ``ValueError`` when the root holds no track files, so a mistyped path stops the service at start
    instead of silently predicting without map features."""
    root = str(cfg.predictor.maps_from)
    if not root:
        return None
    from nabrt.common.logs import shipped_logs

    paths = shipped_logs(root) if Path(root).is_dir() else []
    if not paths:
        raise ValueError(f"predictor.maps_from: no track files under {root!r}")
    return lane_maps_for_logs(paths)


def lane_maps_for_logs(paths: Sequence[str | Path]) -> dict[str, Any]:
    """``{frame log name: LaneMap}`` for track files whose map lies beside them
    (``common.maps.load_map_for_log``), keyed the way replay names a log in its frames, so that
    ``PredictionStage(predictor, lane_maps_for_logs(paths))`` and ``create_service(..., lane_maps=...)``
    use map features. Logs without a map (or whose map fails to load) are left out: predicted
    without map features, not degraded."""
    from nabrt.common.identity import log_name_of, safe_log_name
    from nabrt.common.maps import load_map_for_log

    out: dict[str, Any] = {}
    for p in paths:
        p = Path(p)
        try:
            m = load_map_for_log(p)
        except Exception as exc:  # a broken map means no map features for that log
            log.warning("map of %s not used: %s", p, exc)
            continue
        if m is not None:
            name = log_name_of(p)
            out[safe_log_name(name)] = m
            out[name] = m
    return out
