"""Histories and model inputs of the learned predictor (pure numpy, no torch).

One function builds a history, :func:`history_from_states`, from a track's recent samples: the
Zenoh service calls it with the samples it buffered from streamed frames, the in-process pipeline
with a :class:`common.logs.Track`'s arrays, so both feed the model the same numbers and get the same
predictions. A history is resampled onto a fixed grid ending at ``t_now_ms`` (``history_s`` at
``dt_s``); a missing grid sample stays NaN and is reported, never silently invented.

Everything the model sees is in the agent's own frame at ``t_now``: origin at its position, x
along its heading. Kinematics (speed, longitudinal acceleration, heading rate) are taken from
Savitzky–Golay derivatives over ``SMOOTH_WINDOW`` samples, the same way for recorded truth and for
predictions, because the TAF-BW tracks are noisy at 10 Hz (raw speed differences give tens of
m/s^2) while a car's real acceleration is band-limited.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from nabrt.services.predictor.lanes import (
    LANE_POINTS,
    LANE_SPACING_M,
    N_LANES,
    candidate_lanes_batch,
)

__all__ = [
    "subset_inputs",
    "History",
    "history_from_states",
    "history_from_track",
    "Inputs",
    "encode_histories",
    "wrap_angle",
    "to_agent_frame",
    "from_agent_frame",
    "smooth_kinematics",
    "SMOOTH_WINDOW",
    "CAR_TYPES",
    "STATIONARY_MPS",
    "N_LANES",
    "LANE_POINTS",
    "LANE_SPACING_M",
    "HIST_FEATURES",
]

#: Samples of the Savitzky–Golay window (2.0 s at 10 Hz) used for every derivative.
SMOOTH_WINDOW = 21
#: Below this median speed over the last 0.5 s a car counts as stationary (any start is possible).
STATIONARY_MPS = 0.5
#: Positions in the straight-line fit that gives the current velocity (0.4 s at 10 Hz).
RECENT_SAMPLES = 5
#: Faster than this (speed or position steps) is a tracking error, not a car (common.logs uses 45 too).
PLAUSIBLE_MPS = 45.0
#: Coordinates beyond this (m) are not a map frame of a recording.
MAX_COORD_M = 1.0e7
#: Agent types the model was trained on (TAF-BW and INTERACTION spell them differently).
CAR_TYPES = frozenset({"car", "truck", "bus", "van", "vehicle", "truck_bus"})
#: Per history step: x, y (smoothed), cos(dpsi), sin(dpsi), v, valid.
HIST_FEATURES = 6


def wrap_angle(a: Any) -> Any:
    """Wrap radians to [-pi, pi)."""
    return (np.asarray(a) + math.pi) % (2 * math.pi) - math.pi


@dataclass(frozen=True, eq=False)
class History:
    """The last ``history_s`` of one agent on a fixed grid ending at ``t_now_ms`` (oldest first).

    ``x, y, psi, v`` have ``n_steps + 1`` entries; a missing or non-finite sample is NaN.
    ``track_id`` and ``agent_type`` are carried for logging and the service; ``note`` says what
    was wrong with the raw samples (for example time going backwards), empty when nothing.
    """

    t_now_ms: int
    dt_s: float
    x: np.ndarray
    y: np.ndarray
    psi: np.ndarray
    v: np.ndarray
    track_id: int = -1
    agent_type: str = "Car"
    note: str = ""

    @property
    def n_valid(self) -> int:
        """Grid samples with finite x, y, psi and v."""
        return int(np.sum(self._valid()))

    def _valid(self) -> np.ndarray:
        return np.isfinite(self.x) & np.isfinite(self.y) & np.isfinite(self.psi) & np.isfinite(self.v)


def history_from_states(
    t_ms: Sequence[float] | np.ndarray,
    x: Sequence[float] | np.ndarray,
    y: Sequence[float] | np.ndarray,
    psi: Sequence[float] | np.ndarray,
    v: Sequence[float] | np.ndarray,
    *,
    t_now_ms: int | None = None,
    history_s: float = 1.0,
    dt_s: float = 0.1,
    track_id: int = -1,
    agent_type: str = "Car",
) -> History:
    """Resample one agent's raw samples onto the history grid ending at ``t_now_ms``.

    Grid time ``t_now - k*dt`` takes the sample within ``dt/4`` of it, else NaN. ``t_now_ms``
    defaults to the latest sample. Never raises on bad values: mismatched lengths or unsorted
    times give an all-NaN or partial history with ``note`` saying why, so the caller gets a
    degraded (wide) prediction instead of a crash.
    """
    n_steps = int(round(history_s / dt_s))
    dt_ms = dt_s * 1000.0
    note = ""

    def no_samples() -> History:
        """An all-NaN history (``note`` says why, else "no samples"), at ``t_now_ms`` or 0."""
        empty = np.full(n_steps + 1, np.nan)
        t_now = int(t_now_ms) if t_now_ms is not None else 0
        return History(
            t_now,
            dt_s,
            empty,
            empty.copy(),
            empty.copy(),
            empty.copy(),
            track_id,
            agent_type,
            note or "no samples",
        )

    try:
        arrays = [np.asarray(a, dtype=np.float64).reshape(-1) for a in (t_ms, x, y, psi, v)]
    except (TypeError, ValueError):
        arrays = []
        note = "history samples are not numbers"
    if arrays and len({a.shape[0] for a in arrays}) != 1:
        arrays = []
        note = "history arrays have different lengths"
    if not arrays or arrays[0].shape[0] == 0:
        return no_samples()
    t, xs, ys, ps, vs = arrays
    finite_t = np.isfinite(t)
    if not finite_t.all():
        note = "non-finite timestamps dropped"
        t, xs, ys, ps, vs = (a[finite_t] for a in (t, xs, ys, ps, vs))
    if t.size and np.any(np.diff(t) <= 0):
        note = (note + "; " if note else "") + "timestamps not increasing (sorted, duplicates dropped)"
        order = np.argsort(t, kind="stable")
        t, xs, ys, ps, vs = (a[order] for a in (t, xs, ys, ps, vs))
        keep = np.concatenate([[True], np.diff(t) > 0]) if t.size else np.zeros(0, bool)
        t, xs, ys, ps, vs = (a[keep] for a in (t, xs, ys, ps, vs))
    if t.size == 0:
        return no_samples()
    t_now = int(round(t[-1])) if t_now_ms is None else int(t_now_ms)
    grid = t_now - dt_ms * np.arange(n_steps, -1, -1)
    idx = np.clip(np.searchsorted(t, grid), 1, max(t.size - 1, 1))
    best = np.where(
        np.abs(t[idx - 1] - grid) <= np.abs(t[np.minimum(idx, t.size - 1)] - grid),
        idx - 1,
        np.minimum(idx, t.size - 1),
    )
    hit = np.abs(t[best] - grid) <= dt_ms / 4.0
    out = []
    for a in (xs, ys, ps, vs):
        col = np.where(hit, a[best], np.nan)
        out.append(col)
    return History(t_now, dt_s, out[0], out[1], wrap_angle(out[2]), out[3], track_id, agent_type, note)


def history_from_track(track: Any, t_now_ms: int, *, history_s: float = 1.0, dt_s: float = 0.1) -> History:
    """:func:`history_from_states` over a :class:`common.logs.Track` (the in-process pipeline)."""
    t = np.asarray(track.t_ms)
    hi = int(np.searchsorted(t, t_now_ms, side="right"))
    lo = int(np.searchsorted(t, t_now_ms - history_s * 1000.0 - dt_s * 500.0, side="left"))
    return history_from_states(
        t[lo:hi],
        track.x[lo:hi],
        track.y[lo:hi],
        track.psi[lo:hi],
        track.v[lo:hi],
        t_now_ms=t_now_ms,
        history_s=history_s,
        dt_s=dt_s,
        track_id=int(getattr(track, "track_id", -1)),
        agent_type=str(getattr(track, "agent_type", "Car")),
    )


def to_agent_frame(
    x: np.ndarray, y: np.ndarray, x0: np.ndarray, y0: np.ndarray, psi0: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Map-frame points (..., T) into each agent's frame (origin (x0, y0), x along psi0)."""
    c = np.cos(psi0)[..., None]
    s = np.sin(psi0)[..., None]
    dx = x - x0[..., None]
    dy = y - y0[..., None]
    return c * dx + s * dy, -s * dx + c * dy


def from_agent_frame(
    u: np.ndarray, w: np.ndarray, x0: np.ndarray, y0: np.ndarray, psi0: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Inverse of :func:`to_agent_frame`."""
    c = np.cos(psi0)[..., None]
    s = np.sin(psi0)[..., None]
    return x0[..., None] + c * u - s * w, y0[..., None] + s * u + c * w


@dataclass
class Inputs:
    """A batch of model inputs plus what is needed to map outputs back and judge the bound.

    ``hist``: (N, n_steps+1, HIST_FEATURES) float32 in the agent frame; ``lanes``: (N, N_LANES,
    LANE_POINTS, 2) float32, zeros where absent; ``lane_valid``: (N, N_LANES); ``map_flag``: (N,)
    1 where map features were used. ``anchor``: (N, 3) x0, y0, psi0 in the map frame; ``v0``:
    current speed; ``reasons``: per agent, why the bound must be the full one ('' if fine).
    """

    hist: np.ndarray
    lanes: np.ndarray
    lane_valid: np.ndarray
    map_flag: np.ndarray
    anchor: np.ndarray
    v0: np.ndarray
    hist_xy_map: np.ndarray
    reasons: list[str] = field(default_factory=list)
    omega0: np.ndarray | None = None  # (N,) causal heading rate at t_now (rad/s), for CTRV


def _fill_history(h: History) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, list[str]]:
    """NaN-free copies of a history: gaps are filled by constant-velocity extrapolation from the
    nearest valid sample; the reasons list says what was filled (each reason widens the bound)."""
    n = h.x.shape[0]
    x, y, psi, v = h.x.copy(), h.y.copy(), h.psi.copy(), h.v.copy()
    valid = h._valid()
    reasons: list[str] = []
    if h.note:
        reasons.append(h.note)
    n_valid = int(valid.sum())
    if n_valid == 0:
        reasons.append("no finite state in the history")
        z = np.zeros(n)
        return z, z.copy(), z.copy(), z.copy(), valid, reasons
    if not valid[-1]:
        reasons.append("current state missing or non-finite (last valid sample used)")
    elif n_valid < n:
        reasons.append(f"short history: {n_valid} of {n} samples valid (missing or non-finite)")
    idx = np.arange(n)
    vi = idx[valid]
    v_clip = np.clip(v, 0.0, None)
    for k in idx[~valid]:
        j = vi[np.argmin(np.abs(vi - k))]
        dt = (k - j) * h.dt_s
        x[k] = x[j] + v_clip[j] * math.cos(psi[j]) * dt
        y[k] = y[j] + v_clip[j] * math.sin(psi[j]) * dt
        psi[k] = psi[j]
        v_clip[k] = v_clip[j]
    if np.any(v[valid] < 0):
        reasons.append("negative speed in the history (reversing?)")
    return x, y, psi, v_clip, valid, reasons


def _line_velocity(z: np.ndarray, dt_s: float) -> np.ndarray:
    """Slope (per second) of a least-squares line through each row of equally spaced samples."""
    k = z.shape[-1]
    if k < 2:
        return np.zeros(z.shape[:-1])
    tt = (np.arange(k) - (k - 1) / 2.0) * dt_s
    return (z * tt).sum(-1) / float((tt**2).sum())


def _plausibility_reasons(x: np.ndarray, y: np.ndarray, v: np.ndarray, dt_s: float) -> list[str]:
    """Values no car has: a tracking or input error (the bound must be the full one)."""
    if max(float(np.max(np.abs(x))), float(np.max(np.abs(y)))) > MAX_COORD_M:
        return [f"implausible position (|x| or |y| above {MAX_COORD_M:.0e} m)"]
    if float(np.max(v)) > PLAUSIBLE_MPS:
        return [f"implausible speed {float(np.max(v)):.3g} m/s"]
    if len(x) > 1:
        jump = float(np.max(np.hypot(np.diff(x), np.diff(y)))) / dt_s
        if jump > PLAUSIBLE_MPS:
            return [f"implausible jump ({jump:.3g} m/s between samples)"]
    return []


def _motion_reasons(x: np.ndarray, y: np.ndarray, psi: np.ndarray, v: np.ndarray, dt_s: float) -> list[str]:
    """Stationary and reversing agents (``v``: causal speed; ``psi``: the reported heading)."""
    reasons = []
    k = max(1, min(len(v), int(round(0.5 / dt_s)) + 1))
    last = sorted(v[-k:].tolist())
    med = last[k // 2] if k % 2 else 0.5 * (last[k // 2 - 1] + last[k // 2])
    if med < STATIONARY_MPS:
        reasons.append(f"stationary (median speed {med:.2f} m/s over 0.5 s)")
        return reasons
    dx = x[-1] - x[0]
    dy = y[-1] - y[0]
    along = dx * math.cos(psi[-1]) + dy * math.sin(psi[-1])
    chord = math.hypot(dx, dy)
    if chord > 0.5 and along < -0.5 * chord:
        reasons.append(f"reversing (moved {chord:.1f} m against its heading)")
    return reasons


def _plausibility_batch(
    xs: np.ndarray, ys: np.ndarray, v: np.ndarray, check: np.ndarray, dt_s: float, whys: list[list[str]]
) -> None:
    """:func:`_plausibility_reasons` for every row where ``check``, in place (reasons appended, the
    offending positions or speeds replaced the same way as one agent at a time)."""
    coord = np.maximum(np.abs(xs).max(axis=1), np.abs(ys).max(axis=1)) if xs.size else np.zeros(0)
    vmax = v.max(axis=1) if v.size else np.zeros(0)
    if xs.shape[1] > 1:
        jump = np.hypot(np.diff(xs, axis=1), np.diff(ys, axis=1)).max(axis=1) / dt_s
    else:
        jump = np.zeros(xs.shape[0])
    bad_pos = check & (coord > MAX_COORD_M)
    bad_v = check & ~bad_pos & (vmax > PLAUSIBLE_MPS)
    bad_jump = check & ~bad_pos & ~bad_v & (jump > PLAUSIBLE_MPS)
    for i in np.nonzero(bad_pos)[0]:
        whys[i].append(f"implausible position (|x| or |y| above {MAX_COORD_M:.0e} m)")
        xs[i] = np.clip(xs[i, -1], -MAX_COORD_M, MAX_COORD_M)
        ys[i] = np.clip(ys[i, -1], -MAX_COORD_M, MAX_COORD_M)
    for i in np.nonzero(bad_v)[0]:
        whys[i].append(f"implausible speed {float(vmax[i]):.3g} m/s")
        v[i] = np.clip(v[i], 0.0, PLAUSIBLE_MPS)
    for i in np.nonzero(bad_jump)[0]:
        whys[i].append(f"implausible jump ({float(jump[i]):.3g} m/s between samples)")
        xs[i] = xs[i, -1]
        ys[i] = ys[i, -1]


def _motion_batch(
    xs: np.ndarray,
    ys: np.ndarray,
    psi: np.ndarray,
    speed: np.ndarray,
    dt_s: float,
    check: np.ndarray,
    whys: list[list[str]],
) -> None:
    """:func:`_motion_reasons` for every row where ``check`` (reasons appended in place)."""
    k = max(1, min(speed.shape[1], int(round(0.5 / dt_s)) + 1))
    med = np.median(speed[:, -k:], axis=1)
    stationary = check & (med < STATIONARY_MPS)
    dx, dy = xs[:, -1] - xs[:, 0], ys[:, -1] - ys[:, 0]
    along = dx * np.cos(psi[:, -1]) + dy * np.sin(psi[:, -1])
    chord = np.hypot(dx, dy)
    reversing = check & ~stationary & (chord > 0.5) & (along < -0.5 * chord)
    for i in np.nonzero(stationary)[0]:
        whys[i].append(f"stationary (median speed {float(med[i]):.2f} m/s over 0.5 s)")
    for i in np.nonzero(reversing)[0]:
        whys[i].append(f"reversing (moved {float(chord[i]):.1f} m against its heading)")


def encode_histories(
    histories: Sequence[History],
    lane_map: Any = None,
    *,
    lane_radius_m: float = 6.0,
    lane_maps: Sequence[Any] | None = None,
) -> Inputs:
    """Batch of model inputs for ``histories``; map features when ``lane_map`` is given (or, per
    history, ``lane_maps[i]``: one batch may then hold agents of different logs and maps).

    Agents that are not cars, or whose history is short, non-finite, stationary, reversing or
    (with a map) far from every lane are still encoded — the model still gives a path — but carry
    a reason, and the caller must then use the full bound.
    """
    n = len(histories)
    steps = histories[0].x.shape[0] if n else 0
    hist = np.zeros((n, steps, HIST_FEATURES), np.float32)
    xs = np.zeros((n, steps))
    ys = np.zeros((n, steps))
    psi_log = np.zeros((n, steps))
    v_log = np.zeros((n, steps))
    valid_all = np.zeros((n, steps), bool)
    whys: list[list[str]] = [[] for _ in range(n)]
    dt_s = histories[0].dt_s if n else 0.1
    for i, h in enumerate(histories):
        if h.x.shape[0] != steps:
            raise ValueError(f"history {i} has {h.x.shape[0]} samples, the batch {steps}")
    if n:
        # the common case vectorised: complete, note-free histories need no filling
        raw = [np.stack([h.x for h in histories]), np.stack([h.y for h in histories])]
        raw += [np.stack([h.psi for h in histories]), np.stack([h.v for h in histories])]
        fin = np.isfinite(raw[0]) & np.isfinite(raw[1]) & np.isfinite(raw[2]) & np.isfinite(raw[3])
        simple = fin.all(axis=1) & np.array([not h.note for h in histories])
        xs[simple], ys[simple], psi_log[simple] = raw[0][simple], raw[1][simple], raw[2][simple]
        v_log[simple] = np.clip(raw[3][simple], 0.0, None)
        valid_all[simple] = True
        for j in np.nonzero(simple & (raw[3] < 0).any(axis=1))[0].tolist():
            whys[j].append("negative speed in the history (reversing?)")
        for j in np.nonzero(~simple)[0].tolist():
            xs[j], ys[j], psi_log[j], v_log[j], valid_all[j], whys[j] = _fill_history(histories[j])
        for i, h in enumerate(histories):
            if str(h.agent_type).lower() not in CAR_TYPES:
                whys[i].append(f"agent type {h.agent_type!r} is not a car")
        _plausibility_batch(xs, ys, v_log, np.asarray(valid_all.any(axis=1)), dt_s, whys)
    # causal kinematics: Savitzky–Golay derivatives over the history window only (the log's own
    # v and psi may be smoothed with future samples, so the model and the baselines do not use them,
    # except the heading of a car slower than 1 m/s, where motion says nothing about it)
    if n:
        vx, vy = _savgol(xs, 1, dt_s), _savgol(ys, 1, dt_s)
    else:
        vx = vy = np.zeros((0, steps))
    speed = np.hypot(vx, vy)
    moving = speed >= 1.0
    psi_c = np.where(moving, np.arctan2(vy, vx), psi_log)
    # the current state: velocity of a straight-line fit over the last RECENT_SAMPLES positions (the
    # best causal constant-velocity estimate on TAF-BW among 2…11 samples, linear or quadratic)
    k = min(RECENT_SAMPLES, steps)
    rvx, rvy = _line_velocity(xs[:, steps - k :], dt_s), _line_velocity(ys[:, steps - k :], dt_s)
    v0 = np.hypot(rvx, rvy)
    psi0 = np.where(v0 >= 1.0, np.arctan2(rvy, rvx), psi_log[:, -1] if n else np.zeros(0))
    if steps >= 2 * k:
        evx = _line_velocity(xs[:, steps - 2 * k : steps - k], dt_s)
        evy = _line_velocity(ys[:, steps - 2 * k : steps - k], dt_s)
        ok = (v0 >= 1.0) & (np.hypot(evx, evy) >= 1.0)
        omega0 = np.where(ok, wrap_angle(psi0 - np.arctan2(evy, evx)) / (k * dt_s), 0.0)
    else:
        omega0 = np.zeros(n)
    anchor = np.stack([xs[:, -1], ys[:, -1], psi0], -1) if n else np.zeros((0, 3))
    hist_xy_map = np.stack([xs, ys], -1)
    if n:
        # smoothed positions (the same quadratic Savitzky–Golay fit as the speeds and headings): raw
        # positions carry each recording's tracking noise (k733 jumps by half a metre between samples,
        # k729 and the simulated logs are smooth), which a model learns as signal and then
        # misreads on a recording it never saw
        u, w = to_agent_frame(
            _savgol(xs, 0, dt_s), _savgol(ys, 0, dt_s), anchor[:, 0], anchor[:, 1], anchor[:, 2]
        )
        dpsi = wrap_angle(psi_c - anchor[:, 2:3])
        hist[:, :, 0] = u
        hist[:, :, 1] = w
        hist[:, :, 2] = np.cos(dpsi)
        hist[:, :, 3] = np.sin(dpsi)
        hist[:, :, 4] = speed
        hist[:, -1, 4] = v0
        hist[:, :, 5] = valid_all
    if n:
        check = valid_all.any(axis=1) & np.array(
            [not any(r.startswith("implausible") for r in why) for why in whys]
        )
        _motion_batch(xs, ys, psi_log, speed, dt_s, check, whys)
    reasons = ["; ".join(why) for why in whys]
    lanes = np.zeros((n, N_LANES, LANE_POINTS, 2), np.float32)
    lane_valid = np.zeros((n, N_LANES), np.float32)
    map_flag = np.zeros(n, np.float32)
    if lane_maps is not None:
        if len(lane_maps) != n:
            raise ValueError(f"lane_maps has {len(lane_maps)} maps for {n} histories")
        row_maps = list(lane_maps)
    else:
        row_maps = [lane_map] * n
    groups: dict[int, list[int]] = {}
    for i, m in enumerate(row_maps):
        if m is not None:
            groups.setdefault(id(m), []).append(i)
    for rows in groups.values():
        sel = np.asarray(rows)
        pts_all, ok_all = candidate_lanes_batch(
            row_maps[rows[0]], anchor[sel, 0], anchor[sel, 1], anchor[sel, 2], radius_m=lane_radius_m
        )
        for j, i in enumerate(rows):
            pts, ok = pts_all[j], ok_all[j]
            if ok.any():
                lanes[i] = pts
                lane_valid[i] = ok
                map_flag[i] = 1.0
            elif not reasons[i]:
                reasons[i] = f"off map: no lane within {lane_radius_m:.0f} m along its heading"
            else:
                reasons[i] += f"; off map: no lane within {lane_radius_m:.0f} m along its heading"
    return Inputs(hist, lanes, lane_valid, map_flag, anchor, v0, hist_xy_map, reasons, omega0)


_SG_MATRICES: dict[tuple[int, int, float], np.ndarray] = {}


def _savgol_matrix(n: int, deriv: int, dt_s: float) -> np.ndarray:
    """The (n, n) linear operator of scipy's savgol_filter (mode 'interp') on length-n rows:
    the filter is linear, so filtering the identity gives it once and a matmul applies it."""
    from scipy.signal import savgol_filter

    key = (n, deriv, float(dt_s))
    m = _SG_MATRICES.get(key)
    if m is None:
        window = min(SMOOTH_WINDOW, n if n % 2 == 1 else n - 1)
        m = savgol_filter(np.eye(n), window, 2, deriv=deriv, delta=dt_s, axis=0, mode="interp")
        if len(_SG_MATRICES) > 64:
            _SG_MATRICES.clear()
        _SG_MATRICES[key] = m
    return m


#: BLAS picks a different kernel for few rows, and its results then differ in the last bits from the
#: same rows in a larger batch (measured with this numpy's OpenBLAS: (N, 41) @ (41, 41) differs for
#: N <= 16, is the same for every N >= 33). Padding a small batch to this many rows makes every row's
#: result independent of the batch it is in, so one agent gets the same numbers whether it is
#: predicted alone, with its frame, or with a fleet's frames (tests/test_predictor_model.py checks it).
BATCH_INVARIANT_ROWS = 64


def _rowwise_matmul(a: np.ndarray, m: np.ndarray) -> np.ndarray:
    """``a @ m`` over the last axis, every row computed as in a batch of at least
    ``BATCH_INVARIANT_ROWS`` rows (see there)."""
    flat = a.reshape(-1, a.shape[-1])
    rows = flat.shape[0]
    if rows < BATCH_INVARIANT_ROWS:
        pad = np.zeros((BATCH_INVARIANT_ROWS, flat.shape[1]), dtype=np.result_type(flat, np.float64))
        pad[:rows] = flat
        return (pad @ m)[:rows].reshape(a.shape[:-1] + (m.shape[1],))
    return (flat @ m).reshape(a.shape[:-1] + (m.shape[1],))


def _savgol(a: np.ndarray, deriv: int, dt_s: float, axis: int = -1) -> np.ndarray:
    from scipy.signal import savgol_filter

    n = a.shape[axis]
    if axis in (-1, a.ndim - 1) and 3 <= n <= 128 and a.ndim >= 1:
        window = min(SMOOTH_WINDOW, n if n % 2 == 1 else n - 1)
        if window >= 3:
            return _rowwise_matmul(a, _savgol_matrix(n, deriv, dt_s).T)
    window = min(SMOOTH_WINDOW, n if n % 2 == 1 else n - 1)
    if window < 3:
        if deriv == 0:
            return a.copy()
        return np.gradient(a, dt_s, axis=axis) if n > 1 else np.zeros_like(a)
    return savgol_filter(a, window, 2, deriv=deriv, delta=dt_s, axis=axis, mode="interp")


def smooth_kinematics(x: np.ndarray, y: np.ndarray, dt_s: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Speed (m/s), longitudinal acceleration (m/s^2) and heading rate (rad/s) along (..., T)
    positions, from Savitzky–Golay derivatives. The heading rate is 0 where the speed is below
    1 m/s (the tangent is undefined for a car that barely moves)."""
    vx = _savgol(x, 1, dt_s)
    vy = _savgol(y, 1, dt_s)
    ax = _savgol(x, 2, dt_s)
    ay = _savgol(y, 2, dt_s)
    speed = np.hypot(vx, vy)
    safe = np.maximum(speed, 1e-6)
    a_long = (vx * ax + vy * ay) / safe
    omega = (vx * ay - vy * ax) / np.maximum(speed, 1.0) ** 2
    omega = np.where(speed < 1.0, 0.0, omega)
    return speed, a_long, omega


def subset_inputs(inp: Inputs, m: np.ndarray) -> Inputs:
    """The rows of ``inp`` where the boolean ``m`` is true (or at the indices ``m``)."""
    idx = np.nonzero(m)[0] if np.asarray(m).dtype == bool else np.asarray(m)
    return Inputs(
        inp.hist[idx],
        inp.lanes[idx],
        inp.lane_valid[idx],
        inp.map_flag[idx],
        inp.anchor[idx],
        inp.v0[idx],
        inp.hist_xy_map[idx],
        [inp.reasons[i] for i in idx],
        None if inp.omega0 is None else inp.omega0[idx],
    )
