"""Safety margins from the predictor's own errors (paper Sec. III-A, docs/DESIGN.md §1.4).

On held-out data the errors e_a(t) = a_true(t) - a_pred(t) (longitudinal acceleration) and
e_omega(t) = omega_true(t) - kappa(s(t)) v_true(t) (the heading rate the human has in the Frenet frame
of the predicted path, where the nominal one is 0; ``evaluate.frenet_heading_rate_error``) are
collected over every step of the horizon. With percentile p:

- ``a_hi_margin = max(0, P_p(e_a))`` and ``a_lo_margin = max(0, -P_(100-p)(e_a))`` (one tail each);
- ``omega_margin = P_p(|e_omega|)`` over steps where the true speed is at least 1 m/s (the heading
  of a car that barely moves is noise and its turning hardly moves it).

The bound of one prediction is ``D_a = [min_t a_pred - a_lo_margin, max_t a_pred + a_hi_margin]``
and ``D_omega = [-omega_margin, omega_margin]``, both intersected with the physical limits
(``limits.a_h_mps2``, ``limits.omega_h_max_radps``). Every margin is monotone in p. These global
margins are what weights without a calibration set get.

**Conditional margins** (:class:`ConditionalMargins`, issue 18) replace them when the weights carry a
held-out ``CalibrationSet``: split conformal per condition cell — speed band (stopped below 0.5 m/s),
map features, history band (a new track), mode-spread band — with the finite-sample quantile
ceil((n+1) target)/n, a coarser parent cell where a cell has too few windows (never across
stopped/moving or history bands: a stopped car or a new track is never bounded by other cars' errors),
and no cell at all meaning the full bound. The score is the envelope over the BRT horizon (not the
model's): the bound [min a_pred - m_lo, max a_pred + m_hi] must hold the whole true profile, which is
what an interval BRT assumes; per horizon step h the margins are non-decreasing by construction.
Coverage is reported per condition (:func:`coverage_by_condition`) and leave-one-recording-out
(:func:`crossfit_coverage`).
"""

from __future__ import annotations

import hashlib
import json
import math
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

__all__ = [
    "Margins",
    "margins_from_errors",
    "widen",
    "full_bound",
    "coverage",
    "Conditions",
    "CellMargins",
    "ConditionalMargins",
    "conformal_quantile",
    "fit_conditional_margins",
    "window_coverage",
    "coverage_by_condition",
    "crossfit_coverage",
    "SPEED_EDGES_MPS",
    "HISTORY_EDGES_S",
]


@dataclass(frozen=True)
class Margins:
    """Widening of the predicted acceleration range and the Frenet heading-rate bound."""

    percentile: float
    a_lo_margin_mps2: float
    a_hi_margin_mps2: float
    omega_margin_radps: float
    n_a_errors: int
    n_omega_errors: int

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> Margins:
        return cls(**{k: d[k] for k in cls.__dataclass_fields__})

    @property
    def version(self) -> str:
        """Short content hash: a Prediction names the margins that produced its bound."""
        blob = json.dumps(self.to_dict(), sort_keys=True).encode()
        return f"p{self.percentile:g}-" + hashlib.sha256(blob).hexdigest()[:10]


def margins_from_errors(e_a: np.ndarray, e_omega: np.ndarray, percentile: float) -> Margins:
    """Margins at ``percentile`` from flat arrays of acceleration and heading-rate errors."""
    if not 50.0 <= percentile <= 100.0:
        raise ValueError(f"percentile must be in [50, 100], got {percentile}")
    e_a = np.asarray(e_a, dtype=np.float64).ravel()
    e_omega = np.asarray(e_omega, dtype=np.float64).ravel()
    e_a = e_a[np.isfinite(e_a)]
    e_omega = e_omega[np.isfinite(e_omega)]
    if e_a.size == 0 or e_omega.size == 0:
        raise ValueError("no finite errors to take margins from")
    hi = max(0.0, float(np.percentile(e_a, percentile)))
    lo = max(0.0, -float(np.percentile(e_a, 100.0 - percentile)))
    om = float(np.percentile(np.abs(e_omega), percentile))
    return Margins(float(percentile), lo, hi, om, int(e_a.size), int(e_omega.size))


def full_bound(
    a_limits_mps2: tuple[float, float], omega_max_radps: float
) -> tuple[tuple[float, float], tuple[float, float]]:
    """The conservative bound: the whole physical human control set."""
    return (float(a_limits_mps2[0]), float(a_limits_mps2[1])), (
        -float(omega_max_radps),
        float(omega_max_radps),
    )


def widen(
    a_pred_mps2: np.ndarray, margins: Margins, a_limits_mps2: tuple[float, float], omega_max_radps: float
) -> tuple[np.ndarray, np.ndarray]:
    """Per-prediction bounds from (N, T) predicted accelerations: (N, 2) D_a and (N, 2) D_omega.

    A row with a non-finite prediction gets the full bound (never a narrow one from bad numbers).
    """
    a = np.asarray(a_pred_mps2, dtype=np.float64)
    a_min, a_max = float(a_limits_mps2[0]), float(a_limits_mps2[1])
    lo = np.nanmin(a, axis=1) - margins.a_lo_margin_mps2 if a.size else np.zeros(0)
    hi = np.nanmax(a, axis=1) + margins.a_hi_margin_mps2 if a.size else np.zeros(0)
    lo = np.clip(lo, a_min, a_max)
    hi = np.clip(hi, a_min, a_max)
    bad = ~np.isfinite(a).all(axis=1) | (hi < lo)
    lo[bad] = a_min
    hi[bad] = a_max
    om = min(margins.omega_margin_radps, float(omega_max_radps))
    d_a = np.stack([lo, hi], axis=1)
    d_om = np.tile([-om, om], (a.shape[0], 1))
    return d_a, d_om


def coverage(a_true_mps2: np.ndarray, d_a: np.ndarray) -> float:
    """Fraction of true accelerations (N, T) inside each row's [lo, hi] (finite samples only)."""
    a = np.asarray(a_true_mps2, dtype=np.float64)
    ok = np.isfinite(a)
    inside = (a >= d_a[:, :1]) & (a <= d_a[:, 1:2]) & ok
    n = int(ok.sum())
    return float(inside.sum()) / n if n else float("nan")


# ---------------------------------------------------------------------------------------------------
# Conditional conformal margins (issue 18): tight where the model is sure, wide where it is not.

#: Speed band edges (m/s) of moving cars; below the first edge a car counts as stopped.
SPEED_EDGES_MPS = (0.5, 3.0, 8.0, 14.0)
#: History bands (s): a full history, a new track with at least 0.5 s, one with at least 0.2 s; below
#: the last edge there is too little history to calibrate and the bound is the full one.
HISTORY_EDGES_S = (1.0, 0.5, 0.2)
#: Mode-spread bands: quantiles of the calibration set's spreads (low / middle / high uncertainty).
SPREAD_QUANTILES = (1.0 / 3.0, 2.0 / 3.0)
_HIST_TOL_S = 1e-6


def conformal_quantile(scores: np.ndarray, target: float) -> float:
    """Split-conformal quantile: the ceil((n + 1) target)-th smallest score, ``inf`` when n is too
    small for that order (so a cell with too few samples can never narrow a bound)."""
    s = np.sort(np.asarray(scores, dtype=np.float64).ravel())
    n = s.size
    k = int(math.ceil((n + 1) * float(target) - 1e-12))
    if n == 0 or k > n:
        return math.inf
    return float(s[max(k, 1) - 1])


@dataclass(frozen=True)
class Conditions:
    """What the predictor knows at run time about each of N predictions (the conditioning variables)."""

    speed0_mps: np.ndarray  # (N,)
    used_map: np.ndarray  # (N,) bool
    history_s: np.ndarray  # (N,) observed history (full = the model's history length)
    mode_spread_m: np.ndarray  # (N,) largest distance between the modes at 2 s

    def __post_init__(self) -> None:
        n = np.shape(self.speed0_mps)
        for name in ("used_map", "history_s", "mode_spread_m"):
            if np.shape(getattr(self, name)) != n:
                raise ValueError(f"{name} has shape {np.shape(getattr(self, name))}, speed0_mps {n}")

    @classmethod
    def of(cls, cs: Any) -> Conditions:
        """The conditions of a calibration set's windows."""
        return cls(
            np.asarray(cs.speed0_mps, np.float64),
            np.asarray(cs.used_map, bool),
            np.asarray(cs.history_s, np.float64),
            np.asarray(cs.mode_spread_m, np.float64),
        )


@dataclass(frozen=True)
class CellMargins:
    """Margins of one condition cell at every horizon step 1..H (non-decreasing in the step)."""

    n: int
    a_lo_mps2: tuple[float, ...]
    a_hi_mps2: tuple[float, ...]
    omega_radps: tuple[float, ...]


def _cummax(a: np.ndarray) -> np.ndarray:
    return np.maximum.accumulate(a, axis=-1)


@dataclass(frozen=True)
class ConditionalMargins:
    """Per-condition split-conformal margins over the BRT horizon (docs: margins module docstring).

    Cells are keyed ``"<speed band>|<map>|<history band>|<spread band>"`` with coarser parents
    ``"<speed>|<map>|<hist>"``, ``"<speed>|<hist>"`` and the root ``"<stopped|moving>|<hist>"``; a
    prediction takes the finest cell that had at least ``min_samples`` calibration windows. A
    stopped car or a new track is never pooled with other cars (their roots are their own); with no
    cell at all the bound is the full one.
    """

    coverage_target: float
    horizon_steps: int
    dt_s: float
    speed_edges_mps: tuple[float, ...]
    spread_edges_m: tuple[float, ...]
    min_samples: int
    cells: dict[str, CellMargins]
    n_windows: int
    recordings: tuple[str, ...] = ()
    over: str = "step"

    @property
    def version(self) -> str:
        """Content hash naming these margins (a Prediction carries it with its cell)."""
        blob = json.dumps(self.to_dict(), sort_keys=True).encode()
        return f"cm{100 * self.coverage_target:g}-" + hashlib.sha256(blob).hexdigest()[:10]

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["cells"] = {k: asdict(v) for k, v in sorted(self.cells.items())}
        return d

    # ----------------------------------------------------------------- cells
    def speed_band(self, v: np.ndarray) -> np.ndarray:
        """0 = stopped, 1.. = moving bands (``speed_edges_mps``)."""
        return np.searchsorted(np.asarray(self.speed_edges_mps), np.asarray(v, np.float64), side="right")

    def spread_band(self, s: np.ndarray) -> np.ndarray:
        s = np.nan_to_num(np.asarray(s, np.float64), nan=np.inf)
        return np.searchsorted(np.asarray(self.spread_edges_m), s, side="right")

    @staticmethod
    def history_band(h: np.ndarray) -> np.ndarray:
        """0 = full history, 1 = at least 0.5 s, 2 = at least 0.2 s, 3 = too short (full bound)."""
        h = np.nan_to_num(np.asarray(h, np.float64), nan=-1.0)
        out = np.full(h.shape, len(HISTORY_EDGES_S), dtype=np.int64)
        for i, edge in reversed(list(enumerate(HISTORY_EDGES_S))):
            out[h >= edge - _HIST_TOL_S] = i
        return out

    def cell_keys(self, cond: Conditions) -> list[list[str]]:
        """Per prediction, its cells from the finest to the root ([] when the history is too short)."""
        return _cell_keys(
            self.speed_band(cond.speed0_mps),
            np.asarray(cond.used_map, bool),
            self.history_band(cond.history_s),
            self.spread_band(cond.mode_spread_m),
        )

    def lookup(self, cond: Conditions) -> list[str]:
        """The cell each prediction takes ('' = none: the full bound)."""
        out = []
        for keys in self.cell_keys(cond):
            out.append(next((k for k in keys if k in self.cells), ""))
        return out

    def profile(self, cell: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(a_lo(h), a_hi(h), omega(h)) of a cell at horizon steps 1..H (non-decreasing), e.g. for
        profile bands a(tau) ± m(tau)."""
        c = self.cells[cell]
        return np.asarray(c.a_lo_mps2), np.asarray(c.a_hi_mps2), np.asarray(c.omega_radps)

    # ----------------------------------------------------------------- bounds
    def bounds(
        self,
        a_pred_mps2: np.ndarray,
        cond: Conditions,
        a_limits_mps2: tuple[float, float],
        omega_max_radps: float,
    ) -> tuple[np.ndarray, np.ndarray, list[str]]:
        """(N, 2) D_a, (N, 2) D_omega and the cell of each row from (N, >= H) predicted accelerations
        at steps 1..H (the first H columns are used).

        D_a = [min_h (a_pred(h)) - m_lo(H), max_h a_pred(h) + m_hi(H)] over the BRT horizon, D_omega
        = ±m_omega(H), both clipped to the physical limits. A row with no cell, a non-finite
        prediction or non-finite margins gets the full bound and cell ''.
        """
        a = np.asarray(a_pred_mps2, dtype=np.float64)
        if a.ndim != 2 or (a.shape[0] and a.shape[1] < self.horizon_steps):
            raise ValueError(f"a_pred must be (N, >= {self.horizon_steps}), got {a.shape}")
        n = a.shape[0]
        a = a[:, : self.horizon_steps]
        a_min, a_max = float(a_limits_mps2[0]), float(a_limits_mps2[1])
        om_max = float(omega_max_radps)
        cells = self.lookup(cond) if n else []
        d_a = np.tile([a_min, a_max], (n, 1)).astype(np.float64)
        d_om = np.tile([-om_max, om_max], (n, 1)).astype(np.float64)
        # per-row reductions once for the batch (min/max are exact, so the same values per row)
        fin = np.asarray(np.isfinite(a).all(axis=1), dtype=bool).reshape(-1) if n else np.zeros(0, bool)
        a_lo_row = a.min(axis=1).tolist() if n and a.shape[1] else [math.nan] * n
        a_hi_row = a.max(axis=1).tolist() if n and a.shape[1] else [math.nan] * n
        for i, key in enumerate(cells):
            if not key or not fin[i]:
                cells[i] = ""
                continue
            c = self.cells[key]
            m_lo, m_hi, m_om = c.a_lo_mps2[-1], c.a_hi_mps2[-1], c.omega_radps[-1]
            if not all(math.isfinite(x) for x in (m_lo, m_hi, m_om)):
                cells[i] = ""
                continue
            # np.clip of finite scalars, without its per-call cost
            lo = min(max(float(a_lo_row[i] - m_lo), a_min), a_max)
            hi = min(max(float(a_hi_row[i] + m_hi), a_min), a_max)
            om = min(float(m_om), om_max)
            if not lo <= hi:
                cells[i] = ""
                continue
            d_a[i] = (lo, hi)
            d_om[i] = (-om, om)
        return d_a, d_om, cells


def _cell_keys(
    speed: np.ndarray, used_map: np.ndarray, hist: np.ndarray, spread: np.ndarray
) -> list[list[str]]:
    out: list[list[str]] = []
    for v, m, h, s in zip(speed.tolist(), used_map.tolist(), hist.tolist(), spread.tolist(), strict=True):
        if h >= len(HISTORY_EDGES_S):
            out.append([])
            continue
        mm = "map" if m else "nomap"
        root = f"{'stopped' if v == 0 else 'moving'}|h{h}"
        out.append([f"v{v}|{mm}|h{h}|s{s}", f"v{v}|{mm}|h{h}", f"v{v}|h{h}", root])
    return out


def _scores(cs: Any, horizon_steps: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Envelope scores (N, H) of every window at every horizon h: how far the true acceleration's
    max (min) over steps 1..h exceeds (falls below) the predicted one's, and the largest |e_omega|
    (0 where the car was too slow for a heading rate); plus the rows with finite accelerations."""
    h = horizon_steps
    a_p = np.asarray(cs.a_pred, np.float64)[:, :h]
    a_t = np.asarray(cs.a_true, np.float64)[:, :h]
    ok = np.asarray(np.isfinite(a_p).all(axis=1) & np.isfinite(a_t).all(axis=1), dtype=bool)
    a_p, a_t = np.where(ok[:, None], a_p, 0.0), np.where(ok[:, None], a_t, 0.0)
    s_hi = _cummax(a_t) - _cummax(a_p)
    s_lo = -_cummax(-a_p) + _cummax(-a_t)  # min a_pred - min a_true
    e_om = np.abs(np.asarray(cs.e_omega, np.float64)[:, :h])
    s_om = _cummax(np.nan_to_num(e_om, nan=0.0, posinf=np.inf))
    return s_hi, s_lo, s_om, ok


#: A stopped car "moves off" within the horizon when its speed (current speed plus the integrated true
#: acceleration) reaches this (the speed above which the predictor's heading is defined).
MOVE_OFF_MPS = 1.0


def _starts(cs: Any, horizon_steps: int, ok: np.ndarray) -> np.ndarray:
    """(N,) whether each window's car reaches ``MOVE_OFF_MPS`` within the horizon."""
    a_t = np.where(ok[:, None], np.asarray(cs.a_true, np.float64)[:, :horizon_steps], 0.0)
    v = np.asarray(cs.speed0_mps, np.float64)[:, None] + np.cumsum(a_t, axis=1) * float(cs.dt_s)
    return ok & (v.max(axis=1) >= MOVE_OFF_MPS)


#: What the coverage target counts: "step" — (window, step) samples of the true acceleration inside
#: the bound (the project's bound coverage, ``coverage``); "profile" — windows whose whole profile over
#: the horizon is inside (what an interval BRT assumes; wider).
COVERAGE_OVER = ("step", "profile")


def _pooled_quantile(values: np.ndarray, n_windows: int, target: float) -> float:
    """Quantile of pooled per-step scores at the windows' finite-sample level ceil((n+1) target)/n
    (the exchangeable unit is the window, not the step); ``inf`` when n is too small."""
    v = np.asarray(values, np.float64).ravel()
    k_w = int(math.ceil((n_windows + 1) * float(target) - 1e-12))
    if n_windows == 0 or k_w > n_windows or v.size == 0:
        return math.inf
    k = min(v.size, int(math.ceil(v.size * k_w / n_windows - 1e-9))) - 1
    return float(np.partition(v, max(k, 0))[max(k, 0)])


def _cell_quantiles(
    sub: np.ndarray,
    h: int,
    over: str,
    target: float,
    scores: tuple[np.ndarray, ...],
    sig_hi: np.ndarray,
    sig_lo: np.ndarray,
) -> tuple[np.ndarray, np.ndarray]:
    """(qa (h,), qo (h,)) normalised acceleration and heading-rate quantiles of windows ``sub``."""
    s_hi, s_lo, s_om, a_p, a_t, e_om = scores
    if over == "profile":
        s_a = np.maximum(s_hi[sub] / sig_hi, s_lo[sub] / sig_lo)
        qa = np.array([conformal_quantile(s_a[:, j], target) for j in range(h)])
        qo = np.array([conformal_quantile(s_om[sub, j], target) for j in range(h)])
        return qa, qo
    pmax = _cummax(a_p[sub])
    pmin = -_cummax(-a_p[sub])
    qa, qo = np.zeros(h), np.zeros(h)
    for j in range(h):
        at = a_t[sub, : j + 1]
        s = np.maximum((at - pmax[:, j : j + 1]) / sig_hi[j], (pmin[:, j : j + 1] - at) / sig_lo[j])
        qa[j] = _pooled_quantile(s, len(sub), target)
        qo[j] = _pooled_quantile(e_om[sub, : j + 1], len(sub), target)
    return qa, qo


def fit_conditional_margins(
    cs: Any,
    coverage_target: float = 0.95,
    horizon_s: float = 2.0,
    min_samples: int = 200,
    speed_edges_mps: tuple[float, ...] = SPEED_EDGES_MPS,
    over: str = "step",
) -> ConditionalMargins:
    """Split-conformal margins per condition cell from a held-out :class:`CalibrationSet`.

    Per cell and horizon h the acceleration score is the normalised two-sided excess over the
    predicted envelope, ``max(s_hi / sigma_hi(h), s_lo / sigma_lo(h))`` (sigma: the root cell's 80th
    percentile of the profile excess, so one quantile covers both ends jointly): of every step up to
    h (``over="step"``) or of the whole profile up to h (``"profile"``); the heading-rate score is
    |e_omega| (0 where the car was too slow for a heading rate) likewise. The margins are the
    finite-sample conformal quantiles at ``coverage_target``, clipped at 0 and made non-decreasing in h
    (a running maximum: widening never lowers coverage). A stopped cell takes the larger of its
    quantiles over all its windows and over those in which the car moves off within the horizon (the
    start-up bound), and exists only with at least ``min_samples // 4`` of those.
    """
    if over not in COVERAGE_OVER:
        raise ValueError(f"over must be one of {COVERAGE_OVER}, got {over!r}")
    if not 0.5 <= coverage_target < 1.0:
        raise ValueError(f"coverage_target must be in [0.5, 1), got {coverage_target}")
    if min_samples < 1:
        raise ValueError(f"min_samples must be positive, got {min_samples}")
    dt = float(cs.dt_s)
    t_all = int(cs.horizon_steps)
    h = int(round(horizon_s / dt))
    if h < 1 or h > t_all:
        raise ValueError(f"horizon {horizon_s} s is {h} steps; the calibration set has 1..{t_all}")
    edges = tuple(float(e) for e in speed_edges_mps)
    if not edges or any(b <= a for a, b in zip(edges, edges[1:], strict=False)) or edges[0] <= 0:
        raise ValueError(f"speed edges must be positive and ascending, got {edges}")
    s_hi, s_lo, s_om, ok = _scores(cs, h)
    spread = np.asarray(cs.mode_spread_m, np.float64)
    fin = np.isfinite(spread) & ok
    spread_edges = (
        tuple(float(q) for q in np.quantile(spread[fin], SPREAD_QUANTILES)) if fin.any() else (np.inf,)
    )
    proto = ConditionalMargins(coverage_target, h, dt, edges, spread_edges, int(min_samples), {}, 0)
    keys = proto.cell_keys(Conditions.of(cs))
    groups: dict[str, list[int]] = {}
    for i, ks in enumerate(keys):
        if ok[i]:
            for k in ks:
                groups.setdefault(k, []).append(i)
    sigma: dict[str, tuple[np.ndarray, np.ndarray]] = {}
    for k, idx in groups.items():
        if k.startswith(("stopped|", "moving|")):
            ii = np.asarray(idx)
            sigma[k] = (
                np.maximum(np.quantile(np.maximum(s_hi[ii], 0.0), 0.8, axis=0), 0.05),
                np.maximum(np.quantile(np.maximum(s_lo[ii], 0.0), 0.8, axis=0), 0.05),
            )
    starts = _starts(cs, h, ok)
    a_p = np.where(ok[:, None], np.asarray(cs.a_pred, np.float64)[:, :h], 0.0)
    a_t = np.where(ok[:, None], np.asarray(cs.a_true, np.float64)[:, :h], 0.0)
    e_om = np.nan_to_num(np.abs(np.asarray(cs.e_omega, np.float64)[:, :h]), nan=0.0, posinf=np.inf)
    scores = (s_hi, s_lo, s_om, a_p, a_t, e_om)
    cells: dict[str, CellMargins] = {}
    for i_keys in {tuple(ks) for ks in keys if ks}:
        root = i_keys[-1]
        if root not in sigma:
            continue
        sig_hi, sig_lo = sigma[root]
        for k in i_keys:
            if k in cells or len(groups.get(k, ())) < min_samples:
                continue
            ii = np.asarray(groups[k])
            subsets = [ii]
            if root.startswith("stopped|"):
                # a stopped car: the bound must also hold for the windows in which it moves off,
                # not only on average over the (mostly still) waiting ones
                moving_off = ii[starts[ii]]
                if len(moving_off) < max(1, min_samples // 4):
                    continue
                subsets.append(moving_off)
            qa = np.zeros(h)
            qo = np.zeros(h)
            for sub in subsets:
                qa_s, qo_s = _cell_quantiles(sub, h, over, coverage_target, scores, sig_hi, sig_lo)
                qa, qo = np.maximum(qa, qa_s), np.maximum(qo, qo_s)
            lo = _cummax(np.maximum(qa * sig_lo, 0.0))
            hi = _cummax(np.maximum(qa * sig_hi, 0.0))
            om = _cummax(np.maximum(qo, 0.0))
            cells[k] = CellMargins(
                len(ii),
                tuple(round(float(x), 6) for x in lo),
                tuple(round(float(x), 6) for x in hi),
                tuple(round(float(x), 6) for x in om),
            )
    return ConditionalMargins(
        coverage_target,
        h,
        dt,
        edges,
        spread_edges,
        int(min_samples),
        cells,
        int(ok.sum()),
        tuple(getattr(cs, "recordings", ())),
        over,
    )


def window_coverage(
    cm: ConditionalMargins, cs: Any, a_limits_mps2: tuple[float, float], omega_max_radps: float
) -> dict[str, np.ndarray]:
    """Per window of ``cs``: whether the whole true profile over the BRT horizon lies in the bound the
    margins give it (acceleration, heading rate, both), the per-step acceleration coverage, the
    bound's width and omega margin, and whether the bound was the full one."""
    h = cm.horizon_steps
    cond = Conditions.of(cs)
    a_p = np.asarray(cs.a_pred, np.float64)[:, :h]
    d_a, d_om, cells = cm.bounds(a_p, cond, a_limits_mps2, omega_max_radps)
    a_t = np.asarray(cs.a_true, np.float64)[:, :h]
    fin = np.isfinite(a_t)
    inside = (a_t >= d_a[:, :1] - 1e-9) & (a_t <= d_a[:, 1:2] + 1e-9)
    a_ok = np.where(fin, inside, True).all(axis=1)
    e_om = np.abs(np.asarray(cs.e_omega, np.float64)[:, :h])
    om_in = np.where(np.isfinite(e_om), e_om <= d_om[:, 1:2] + 1e-9, True)
    om_ok = om_in.all(axis=1)
    step_cov = np.where(fin.any(axis=1), (inside & fin).sum(1) / np.maximum(fin.sum(1), 1), np.nan)
    return {
        "a": a_ok,
        "omega": om_ok,
        "both": a_ok & om_ok,
        "a_per_step": step_cov,
        "omega_per_step": om_in.mean(axis=1),
        "a_width": d_a[:, 1] - d_a[:, 0],
        "omega_margin": d_om[:, 1],
        "full": np.array([not c for c in cells], bool),
    }


def _summary(cov: dict[str, np.ndarray], mask: np.ndarray) -> dict[str, float | int]:
    n = int(mask.sum())
    if n == 0:
        return {"windows": 0}
    return {
        "windows": n,
        "coverage_a": float(cov["a"][mask].mean()),
        "coverage_omega": float(cov["omega"][mask].mean()),
        "coverage_both": float(cov["both"][mask].mean()),
        "coverage_a_per_step": float(np.nanmean(cov["a_per_step"][mask])),
        "coverage_omega_per_step": float(cov["omega_per_step"][mask].mean()),
        "mean_a_width_mps2": float(cov["a_width"][mask].mean()),
        "mean_omega_margin_radps": float(cov["omega_margin"][mask].mean()),
        "full_bound_share": float(cov["full"][mask].mean()),
    }


def coverage_by_condition(
    cm: ConditionalMargins, cs: Any, a_limits_mps2: tuple[float, float], omega_max_radps: float
) -> dict[str, dict[str, float | int]]:
    """Coverage of ``cm``'s bounds on ``cs`` overall and per condition: speed bands, stopped, new
    tracks, map / no map, mode-spread bands (windows are counted once per condition they match)."""
    cov = window_coverage(cm, cs, a_limits_mps2, omega_max_radps)
    cond = Conditions.of(cs)
    sb = cm.speed_band(cond.speed0_mps)
    hb = cm.history_band(cond.history_s)
    pb = cm.spread_band(cond.mode_spread_m)
    edges = (0.0, *cm.speed_edges_mps, math.inf)
    out: dict[str, dict[str, float | int]] = {"overall": _summary(cov, np.ones(len(sb), bool))}
    for b in range(len(edges) - 1):
        name = "stopped" if b == 0 else f"speed {edges[b]:g}-{edges[b + 1]:g} m/s"
        out[name] = _summary(cov, sb == b)
    out["new track (history < 1 s)"] = _summary(cov, (hb > 0) & (hb < len(HISTORY_EDGES_S)))
    out["full history"] = _summary(cov, hb == 0)
    out["map"] = _summary(cov, np.asarray(cond.used_map, bool))
    out["no map"] = _summary(cov, ~np.asarray(cond.used_map, bool))
    for b in range(len(cm.spread_edges_m) + 1):
        out[f"mode spread band {b}"] = _summary(cov, pb == b)
    return out


def crossfit_coverage(
    cs: Any,
    coverage_target: float,
    horizon_s: float,
    a_limits_mps2: tuple[float, float],
    omega_max_radps: float,
    min_samples: int = 200,
    over: str = "step",
) -> dict[str, Any]:
    """Leave one recording out: margins fitted on the other recordings, coverage measured on the one
    left out; per recording and pooled over all of them (per condition). Windows of a recording are
    never in the set that calibrates their own bound. A recording is the part of a log name before
    its first "/" (``k729_2022-03-16/vehicle_tracks_003`` belongs to ``k729_2022-03-16``), so the
    files of one intersection are left out together."""
    names = [str(r).split("/")[0] for r in cs.recordings]
    group_names = sorted(set(names))
    rec = np.asarray([group_names.index(names[i]) for i in np.asarray(cs.recording)], dtype=np.int64)
    per: dict[str, Any] = {}
    pooled: list[dict[str, np.ndarray]] = []
    masks: list[np.ndarray] = []
    for r in np.unique(rec).tolist():
        test = rec == r
        if test.all():
            raise ValueError("crossfit coverage needs at least two recordings")
        cm = fit_conditional_margins(cs.subset(~test), coverage_target, horizon_s, min_samples, over=over)
        held = cs.subset(test)
        per[group_names[r]] = coverage_by_condition(cm, held, a_limits_mps2, omega_max_radps)["overall"]
        pooled.append(window_coverage(cm, held, a_limits_mps2, omega_max_radps))
        masks.append(test)
    order = np.concatenate([np.nonzero(m)[0] for m in masks])
    cov = {k: np.empty(len(rec), dtype=pooled[0][k].dtype) for k in pooled[0]}
    for k in cov:
        cov[k][order] = np.concatenate([p[k] for p in pooled])
    cm_all = fit_conditional_margins(cs, coverage_target, horizon_s, min_samples, over=over)
    cond = Conditions.of(cs)
    sb, hb = cm_all.speed_band(cond.speed0_mps), cm_all.history_band(cond.history_s)
    edges = (0.0, *cm_all.speed_edges_mps, math.inf)
    by: dict[str, Any] = {"overall": _summary(cov, np.ones(len(rec), bool))}
    for b in range(len(edges) - 1):
        by["stopped" if b == 0 else f"speed {edges[b]:g}-{edges[b + 1]:g} m/s"] = _summary(cov, sb == b)
    by["new track (history < 1 s)"] = _summary(cov, (hb > 0) & (hb < len(HISTORY_EDGES_S)))
    by["map"] = _summary(cov, np.asarray(cond.used_map, bool))
    by["no map"] = _summary(cov, ~np.asarray(cond.used_map, bool))
    return {
        "coverage_target": coverage_target,
        "coverage_over": over,
        "horizon_s": horizon_s,
        "per_recording": per,
        "by_condition": by,
        "margins_version": cm_all.version,
    }
