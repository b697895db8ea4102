"""Held-out prediction errors with the run-time context the margins may condition on.

A :class:`CalibrationSet` holds, for N windows the model never trained on (cross-fitted by
recording: each fold's model predicts only the recordings it left out), the longitudinal
acceleration error and the heading-rate error in the Frenet frame of the predicted path at every
step of the horizon, plus what the predictor knows when it runs: current speed, how much history
the track has, whether map features were used, and how far apart the model's modes are. The
margins (``predictor-margins``) fit conditional quantiles on it; training stores it in the weights
file under ``calib.*`` so margins can be re-derived without retraining.

Which windows: every car window, stopped ones included (start-up from standstill must be
calibrated), short histories (new tracks) and off-map ones; only windows whose input is reversing,
implausible or not a car are left out, since those always get the full bound.
"""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

__all__ = ["CalibrationSet", "collect_calibration", "EXCLUDED_REASONS", "mode_spread_at"]

#: Windows whose encoding carries one of these reasons always get the full bound: not calibrated.
EXCLUDED_REASONS = ("reversing", "implausible", "is not a car", "no finite state", "non-finite model output")

_ARRAYS = (
    "e_a",
    "e_omega",
    "a_pred",
    "a_true",
    "speed0_mps",
    "history_s",
    "used_map",
    "mode_spread_m",
    "recording",
)


#: Arrays stored as float16 by :meth:`CalibrationSet.to_tensors`.
_HALF = ("e_a", "e_omega", "a_pred")


@dataclass(frozen=True)
class CalibrationSet:
    """Held-out (by recording) prediction errors with what the model knew at run time."""

    e_a: (
        np.ndarray
    )  # (N, T) a_true - a_pred, longitudinal acceleration, step k at (k+1)*dt; NaN where unknown
    e_omega: np.ndarray  # (N, T) omega_true - kappa(s) v_true (Frenet frame); NaN where v_true < 1 m/s
    a_pred: np.ndarray  # (N, T) predicted longitudinal acceleration (most likely mode)
    a_true: np.ndarray  # (N, T)
    speed0_mps: np.ndarray  # (N,) current speed
    history_s: np.ndarray  # (N,) history available, less than the full history for new tracks
    used_map: np.ndarray  # (N,) bool
    mode_spread_m: np.ndarray  # (N,) largest distance between the modes' positions at 2 s
    recording: np.ndarray  # (N,) int index into recordings
    recordings: tuple[str, ...]
    dt_s: float

    def __post_init__(self) -> None:
        n, t = np.shape(self.e_a) if np.ndim(self.e_a) == 2 else (-1, -1)
        if n < 0:
            raise ValueError(f"e_a must be (N, T), got shape {np.shape(self.e_a)}")
        for name in ("e_omega", "a_pred", "a_true"):
            if np.shape(getattr(self, name)) != (n, t):
                raise ValueError(f"{name} has shape {np.shape(getattr(self, name))}, e_a {(n, t)}")
        for name in ("speed0_mps", "history_s", "used_map", "mode_spread_m", "recording"):
            if np.shape(getattr(self, name)) != (n,):
                raise ValueError(f"{name} has shape {np.shape(getattr(self, name))}, expected ({n},)")
        if n and (int(np.min(self.recording)) < 0 or int(np.max(self.recording)) >= len(self.recordings)):
            raise ValueError("recording indices out of range of recordings")
        if not (self.dt_s > 0):
            raise ValueError(f"dt_s must be positive, got {self.dt_s}")

    def __len__(self) -> int:
        return int(self.e_a.shape[0])

    @property
    def horizon_steps(self) -> int:
        return int(self.e_a.shape[1])

    def subset(self, mask: np.ndarray) -> CalibrationSet:
        """The rows where ``mask`` is true (recordings list unchanged)."""
        idx = np.nonzero(np.asarray(mask, bool))[0]
        return CalibrationSet(
            **{k: getattr(self, k)[idx] for k in _ARRAYS}, recordings=self.recordings, dt_s=self.dt_s
        )

    def meta(self, prefix: str = "calib.") -> dict[str, str]:
        """String metadata for a safetensors header (recordings and time step)."""
        return {f"{prefix}meta": json.dumps({"recordings": list(self.recordings), "dt_s": self.dt_s})}

    def to_tensors(self, prefix: str = "calib.") -> dict[str, np.ndarray]:
        """Flat named arrays for safetensors; :meth:`meta` carries the recordings. The (N, T) errors
        and predictions are float16 (resolution 0.004 m/s^2 at 8 m/s^2, far below the errors they
        describe) and ``a_true`` is left out (``a_pred + e_a``): the shipped file stays a few MB."""
        out: dict[str, np.ndarray] = {}
        for k in _ARRAYS:
            if k == "a_true":
                continue
            dt = np.float16 if k in _HALF else np.float32
            out[prefix + k] = np.ascontiguousarray(np.asarray(getattr(self, k), dtype=dt))
        return out

    @classmethod
    def from_tensors(
        cls, tensors: Mapping[str, Any], meta: Mapping[str, Any], prefix: str = "calib."
    ) -> CalibrationSet | None:
        """Inverse of :meth:`to_tensors`; ``None`` when the file has no calibration set. ``meta`` is
        either the safetensors metadata (with ``<prefix>meta`` JSON) or the decoded dict itself."""
        if prefix + "e_a" not in tensors:
            return None
        m: Any = meta.get(prefix + "meta", meta)
        if isinstance(m, str):
            m = json.loads(m)
        if "recordings" not in m or "dt_s" not in m:
            raise ValueError(f"calibration metadata lacks recordings/dt_s: {sorted(m)}")

        def arr(k: str) -> np.ndarray:
            v = tensors[prefix + k]
            return np.asarray(v.numpy() if hasattr(v, "numpy") else v)

        missing = [k for k in _ARRAYS if prefix + k not in tensors and k != "a_true"]
        if missing:
            raise ValueError(f"calibration tensors missing: {missing}")
        return cls(
            e_a=arr("e_a").astype(np.float64),
            e_omega=arr("e_omega").astype(np.float64),
            a_pred=arr("a_pred").astype(np.float64),
            a_true=(
                arr("a_true").astype(np.float64)
                if prefix + "a_true" in tensors
                else arr("a_pred").astype(np.float64) + arr("e_a").astype(np.float64)
            ),
            speed0_mps=arr("speed0_mps").astype(np.float64),
            history_s=arr("history_s").astype(np.float64),
            used_map=arr("used_map") > 0.5,
            mode_spread_m=arr("mode_spread_m").astype(np.float64),
            recording=np.rint(arr("recording")).astype(np.int64),
            recordings=tuple(str(r) for r in m["recordings"]),
            dt_s=float(m["dt_s"]),
        )

    @classmethod
    def concat(cls, sets: Sequence[CalibrationSet]) -> CalibrationSet:
        """One set from several (e.g. one per cross-validation fold); recordings are merged by name."""
        sets = list(sets)
        if not sets:
            raise ValueError("nothing to concatenate")
        dt = sets[0].dt_s
        t = sets[0].horizon_steps
        for s in sets[1:]:
            if abs(s.dt_s - dt) > 1e-9 or s.horizon_steps != t:
                raise ValueError("calibration sets differ in dt_s or horizon")
        names: list[str] = []
        for s in sets:
            names.extend(r for r in s.recordings if r not in names)
        index = {r: i for i, r in enumerate(names)}
        cols: dict[str, list[np.ndarray]] = {k: [] for k in _ARRAYS}
        for s in sets:
            remap = np.array([index[r] for r in s.recordings], dtype=np.int64)
            for k in _ARRAYS:
                v = getattr(s, k)
                cols[k].append(remap[v] if k == "recording" and len(v) else v)
        arrays = {k: np.concatenate(v) for k, v in cols.items()}
        arrays["used_map"] = arrays["used_map"].astype(bool)
        arrays["recording"] = arrays["recording"].astype(np.int64)
        return cls(**arrays, recordings=tuple(names), dt_s=dt)


def mode_spread_at(modes_xy: np.ndarray, step: int) -> np.ndarray:
    """(N,) largest distance between any two modes' positions at horizon ``step`` (0-based)."""
    p = np.asarray(modes_xy, dtype=np.float64)[:, :, step, :]  # (N, K, 2)
    d = np.linalg.norm(p[:, :, None, :] - p[:, None, :, :], axis=-1)
    return d.reshape(d.shape[0], -1).max(axis=1) if d.size else np.zeros(p.shape[0])


def _as_predictor(predictor_or_net: Any) -> Any:
    """The Predictor-like object (``most_likely_xy``, ``kinematics``, ``dt_s``) to collect errors of.

    A bare network is refused: wrap it in a ``Predictor`` first (``train.zero_predictor``), so that
    this module never imports the predictor's logic (which imports this one to load weights)."""
    if not hasattr(predictor_or_net, "most_likely_xy"):
        raise TypeError(
            f"collect_calibration needs a Predictor, got {type(predictor_or_net).__name__}; "
            "wrap a network with nabrt.services.predictor.train.zero_predictor"
        )
    return predictor_or_net


def collect_calibration(
    predictor_or_net: Any,
    windows: Any,
    maps: Mapping[str, Any] | None,
    recording_names: Sequence[str] | None = None,
    *,
    inputs: Any = None,
    chunk: int = 2048,
) -> CalibrationSet:
    """Errors of ``predictor_or_net`` (a ``Predictor``) on ``windows``
    (``dataset.Windows``; each window's recording is its ``log_name``), encoded with their log's map
    from ``maps`` (or given as ``inputs``). ``recording_names`` fixes the recordings list (and its
    order); by default the windows' log names in order of appearance."""
    from nabrt.services.predictor.evaluate import encode_windows, frenet_heading_rate_error
    from nabrt.services.predictor.features import subset_inputs

    pred = _as_predictor(predictor_or_net)
    if inputs is None:
        inputs = encode_windows(windows, maps)
    n_all = len(windows)
    if inputs.hist.shape[0] != n_all:
        raise ValueError(f"inputs have {inputs.hist.shape[0]} rows, windows {n_all}")
    names = list(recording_names) if recording_names is not None else list(dict.fromkeys(windows.log_name))
    index = {r: i for i, r in enumerate(names)}
    unknown = sorted({r for r in windows.log_name if r not in index})
    if unknown:
        raise ValueError(f"windows of recordings not in recording_names: {unknown[:3]}")
    keep = np.array([not any(x in r for x in EXCLUDED_REASONS) for r in inputs.reasons], dtype=bool)
    dt = float(pred.dt_s)
    t_steps = int(windows.future_xy.shape[1])
    step_2s = min(t_steps, int(round(2.0 / dt))) - 1
    parts: list[CalibrationSet] = []
    idx_all = np.nonzero(keep)[0]
    for start in range(0, len(idx_all), chunk):
        idx = idx_all[start : start + chunk]
        sub = subset_inputs(inputs, idx)
        future, modes, _ = pred.most_likely_xy(sub)
        speed_p, accel_p, omega_p = pred.kinematics(sub, future)
        path = np.concatenate([sub.anchor[:, None, :2], future], axis=1)
        true_xy = np.concatenate([sub.hist_xy_map[:, -1:, :], windows.future_xy[idx]], axis=1)
        tv, ta, to = windows.true_speed[idx], windows.true_accel[idx], windows.true_omega[idx]
        e_om = frenet_heading_rate_error(path, speed_p, omega_p, true_xy, tv, to)[:, 1:]
        e_om = np.where(tv[:, 1:] >= 1.0, e_om, np.nan)
        a_pred = accel_p[:, 1:]
        a_true = ta[:, 1:]
        e_a = a_true - a_pred
        valid = sub.hist[:, :, 5] > 0.5
        # history actually observed: from the first valid grid sample to now
        first = np.where(valid.any(1), valid.argmax(1), valid.shape[1] - 1)
        hist_s = (valid.shape[1] - 1 - first) * dt
        parts.append(
            CalibrationSet(
                e_a=e_a,
                e_omega=e_om,
                a_pred=a_pred,
                a_true=a_true,
                speed0_mps=np.asarray(sub.v0, np.float64),
                history_s=hist_s.astype(np.float64),
                used_map=np.asarray(sub.map_flag > 0, bool),
                mode_spread_m=mode_spread_at(modes, step_2s),
                recording=np.array([index[windows.log_name[i]] for i in idx], dtype=np.int64),
                recordings=tuple(names),
                dt_s=dt,
            )
        )
    if not parts:
        empty = np.zeros((0, t_steps))
        return CalibrationSet(
            empty,
            empty.copy(),
            empty.copy(),
            empty.copy(),
            np.zeros(0),
            np.zeros(0),
            np.zeros(0, bool),
            np.zeros(0),
            np.zeros(0, np.int64),
            tuple(names),
            dt,
        )
    return CalibrationSet.concat(parts) if len(parts) > 1 else parts[0]
