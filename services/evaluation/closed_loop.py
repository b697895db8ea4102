"""Closed-loop counterfactual (``--closed-loop``; the paper leaves it to future work).

From a monitor's first breach on, the ego follows that monitor's safety controller while the other
car replays its log. At every logged timestamp the arbiter is asked for the monitor's decision at
the *simulated* ego state and the logged other state — the same arbiter code, the same BRT cache,
the same entry selection — and the maximising control (a_r, delta_f) from the BRT's gradient
(``brt_cache.lookup.safety_control``) drives a kinematic bicycle (rear axle l_r, front l_f, slip
angle beta = atan(l_r / (l_r + l_f) tan delta_f), speed saturated to [0, v_max]) until the next
timestamp, integrated in ``substeps`` Euler steps with the control held.

What is reused from the open-loop run and why: the other car's motion is unchanged, so its
predictions are exactly those the monitors saw; the negotiation result at each step is also reused
(it was computed with the ego's logged plan — the one approximation here, stated in the report).
Where the arbiter reports no control (outside the grid, no valid lookup), the ego keeps its speed and
heading for that step.

Measured per pair and monitor: contact (the simulated ego box overlaps the logged other box at a
logged timestamp), the minimal box distance, the progress lost (logged path length minus simulated
path length from the take-over to the end of the window) and the hardest braking (the largest
deceleration applied, m/s^2, >= 0).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from nabrt.common.boxes import box_distance, boxes_overlap
from nabrt.common.config import Config
from nabrt.services.evaluation.metrics import MONITORS

if TYPE_CHECKING:
    from nabrt.common.logs import Log
    from nabrt.services.arbiter.logic import Arbiter, LookupFn
    from nabrt.services.evaluation.runner import LogRun

__all__ = [
    "ClosedLoopOutcome",
    "bicycle_step",
    "simulate_takeover",
    "closed_loop_for_run",
    "summarise_closed_loop",
]


@dataclass(frozen=True)
class ClosedLoopOutcome:
    """One monitor's counterfactual on one pair."""

    overridden: bool
    takeover_ms: int | None = None
    contact: bool = False
    min_distance_m: float | None = None
    progress_lost_m: float | None = None
    hardest_braking_mps2: float | None = None
    steps: int = 0

    def to_json(self) -> dict[str, Any]:
        r = lambda x: None if x is None or not math.isfinite(x) else round(float(x), 4)  # noqa: E731
        return {
            "overridden": self.overridden,
            "takeover_ms": self.takeover_ms,
            "contact": self.contact,
            "min_distance_m": r(self.min_distance_m),
            "progress_lost_m": r(self.progress_lost_m),
            "hardest_braking_mps2": r(self.hardest_braking_mps2),
        }


def bicycle_step(
    state: np.ndarray,
    a_mps2: float,
    delta_f_rad: float,
    dt_s: float,
    l_r_m: float,
    l_f_m: float,
    v_max_mps: float,
) -> tuple[np.ndarray, float]:
    """One Euler step of the kinematic bicycle (centre-of-mass reference); returns the new
    ``(x, y, psi, v)`` and the acceleration that actually acted (after speed saturation)."""
    from nabrt.common.dynamics import beta_from_delta

    x, y, psi, v = (float(s) for s in state)
    beta = float(beta_from_delta(delta_f_rad, l_r_m, l_f_m))
    # saturation as in the BRT's dynamics: no speed below 0, no acceleration beyond v_max (a logged
    # speed above v_max is kept, not clipped: clipping would count as a phantom hard braking)
    v_new = max(v + a_mps2 * dt_s, 0.0)
    if a_mps2 > 0.0:
        v_new = min(v_new, max(v, v_max_mps))
    x += v * math.cos(psi + beta) * dt_s
    y += v * math.sin(psi + beta) * dt_s
    psi += v / l_r_m * math.sin(beta) * dt_s
    psi = (psi + math.pi) % (2 * math.pi) - math.pi
    return np.array([x, y, psi, v_new]), (v_new - v) / dt_s


def _path_length(x: np.ndarray, y: np.ndarray) -> float:
    return float(np.sum(np.hypot(np.diff(x), np.diff(y)))) if x.size > 1 else 0.0


def simulate_takeover(
    log: Log,
    ego: int,
    other: int,
    monitor: str,
    takeover_ms: int,
    t_end_ms: int,
    cfg: Config,
    arbiter: Arbiter,
    lookup: LookupFn,
    predictions: Mapping[int, Mapping[int, Any]],
    negotiations: Mapping[int, Mapping[tuple[int, int], Any]],
    log_name: str,
    substeps: int = 5,
) -> ClosedLoopOutcome:
    """The ego under ``monitor``'s safety controller from ``takeover_ms`` to ``t_end_ms``."""
    from nabrt.services.arbiter.logic import PairStep

    te, to = log.tracks[ego], log.tracks[other]
    t_all = np.intersect1d(np.asarray(te.t_ms), np.asarray(to.t_ms))
    ts = t_all[(t_all >= takeover_ms) & (t_all <= t_end_ms)]
    if ts.size == 0:
        return ClosedLoopOutcome(True, int(takeover_ms))
    i0 = int(np.searchsorted(te.t_ms, ts[0]))
    sim = np.array([te.x[i0], te.y[i0], te.psi[i0], te.v[i0]], dtype=np.float64)
    l_r, l_f, v_max = cfg.car.l_r_m, cfg.car.l_f_m, cfg.limits.v_max_mps
    ego_len, ego_wid = float(te.length[i0]), float(te.width[i0])
    xs, ys = [sim[0]], [sim[1]]
    contact = False
    min_d = math.inf
    hardest = 0.0
    for k, t in enumerate(ts):
        io = int(np.searchsorted(to.t_ms, t))
        o = (float(to.x[io]), float(to.y[io]), float(to.psi[io]), float(to.v[io]))
        a = (sim[0], sim[1], sim[2], ego_len, ego_wid)
        b = (o[0], o[1], o[2], float(to.length[io]), float(to.width[io]))
        contact |= bool(boxes_overlap(a, b)[0])
        min_d = min(min_d, float(box_distance(a, b)[0]))
        if k + 1 >= ts.size:
            break
        step = PairStep(
            log=log_name,
            ego=ego,
            other=other,
            seq=k,
            timestamp_ms=int(t),
            ego_state=(float(sim[0]), float(sim[1]), float(sim[2]), float(sim[3])),
            other_state=o,
            prediction=predictions.get(int(t), {}).get(other),
            negotiation=negotiations.get(int(t), {}).get((ego, other)),
        )
        dec = arbiter.decide([step], lookup)[0]
        mv = next(m for m in dec.monitors if m.monitor == monitor)
        a_cmd, delta = (float(mv.control[0]), float(mv.control[1]))
        dt = (int(ts[k + 1]) - int(t)) / 1000.0 / substeps
        for _ in range(substeps):
            sim, a_eff = bicycle_step(sim, a_cmd, delta, dt, l_r, l_f, v_max)
            hardest = max(hardest, -a_eff)
        xs.append(sim[0])
        ys.append(sim[1])
    j0, j1 = int(np.searchsorted(te.t_ms, ts[0])), int(np.searchsorted(te.t_ms, ts[-1]))
    logged = _path_length(np.asarray(te.x[j0 : j1 + 1]), np.asarray(te.y[j0 : j1 + 1]))
    simulated = _path_length(np.asarray(xs), np.asarray(ys))
    return ClosedLoopOutcome(
        True, int(takeover_ms), contact, min_d, logged - simulated, hardest, int(ts.size)
    )


def closed_loop_for_run(
    run: LogRun, cfg: Config, arbiter: Arbiter, lookup: LookupFn, progress: Any = None
) -> list[dict[str, Any]]:
    """Every pair of a :class:`services.evaluation.runner.LogRun` under every monitor's controller."""
    out = []
    for r in run.results:
        vs = run.verdicts[(r.ego, r.other)]
        t_end = int(vs[-1].timestamp_ms)
        mons = {}
        for name in MONITORS:
            m = r.monitors[name]
            if not m.flagged:
                mons[name] = ClosedLoopOutcome(False)
            else:
                assert m.first_breach_ms is not None  # a flagged monitor has its first breach
                mons[name] = simulate_takeover(
                    run.log,
                    r.ego,
                    r.other,
                    name,
                    int(m.first_breach_ms),
                    t_end,
                    cfg,
                    arbiter,
                    lookup,
                    run.predictions,
                    run.negotiations,
                    run.name,
                )
            if progress is not None:
                progress.update(1)
        out.append(
            {
                "log": r.log,
                "ego": r.ego,
                "other": r.other,
                "log_contact": bool(r.truth.collided),
                "monitors": {k: v.to_json() for k, v in mons.items()},
            }
        )
    return out


def summarise_closed_loop(pairs: Sequence[Mapping[str, Any]]) -> dict[str, Any]:
    """The ``"closed_loop"`` section of summary.json."""
    monitors = {}
    for name in MONITORS:
        over = [p for p in pairs if p["monitors"][name]["overridden"]]
        lost = [
            p["monitors"][name]["progress_lost_m"]
            for p in over
            if p["monitors"][name]["progress_lost_m"] is not None
        ]
        brake = [
            p["monitors"][name]["hardest_braking_mps2"]
            for p in over
            if p["monitors"][name]["hardest_braking_mps2"] is not None
        ]
        log_contacts = [p for p in pairs if p["log_contact"]]
        monitors[name] = {
            "overridden": len(over),
            "contact_avoided": sum(1 for p in over if not p["monitors"][name]["contact"]),
            "log_contacts": len(log_contacts),
            "log_contacts_avoided": sum(
                1
                for p in log_contacts
                if p["monitors"][name]["overridden"] and not p["monitors"][name]["contact"]
            ),
            "mean_progress_lost_m": round(float(np.mean(lost)), 4) if lost else None,
            "hardest_braking_mps2": round(float(np.max(brake)), 4) if brake else None,
        }
    notes = [
        "The negotiation results after the take-over are those of the open-loop run (computed "
        "with the ego's logged plan); predictions are exact, since the other car replays its log.",
        "Where the arbiter gives no control (outside the grid or no valid lookup) the ego keeps its "
        "speed and heading for that step.",
    ]
    clean = [{k: v for k, v in p.items() if k != "log_contact"} for p in pairs]
    return {"monitors": monitors, "pairs": clean, "notes": notes}
