"""Displacement errors of the model against two physical baselines, and the bound's coverage.

- ``constant_velocity``: the current speed and heading held.
- ``constant_turn_rate``: CTRV — the current speed and heading rate held.
- ``model``: the most likely mode.

All three see the same thing: the last ``history_s`` of positions. The current speed, heading and
heading rate are causal estimates from them (a quadratic Savitzky–Golay fit over the history window,
evaluated at t0; features.encode_histories), not the log's v and psi, which ``common.logs`` may
smooth with samples after t0 (a centred window) — using those would let every predictor peek at the
future.

ADE@k s is the mean Euclidean error over the steps in (0, k] s, FDE@k s the error at k s, both
averaged over windows. ``bound_coverage`` is the fraction of true (smoothed) accelerations at
t0 … t0 + horizon inside the window's D_a as the predictor reports it — the full bound for degraded
windows, the widened model bound otherwise.
"""

from __future__ import annotations

import logging
from collections.abc import Mapping
from typing import Any

import numpy as np

from nabrt.services.predictor.dataset import Windows
from nabrt.services.predictor.features import Inputs, encode_histories, wrap_angle
from nabrt.services.predictor.margins import coverage, full_bound

__all__ = [
    "displacement_metrics",
    "baseline_cv",
    "baseline_ctrv",
    "evaluate_windows",
    "encode_windows",
    "EVAL_HORIZONS_S",
]

log = logging.getLogger(__name__)
EVAL_HORIZONS_S = (1, 2, 3)


def displacement_metrics(pred_xy: np.ndarray, true_xy: np.ndarray, dt_s: float) -> dict[str, float]:
    """``ade_1s, fde_1s, ade_2s, fde_2s, ade_3s, fde_3s`` (m) of (N, T, 2) against (N, T, 2)."""
    err = np.linalg.norm(pred_xy - true_xy, axis=-1)
    out: dict[str, float] = {}
    for k in EVAL_HORIZONS_S:
        n = int(round(k / dt_s))
        if n > err.shape[1]:
            continue
        out[f"ade_{k}s"] = float(err[:, :n].mean()) if err.size else float("nan")
        out[f"fde_{k}s"] = float(err[:, n - 1].mean()) if err.size else float("nan")
    return out


def baseline_cv(inputs: Inputs, steps: int, dt_s: float) -> np.ndarray:
    """Constant velocity from each agent's current state: (N, steps, 2) map frame."""
    t = np.arange(1, steps + 1) * dt_s
    x0, y0, psi0 = inputs.anchor[:, 0:1], inputs.anchor[:, 1:2], inputs.anchor[:, 2:3]
    v = inputs.v0[:, None]
    return np.stack([x0 + v * np.cos(psi0) * t, y0 + v * np.sin(psi0) * t], -1)


def baseline_ctrv(inputs: Inputs, steps: int, dt_s: float) -> np.ndarray:
    """Constant speed and turn rate (the causal heading rate at t0, ``inputs.omega0``)."""
    if inputs.omega0 is not None:
        omega = np.asarray(inputs.omega0, dtype=np.float64)
    else:  # heading change over the last 0.5 s of the history features
        k = int(round(0.5 / dt_s))
        dpsi = np.arctan2(inputs.hist[:, -1 - k, 3], inputs.hist[:, -1 - k, 2]).astype(np.float64)
        omega = wrap_angle(-dpsi) / 0.5
    t = np.arange(1, steps + 1) * dt_s
    x0, y0, psi0 = inputs.anchor[:, 0:1], inputs.anchor[:, 1:2], inputs.anchor[:, 2:3]
    v = inputs.v0[:, None]
    om = omega[:, None]
    straight = np.abs(om) < 1e-4
    om_safe = np.where(straight, 1.0, om)
    psi_t = psi0 + om * t
    x_turn = x0 + v / om_safe * (np.sin(psi_t) - np.sin(psi0))
    y_turn = y0 - v / om_safe * (np.cos(psi_t) - np.cos(psi0))
    x_str = x0 + v * np.cos(psi0) * t
    y_str = y0 + v * np.sin(psi0) * t
    return np.stack([np.where(straight, x_str, x_turn), np.where(straight, y_str, y_turn)], -1)


def frenet_heading_rate_error(
    path_xy: np.ndarray,
    speed_pred: np.ndarray,
    omega_pred: np.ndarray,
    true_xy: np.ndarray,
    true_speed: np.ndarray,
    true_omega: np.ndarray,
) -> np.ndarray:
    """The human's heading rate in the Frenet frame of the predicted path, (N, T+1).

    In that frame the nominal heading rate is 0; what is left is ``omega_true(t) - kappa(s(t)) *
    v_true(t)``, with ``s(t)`` the arc length of the true position projected onto the predicted path
    (a polyline through path_xy, straight beyond its ends, where kappa = 0) and ``kappa`` the path's
    curvature there (the predicted heading rate over the predicted speed, at least 1 m/s). Unlike a
    time-aligned ``omega_true - omega_pred`` this does not count a turn taken a little earlier or later
    along the same path as heading-rate error: the Frenet lookup does not see it either.
    """
    p = np.asarray(path_xy, dtype=np.float64)
    n, t1 = p.shape[0], p.shape[1]
    seg = p[:, 1:] - p[:, :-1]  # (N, T, 2)
    seg_len = np.hypot(seg[..., 0], seg[..., 1])
    cum = np.concatenate([np.zeros((n, 1)), np.cumsum(seg_len, axis=1)], axis=1)  # (N, T+1)
    kappa_pts = omega_pred / np.maximum(speed_pred, 1.0)  # (N, T+1) at the path points
    q = np.asarray(true_xy, dtype=np.float64)  # (N, T+1, 2)
    rel = q[:, :, None, :] - p[:, None, :-1, :]  # (N, T+1, T, 2)
    l2 = np.maximum(seg_len**2, 1e-12)[:, None, :]
    u_raw = (rel * seg[:, None]).sum(-1) / l2
    u = np.clip(u_raw, 0.0, 1.0)
    closest = p[:, None, :-1, :] + u[..., None] * seg[:, None]
    dist = np.hypot(*(q[:, :, None, :] - closest).transpose(3, 0, 1, 2))
    j = np.argmin(dist, axis=2)  # (N, T+1) nearest segment
    rows = np.arange(n)[:, None]
    uj = u[rows, np.arange(t1)[None, :], j]
    uj_raw = u_raw[rows, np.arange(t1)[None, :], j]
    s_true = cum[rows, j] + uj * seg_len[rows, j]
    kappa = np.empty_like(s_true)
    for i in range(n):
        kappa[i] = np.interp(s_true[i], cum[i], kappa_pts[i])
    beyond = ((j == t1 - 2) & (uj_raw > 1.0)) | ((j == 0) & (uj_raw < 0.0))
    kappa[beyond] = 0.0
    return true_omega - kappa * true_speed


def encode_windows(windows: Windows, maps: Mapping[str, Any] | None) -> Inputs:
    """Encode every window, each with its own log's map (or none), keeping the window order."""
    if not maps:
        return encode_histories(windows.histories, None)
    names = np.array(windows.log_name, dtype=object)
    parts: list[tuple[np.ndarray, Inputs]] = []
    for name in dict.fromkeys(windows.log_name):
        idx = np.nonzero(names == name)[0]
        parts.append((idx, encode_histories([windows.histories[i] for i in idx], maps.get(name))))
    n = len(windows)
    first = parts[0][1]
    omega0 = np.zeros(n)
    out = Inputs(
        np.zeros((n,) + first.hist.shape[1:], np.float32),
        np.zeros((n,) + first.lanes.shape[1:], np.float32),
        np.zeros((n,) + first.lane_valid.shape[1:], np.float32),
        np.zeros(n, np.float32),
        np.zeros((n, 3)),
        np.zeros(n),
        np.zeros((n,) + first.hist_xy_map.shape[1:]),
        [""] * n,
        omega0,
    )
    for idx, inp in parts:
        out.hist[idx] = inp.hist
        out.lanes[idx] = inp.lanes
        out.lane_valid[idx] = inp.lane_valid
        out.map_flag[idx] = inp.map_flag
        out.anchor[idx] = inp.anchor
        out.v0[idx] = inp.v0
        out.hist_xy_map[idx] = inp.hist_xy_map
        omega0[idx] = inp.omega0
        for j, i in enumerate(idx):
            out.reasons[i] = inp.reasons[j]
    return out


def evaluate_windows(
    predictor: Any, windows: Windows, maps: Mapping[str, Any] | None = None, inputs: Inputs | None = None
) -> dict[str, Any]:
    """The ``nabrt predictor eval`` report for ``windows`` plus the details in ``"detail"``.

    The report's keys are exactly ``model, constant_velocity, constant_turn_rate, bound_coverage,
    agents`` (``agents`` = number of predicted agent-instants, i.e. windows); ``detail`` (popped by
    the CLI before writing) holds coverage on non-degraded windows, degraded counts, map use and
    the raw errors used for margins.
    """
    if inputs is None:
        inputs = encode_windows(windows, maps)
    dt = predictor.dt_s
    steps = predictor.horizon_steps
    future, _, _ = predictor.most_likely_xy(inputs)
    speed_pred, accel_pred, omega_pred = predictor.kinematics(inputs, future)
    lim = predictor.cfg.limits
    d_a, _, _ = predictor.bounds(accel_pred, inputs.map_flag > 0)
    degraded = np.array([bool(r) for r in inputs.reasons])
    full_a, _ = full_bound(lim.a_h_mps2, lim.omega_h_max_radps)
    d_a_reported = d_a.copy()
    d_a_reported[degraded] = full_a
    truth = windows.future_xy
    report = {
        "model": displacement_metrics(future, truth, dt),
        "constant_velocity": displacement_metrics(baseline_cv(inputs, steps, dt), truth, dt),
        "constant_turn_rate": displacement_metrics(baseline_ctrv(inputs, steps, dt), truth, dt),
        "bound_coverage": coverage(windows.true_accel, d_a_reported),
        "agents": int(len(windows)),
    }
    ok = ~degraded
    moving = windows.true_speed >= 1.0
    e_a = (windows.true_accel - accel_pred)[ok]
    if ok.any():
        path = np.concatenate([inputs.anchor[ok, None, :2], future[ok]], axis=1)
        true_xy = np.concatenate([inputs.hist_xy_map[ok, -1:, :], windows.future_xy[ok]], axis=1)
        e_frenet = frenet_heading_rate_error(
            path, speed_pred[ok], omega_pred[ok], true_xy, windows.true_speed[ok], windows.true_omega[ok]
        )
        e_om = e_frenet[moving[ok]]
    else:
        e_om = np.zeros(0)
    width = d_a[ok, 1] - d_a[ok, 0]
    report["detail"] = {
        "tracks": int(len(set(zip(windows.log_name, windows.track_id.tolist())))),
        "degraded": int(degraded.sum()),
        "degraded_reasons": _count_reasons(inputs.reasons),
        "coverage_non_degraded": coverage(windows.true_accel[ok], d_a[ok]) if ok.any() else float("nan"),
        "median_a_bound_width_mps2": float(np.median(width)) if width.size else float("nan"),
        "used_map": int((inputs.map_flag > 0).sum()),
        "model_non_degraded": displacement_metrics(future[ok], truth[ok], dt) if ok.any() else {},
        "constant_velocity_non_degraded": displacement_metrics(
            baseline_cv(inputs, steps, dt)[ok], truth[ok], dt
        )
        if ok.any()
        else {},
        "_e_a": e_a.ravel(),
        "_e_omega": e_om.ravel(),
    }
    return report


def _count_reasons(reasons: list[str]) -> dict[str, int]:
    counts: dict[str, int] = {}
    for r in reasons:
        for part in filter(None, (p.strip() for p in r.split(";"))):
            key = part.split(" (")[0].split(":")[0]
            counts[key] = counts.get(key, 0) + 1
    return counts


#: Reasons that exclude a window from the per-recording displacement table (always the full bound).
_TABLE_EXCLUDED = ("reversing", "implausible", "is not a car", "no finite state")


def window_groups(inputs: Inputs) -> dict[str, np.ndarray]:
    """Boolean masks over windows: ``moving`` (full history, not stationary), ``stopped`` (full
    history, stationary), ``short`` (a new track: part of the history grid unobserved, not
    stationary); reversing, implausible and non-car windows are in none."""
    reasons = inputs.reasons
    bad = np.array([any(x in r for x in _TABLE_EXCLUDED) for r in reasons], dtype=bool)
    stationary = np.array(["stationary" in r for r in reasons], dtype=bool)
    full = inputs.hist[:, :, 5].min(axis=1) > 0.5 if len(reasons) else np.zeros(0, bool)
    return {
        "moving": ~bad & full & ~stationary,
        "stopped": ~bad & full & stationary,
        "short": ~bad & ~full & ~stationary,
    }


def _row(pred: np.ndarray, cv: np.ndarray, ctrv: np.ndarray, truth: np.ndarray, dt: float) -> dict[str, Any]:
    m = displacement_metrics(pred, truth, dt)
    c = displacement_metrics(cv, truth, dt)
    t = displacement_metrics(ctrv, truth, dt)
    out: dict[str, Any] = {"n": int(pred.shape[0])}
    for k in ("fde_1s", "fde_2s", "fde_3s", "ade_3s"):
        out[k] = {
            "model": m.get(k, float("nan")),
            "cv": c.get(k, float("nan")),
            "ctrv": t.get(k, float("nan")),
        }
    cv2 = out["fde_2s"]["cv"]
    out["ratio_fde_2s"] = (
        out["fde_2s"]["model"] / cv2 if cv2 and np.isfinite(cv2) and cv2 > 0 else float("nan")
    )
    return out


def per_recording_table(
    predictor: Any, windows: Windows, inputs: Inputs, future: np.ndarray | None = None
) -> dict[str, dict[str, Any]]:
    """``{recording: {"moving": row, "stopped": row, "short": row}}`` where a row holds ``n``,
    FDE@1/2/3 s and ADE@3 s of the model (most likely mode), constant velocity and CTRV, and
    ``ratio_fde_2s`` = model / CV. Groups: :func:`window_groups`; empty groups are left out."""
    dt, steps = predictor.dt_s, predictor.horizon_steps
    if future is None:
        future, _, _ = predictor.most_likely_xy(inputs)
    cv = baseline_cv(inputs, steps, dt)
    ctrv = baseline_ctrv(inputs, steps, dt)
    groups = window_groups(inputs)
    names = np.array(windows.log_name, dtype=object)
    table: dict[str, dict[str, Any]] = {}
    for rec in dict.fromkeys(windows.log_name):
        in_rec = names == rec
        rows: dict[str, Any] = {}
        for g, mask in groups.items():
            m = in_rec & mask
            if m.any():
                rows[g] = _row(future[m], cv[m], ctrv[m], windows.future_xy[m], dt)
        table[rec] = rows
    return table


def format_table(table: Mapping[str, Mapping[str, Any]], group: str = "moving") -> str:
    """A plain-text table of one group of :func:`per_recording_table` (one line per recording)."""
    head = f"{'recording':44s} {'n':>6s} {'FDE1 m/cv':>12s} {'FDE2 m/cv/ctrv':>20s} {'FDE3 m/cv':>12s} {'ADE3 m/cv':>12s} {'ratio2':>7s}"
    lines = [head]
    for rec, rows in table.items():
        r = rows.get(group)
        if not r:
            continue
        f1, f2, f3, a3 = r["fde_1s"], r["fde_2s"], r["fde_3s"], r["ade_3s"]
        lines.append(
            f"{rec:44s} {r['n']:6d} {f1['model']:5.2f}/{f1['cv']:5.2f} "
            f"{f2['model']:5.2f}/{f2['cv']:5.2f}/{f2['ctrv']:6.2f} {f3['model']:5.2f}/{f3['cv']:5.2f} "
            f"{a3['model']:5.2f}/{a3['cv']:5.2f} {r['ratio_fde_2s']:7.3f}"
        )
    return "\n".join(lines)
