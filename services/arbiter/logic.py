"""The arbiter's decision for one (ego, other) pair at one step: three monitors, fail-safe.

Pure logic shared by the distributed arbiter (``services/arbiter/service.py``) and the in-process
pipeline (``services/pipeline.py``), so that one log gives the same verdicts either way.

For each pair-step the arbiter forms the relative states (docs/DESIGN.md §1.7) — the plain Cartesian one
for the full BRT, the one in the human's predicted-path Frenet frame
(``common.frenet.prediction_frame``) for the prediction-based and negotiation-aware BRTs, unless
their entries come to the full BRT, which is always looked up at the Cartesian state
(``lookup_entries``) — chooses the BRT entries of each monitor, looks them all up in one batch, and
decides. The fail-safe rules of docs/DESIGN.md §2 are applied here and nowhere else:

* a monitor is "safe" only from a valid (finite, in-grid) lookup;
* a missing, stale or invalid negotiation result falls back to the prediction-based BRT, a missing,
  stale or invalid prediction to the full BRT; the monitor says ``degraded`` and why;
* a state outside the grid is safe only where ``brt_cache.fallback.outside_grid_safe`` proves it
  from the physical (Cartesian) distance and speeds, for a human within the monitor's own
  acceleration bound (the top of its entries), else it is a breach with reason ``"outside grid"``;
* a failed lookup (exception, NaN, wrong shape) is a breach of every monitor it affects.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any, cast

import numpy as np

from nabrt.brt_cache.lattice import FULL, Lattice
from nabrt.brt_cache.profile_bands import PREFIX as PROFILE_PREFIX
from nabrt.brt_cache.profile_bands import families_from_config
from nabrt.common.config import Config
from nabrt.common.identity import MONITORS
from nabrt.services.negotiation.belief import credible_union

__all__ = [
    "MONITORS",
    "NO_LOOKUP_VALUE",
    "to_verdict",
    "lookup_entries",
    "prediction_entries",
    "PairStep",
    "MonitorDecision",
    "Decision",
    "Arbiter",
    "LookupFn",
    "step_inputs",
]


#: The value a monitor reports when no valid lookup exists (messages carry finite numbers only):
#: far below any real V, and always with ``breach=True`` and ``degraded=True``.
NO_LOOKUP_VALUE = -1.0e9

#: ``lookup(states (N,5) float32, entry_sets, set_index (N,) int32)`` → object with ``values (N,)``,
#: ``gradients (N,5)``, ``in_grid (N,) bool``, ``entry_used (N,) int`` — brt_cache.lookup's contract,
#: local (``BRTSet.lookup``) or remote (the reachability queryable).
LookupFn = Callable[[np.ndarray, Sequence[tuple[str, ...]], np.ndarray], Any]


@dataclass(frozen=True)
class PairStep:
    """Everything the arbiter needs for one pair at one step.

    ``ego``/``other`` are ``(x_m, y_m, psi_rad, v_mps)``. ``prediction`` is any object with
    ``path_xy (N,2)``, ``a_bound_mps2 (lo, hi)``, ``omega_bound_radps (lo, hi)``, ``degraded`` and
    ``timestamp_ms`` (a ``common.messages.Prediction``), or ``None`` when none arrived in time.
    ``negotiation`` likewise has ``entries``, ``degraded`` and ``timestamp_ms``, or is ``None``.
    """

    log: str
    ego: int
    other: int
    seq: int
    timestamp_ms: int
    ego_state: tuple[float, float, float, float]
    other_state: tuple[float, float, float, float]
    prediction: Any = None
    negotiation: Any = None
    prediction_note: str = ""  # why the prediction is missing, if the caller knows (e.g. "timeout")
    negotiation_note: str = ""


@dataclass(frozen=True)
class MonitorDecision:
    """The fields of ``common.messages.MonitorVerdict``; ``value`` is NO_LOOKUP_VALUE when no valid lookup exists."""

    monitor: str
    value: float
    breach: bool
    entries: tuple[str, ...]
    degraded: bool
    reason: str
    control: tuple[float, float]


@dataclass(frozen=True)
class Decision:
    """The three monitors of one pair-step, in ``MONITORS`` order."""

    step: PairStep
    monitors: tuple[MonitorDecision, ...]


_FULL_SET: tuple[str, ...] = (FULL,)

#: one monitor's plan: (state row, entry set, reasons it is degraded, entry masses or ())
_Plan = tuple[int, tuple[str, ...], tuple[str, ...], tuple[float, ...]]

#: the monitors of a step whose states are not finite: no lookup, fail unsafe (immutable, shared)
_INVALID_STATE = tuple(
    MonitorDecision(m, NO_LOOKUP_VALUE, True, (), True, "invalid state (non-finite input)", (0.0, 0.0))
    for m in MONITORS
)


def _finite_state(s: Sequence[float]) -> bool:
    try:
        return len(s) == 4 and all(math.isfinite(float(v)) for v in s)
    except (TypeError, ValueError):
        return False


def _finite_states(steps: Sequence[PairStep]) -> tuple[list[bool], bool]:
    """``_finite_state(ego) and _finite_state(other)`` per step, in one vectorised check when every
    state is a plain 4-tuple of floats (the common case; anything else is checked one by one), and
    whether it was that case (every state a tuple of Python floats)."""
    try:
        if all(type(st.ego_state) is tuple and type(st.other_state) is tuple for st in steps) and all(
            type(v) is float for st in steps for s in (st.ego_state, st.other_state) for v in s
        ):
            e = np.array([st.ego_state for st in steps], dtype=np.float64)
            o = np.array([st.other_state for st in steps], dtype=np.float64)
            if e.shape == o.shape == (len(steps), 4):
                ok = np.isfinite(e).all(axis=1) & np.isfinite(o).all(axis=1)
                return np.asarray(ok, dtype=bool).reshape(-1).tolist(), True
    except (TypeError, ValueError):
        pass
    return [_finite_state(st.ego_state) and _finite_state(st.other_state) for st in steps], False


def _prediction_problem(pred: Any, step: PairStep) -> str:
    """Why a prediction cannot be used for this step ('' when it can)."""
    try:
        if int(pred.timestamp_ms) != int(step.timestamp_ms):
            return f"stale prediction ({pred.timestamp_ms} ms for step at {step.timestamp_ms} ms)"
        path = np.asarray(pred.path_xy, dtype=np.float64)
        if path.ndim != 2 or path.shape[1] != 2 or path.shape[0] < 2 or not np.isfinite(path).all():
            return "invalid prediction path"
        a_lo, a_hi = (float(v) for v in pred.a_bound_mps2)
        w_lo, w_hi = (float(v) for v in pred.omega_bound_radps)
        if not all(math.isfinite(v) for v in (a_lo, a_hi, w_lo, w_hi)) or a_lo > a_hi or w_lo > w_hi:
            return "invalid prediction bounds"
    except (AttributeError, TypeError, ValueError):
        return "malformed prediction"
    return ""


def _negotiation_problem(nego: Any, step: PairStep, known: frozenset[str] | None) -> str:
    try:
        if int(nego.timestamp_ms) != int(step.timestamp_ms):
            return f"stale negotiation ({nego.timestamp_ms} ms for step at {step.timestamp_ms} ms)"
        entries = tuple(str(e) for e in nego.entries)
    except (AttributeError, TypeError, ValueError):
        return "malformed negotiation result"
    if not entries:
        return "negotiation result without entries"
    if known is not None:
        unknown = [e for e in entries if e not in known]
        if unknown:
            return f"negotiation entries not in the cache: {', '.join(unknown[:3])}"
    return ""


def prediction_entries(pred: Any, lattice: Lattice) -> tuple[str, ...]:
    """The prediction-based monitor's entry: the prediction's bound rounded outward onto the lattice."""
    a_lo, a_hi = (float(v) for v in pred.a_bound_mps2)
    w = max(abs(float(v)) for v in pred.omega_bound_radps)
    return (lattice.round_outward(a_lo, a_hi, w),)


def lookup_entries(entries: Sequence[str]) -> tuple[tuple[str, ...], bool]:
    """A monitor's entry union as looked up, and whether at the predicted path's Frenet state.

    A union that holds ``"full"`` is the full BRT's tube (it contains every lattice entry's), and
    the full BRT is the Cartesian monitor's: its omega bound lets the human leave the path, so the
    path's frame does not apply. So a monitor whose entries come to ``"full"`` gives exactly the
    full monitor's verdict; lattice entries (omega within the margin) take the Frenet state.
    """
    entries = tuple(str(e) for e in entries)
    if FULL in entries:
        return (FULL,), False
    return entries, True


class Arbiter:
    """Decides batches of pair-steps against one BRT cache (its lattice and entry ids).

    ``lookup`` is the batched lookup (local ``BRTSet.lookup`` or the remote queryable);
    ``outside_grid_safe(states (N,5), cfg, a_h_max_mps2 (N,) or (N, P), band_edges_s=None) -> (N,) bool``
    (the per-piece form for unions that hold a profile band) and
    ``safety_control(states, gradients, cfg) -> (N,2)`` default to ``brt_cache.fallback``'s and
    ``brt_cache.lookup``'s. ``known_entries`` (the cache's entry ids)
    lets negotiation entries that the cache does not hold be rejected before the lookup.
    """

    def __init__(
        self,
        cfg: Config,
        lattice: Lattice | None = None,
        known_entries: Sequence[str] | None = None,
        outside_grid_safe: Callable[..., np.ndarray] | None = None,
        safety_control: Callable[[np.ndarray, np.ndarray, Any], np.ndarray] | None = None,
    ) -> None:
        self.cfg = cfg
        self.lattice = lattice or Lattice.from_config(cfg)
        self.known = frozenset(known_entries) if known_entries is not None else None
        self.families = families_from_config(cfg)  # profile-band entries (pb<k>.<digest>), or None
        if outside_grid_safe is None:
            # the pure bound: no cache needed
            from nabrt.brt_cache.fallback import outside_grid_safe as default_bound

            outside_grid_safe = default_bound
        if safety_control is None:
            from nabrt.brt_cache.lookup import safety_control as default_control

            safety_control = default_control
        self._outside_safe = outside_grid_safe
        self._control = safety_control
        self._a_h_memo: dict[tuple[str, ...], float] = {}
        self._band_memo: dict[tuple[str, ...], np.ndarray] = {}
        self.delta = float(cfg.negotiation.delta)

    # -- state and entry selection ------------------------------------------------------------
    def _a_h_max(self, entries: tuple[str, ...]) -> float:
        """The top of the human acceleration bound that a union of entries assumes (NaN: unknown id,
        which the bound then never calls safe); memoised per union (the lattice and the profile
        families are fixed for this arbiter's life)."""
        got = self._a_h_memo.get(entries)
        if got is None:
            try:
                got = max(self._a_h_top(e) for e in entries)
            except ValueError:
                got = math.nan
            if len(self._a_h_memo) > 4096:
                self._a_h_memo.clear()
            self._a_h_memo[entries] = got
        return got

    def _a_h_top_band(self, entries: tuple[str, ...]) -> np.ndarray | None:
        """The per-piece top (on the profile families' pieces) that a union holding a profile band
        assumes: the largest, piece by piece, of its bands' upper ends and its other entries' tops;
        ``None`` for a union without a band (its top is constant: :meth:`_a_h_max`)."""
        fam = self.families
        if fam is None or not any(e.startswith(PROFILE_PREFIX) for e in entries):
            return None
        key = ("band",) + entries
        got = self._band_memo.get(key)
        if got is None:
            try:
                rows = [
                    fam.hi[fam.parse(e)]
                    if e.startswith(PROFILE_PREFIX)
                    else np.full(fam.hi.shape[1], self._a_h_top(e))
                    for e in entries
                ]
                got = np.max(rows, axis=0)
            except ValueError:
                got = np.full(fam.hi.shape[1], math.nan)  # an unknown id: never proven
            if len(self._band_memo) > 4096:
                self._band_memo.clear()
            self._band_memo[key] = got
        return got

    def _a_h_top(self, entry: str) -> float:
        """The top of one entry's acceleration bound: a profile band's hull, else the lattice's."""
        if self.families is not None and entry.startswith(PROFILE_PREFIX):
            return self.families.hull(entry)[1]
        return self.lattice.bounds(entry)[0][1]

    def _frenet_states(
        self, steps: Sequence[PairStep], valid: Sequence[bool], plain: bool = False
    ) -> list[tuple[np.ndarray | None, str]]:
        """Per step: its relative state in the prediction's Frenet frame, or why there is none.

        Why grouped: every pair with the same other car at one step shares that car's prediction,
        so its frame (``prediction_frame``) is built once per (prediction, other state) and all
        the pairs' ego states are projected in one vectorised call; a row's result is the same as
        projecting it alone (each query is computed independently). All the groups of the batch go
        to ``relative_states_in_prediction_frames`` at once (the same results as one group at a time).
        ``plain``: every state is a tuple of Python floats (``_finite_states``), so a step's
        ``other_state`` is its own group key.
        """
        from nabrt.common.frenet import relative_states_in_prediction_frames

        out: list[tuple[np.ndarray | None, str]] = [(None, "")] * len(steps)
        groups: dict[tuple[int, tuple[float, ...]], list[int]] = {}
        problems: dict[tuple[int, int], str] = {}  # one check per (prediction, step time)
        for i, step in enumerate(steps):
            if not valid[i]:
                continue
            pred = step.prediction
            if pred is None:
                note = f" ({step.prediction_note})" if step.prediction_note else ""
                out[i] = (None, "no prediction" + note)
                continue
            pkey = (id(pred), int(step.timestamp_ms))
            reason = problems.get(pkey)
            if reason is None:
                reason = problems[pkey] = _prediction_problem(pred, step)
            if reason:
                out[i] = (None, reason)
                continue
            other = step.other_state if plain else tuple(float(v) for v in step.other_state)
            key = (id(pred), other)
            idx = groups.get(key)
            if idx is None:
                groups[key] = [i]
            else:
                idx.append(i)
        keyed = list(groups.items())
        results = relative_states_in_prediction_frames(
            [
                (steps[idx[0]].prediction.path_xy, other[2], [steps[i].ego_state for i in idx], other)
                for (_, other), idx in keyed
            ]
        )
        for ((_, _other), idx), res in zip(keyed, results):
            try:
                if isinstance(res, Exception):
                    raise res
                s = np.asarray(res, dtype=np.float64).reshape(len(idx), -1)
            except Exception as exc:  # a degenerate path must not take the other monitors down
                for i in idx:
                    out[i] = (None, f"Frenet projection failed: {type(exc).__name__}")
                continue
            if s.shape[1] == 5:
                fin = cast(list[bool], np.isfinite(s).all(axis=1).tolist())
                for j, i in enumerate(idx):
                    out[i] = (s[j], "") if fin[j] else (None, "Frenet projection failed")
            else:
                for i in idx:
                    out[i] = (None, "Frenet projection failed")
        return out

    def _negotiation_check(
        self, nego: Any, step: PairStep, memo: dict[tuple[str, ...], tuple[str, Any]]
    ) -> tuple[str, Any]:
        """``(_negotiation_problem, lookup_entries(nego.entries) or None)``, the entry part memoised per
        entry tuple (many pairs share a union; the check of the ids against the cache is the same)."""
        try:
            if int(nego.timestamp_ms) != int(step.timestamp_ms):
                return f"stale negotiation ({nego.timestamp_ms} ms for step at {step.timestamp_ms} ms)", None
            ent = nego.entries
        except (AttributeError, TypeError, ValueError):
            return "malformed negotiation result", None
        if type(ent) is tuple and all(type(e) is str for e in ent):
            got = memo.get(ent)
            if got is None:
                reason = _negotiation_problem(nego, step, self.known)  # its timestamp check passed above
                got = memo[ent] = (reason, None if reason else lookup_entries(ent))
            return got
        reason = _negotiation_problem(nego, step, self.known)
        return reason, (None if reason else lookup_entries(nego.entries))

    def _plan_step(
        self,
        step: PairStep,
        cart_row: int,
        frenet_row: int,
        pred_reason: str,
        entries_memo: dict[int, Any],
        nego_memo: dict[tuple[str, ...], tuple[str, Any]],
    ) -> tuple[_Plan, ...]:
        """``(state row, entry set, reasons it is degraded, entry masses)`` of the three monitors, in
        ``MONITORS`` order. ``frenet_row``: the row of the step's Frenet state (-1: none,
        ``pred_reason`` says why, from :meth:`_frenet_states`). Entry masses (the negotiation's,
        ``negotiation.union = "value"``) make the union the least conservative one of mass >=
        delta (:func:`credible_union`); empty: the union of every entry."""
        full = (cart_row, _FULL_SET, (), ())
        if pred_reason:
            # docs/DESIGN.md §2: missing prediction → the full BRT (Cartesian state), degraded.
            fb = (cart_row, _FULL_SET, (pred_reason + " → full BRT",), ())
            return (full, fb, fb)
        pred = step.prediction
        got = entries_memo.get(id(pred))
        if got is None or got[0] is not pred:
            got = entries_memo[id(pred)] = (pred, lookup_entries(prediction_entries(pred, self.lattice)))
        pred_entries, frenet = got[1]
        pred_deg = getattr(pred, "degraded", "")
        pred_reasons = (f"prediction degraded: {pred_deg}",) if pred_deg else ()
        pp = (frenet_row if frenet else cart_row, pred_entries, pred_reasons, ())

        nego = step.negotiation
        if nego is None:
            nego_reason = "no negotiation result" + (
                f" ({step.negotiation_note})" if step.negotiation_note else ""
            )
            looked = None
        else:
            nego_reason, looked = self._negotiation_check(nego, step, nego_memo)
        if nego_reason or looked is None:  # (no reason means the entries were looked up)
            # docs/DESIGN.md §2: missing/late negotiation → the prediction-based BRT, degraded.
            return (
                full,
                pp,
                (pp[0], pred_entries, pred_reasons + (nego_reason + " → prediction-based BRT",), ()),
            )
        nego_entries, frenet = looked
        nego_deg = getattr(nego, "degraded", "")
        reasons = ((f"negotiation degraded: {nego_deg}",) if nego_deg else ()) + pred_reasons
        mass = tuple(getattr(nego, "entry_mass", ()) or ())
        if FULL in nego_entries or len(mass) != len(nego_entries):
            mass = ()  # the full BRT (fail-safe), or a union of every entry
        return (full, pp, (frenet_row if frenet else cart_row, nego_entries, reasons, mass))

    # -- the decision -------------------------------------------------------------------------
    def decide(self, steps: Sequence[PairStep], lookup: LookupFn) -> list[Decision]:
        """Decide every step with one batched lookup; never raises for a bad step or a failed lookup."""
        from nabrt.common.frenet import relative_state_cartesian

        n = len(steps)
        if n == 0:
            return []
        finite, plain = _finite_states(steps)
        cart = np.zeros((n, 5))
        if any(finite):  # one vectorised call for every valid step
            idx = [i for i, f in enumerate(finite) if f]
            cart[idx] = np.asarray(
                relative_state_cartesian(
                    np.asarray([steps[i].ego_state for i in idx], dtype=np.float64),
                    np.asarray([steps[i].other_state for i in idx], dtype=np.float64),
                ),
                dtype=np.float64,
            )
        valid = (np.asarray(finite, dtype=bool) & np.isfinite(cart).all(axis=1)).tolist()
        frenet = self._frenet_states(steps, valid, plain)
        # state rows: row i < n is step i's Cartesian state, row n + k the k-th Frenet state
        fren_rows: list[np.ndarray] = []
        entries_memo: dict[int, Any] = {}  # each prediction's entries, once for the pairs sharing it
        nego_memo: dict[tuple[str, ...], tuple[str, Any]] = {}
        all_plans: list[tuple[_Plan, ...] | None] = []
        for i, step in enumerate(steps):
            if not valid[i]:
                all_plans.append(None)
                continue
            state, pred_reason = frenet[i]
            frenet_row = -1
            if state is not None:
                frenet_row = n + len(fren_rows)
                fren_rows.append(state)
            all_plans.append(self._plan_step(step, i, frenet_row, pred_reason, entries_memo, nego_memo))

        # One lookup: every (state row, entry set) the monitors need, deduplicated.
        set_ids: dict[tuple[str, ...], int] = {}
        q_index: dict[tuple[int, int], int] = {}
        q_rows: list[int] = []
        q_sets: list[int] = []
        q_step: list[int] = []  # the step whose Cartesian state each query's bound takes (rows are per step)
        plan_q: list[tuple[int | tuple[int, ...], ...] | None] = []
        for i, plans in enumerate(all_plans):
            if plans is None:
                plan_q.append(None)
                continue
            qs: list[int | tuple[int, ...]] = []
            for row, entries, _reasons, mass in plans:
                # a credible union needs each entry's own value: one query per entry
                sets = [(e,) for e in entries] if mass else [entries]
                qids = []
                for es in sets:
                    sid = set_ids.get(es)
                    if sid is None:
                        sid = set_ids[es] = len(set_ids)
                    key = (row, sid)
                    qi = q_index.get(key)
                    if qi is None:
                        qi = q_index[key] = len(q_rows)
                        q_rows.append(row)
                        q_sets.append(sid)
                        q_step.append(i)
                    qids.append(qi)
                qs.append(tuple(qids) if mass else qids[0])
            plan_q.append(tuple(qs))

        nq = len(q_rows)
        values: np.ndarray | None = None
        grads: np.ndarray = np.zeros((0, 5))  # grads, in_grid, used: read only where values is not None
        in_grid: np.ndarray = np.zeros(0, dtype=bool)
        used: np.ndarray = np.zeros(0, dtype=np.int64)
        lookup_error = ""
        all_rows = np.concatenate([cart, np.asarray(fren_rows, dtype=np.float64).reshape(-1, 5)])
        states = all_rows[np.asarray(q_rows, dtype=np.int64)].astype(np.float32)
        entry_sets = list(set_ids)  # in id order (insertion order)
        set_index = np.asarray(q_sets, dtype=np.int32)
        if nq:
            try:
                res = lookup(states, entry_sets, set_index)
                values = np.asarray(res.values, dtype=np.float64).reshape(-1)
                grads = np.asarray(res.gradients, dtype=np.float64).reshape(-1, 5)
                in_grid = np.asarray(res.in_grid, dtype=bool).reshape(-1)
                used = np.asarray(res.entry_used, dtype=np.int64).reshape(-1)
                if (
                    values.shape != (nq,)
                    or grads.shape != (nq, 5)
                    or in_grid.shape != (nq,)
                    or used.shape != (nq,)
                ):
                    raise ValueError("lookup reply has the wrong shape")
            except Exception as exc:
                lookup_error = f"lookup failed: {type(exc).__name__}: {exc}"[:200]
                values = None

        outside_ok = np.zeros(nq, dtype=bool)
        controls = np.zeros((nq, 2), dtype=np.float64)
        if values is not None and nq:
            # The bound is physical: always the Cartesian state of the pair (docs/DESIGN.md §2), with the
            # human's acceleration capped by the top of the entries the monitor looked up. It is read
            # only for the queries outside the grid, so only those are bounded (row by row, the same).
            # A union holding a profile band bounds the human by the band's top over time, not its
            # largest value held throughout (issue 19): those rows go to the certificate apart.
            out_rows = np.flatnonzero(~in_grid)
            if out_rows.size:
                bands = [self._a_h_top_band(e) for e in entry_sets]
                set_a_max = np.array([self._a_h_max(e) for e in entry_sets], dtype=np.float64)
                banded = np.array([bands[k] is not None for k in set_index[out_rows]], dtype=bool)
                cart_of_query = cart[np.asarray(q_step, dtype=np.int64)[out_rows]]
                for part, use_band in ((~banded, False), (banded, True)):
                    rows = out_rows[part]
                    if not rows.size:
                        continue
                    try:
                        if use_band:
                            assert self.families is not None
                            tops = np.stack([cast(np.ndarray, bands[k]) for k in set_index[rows]])
                            got = self._outside_safe(
                                cart_of_query[part], self.cfg, tops, band_edges_s=self.families.edges_s
                            )
                        else:
                            got = self._outside_safe(
                                cart_of_query[part], self.cfg, set_a_max[set_index[rows]]
                            )
                        got = np.asarray(got, dtype=bool).reshape(-1)
                        if got.shape == (rows.size,):
                            outside_ok[rows] = got
                    except Exception:
                        pass  # never proven: outside the grid is a breach
            # the control is read only for in-grid queries with a finite value (row by row, the same)
            try:
                ok = in_grid & np.isfinite(grads).all(axis=1)
                c = np.zeros((nq, 2))
                if ok.any():
                    c[ok] = np.asarray(
                        self._control(states[ok].astype(np.float64), grads[ok], self.cfg), dtype=np.float64
                    ).reshape(-1, 2)
                controls = np.where(np.isfinite(c), c, 0.0)
            except Exception:
                controls = np.zeros((nq, 2))

        out: list[Decision] = []
        if values is None:
            fail = lookup_error or "no lookup"
            for step, plans in zip(steps, all_plans):
                if plans is None:
                    out.append(Decision(step, _INVALID_STATE))
                    continue
                out.append(
                    Decision(
                        step,
                        tuple(
                            MonitorDecision(
                                name,
                                NO_LOOKUP_VALUE,
                                True,
                                entries,
                                True,
                                "; ".join(reasons + (fail,)),
                                (0.0, 0.0),
                            )
                            for name, (_row, entries, reasons, _mass) in zip(MONITORS, plans)
                        ),
                    )
                )
            return out
        vals = values.tolist()
        grid = in_grid.tolist()
        outside = outside_ok.tolist()
        ctrl = controls.tolist()
        usedl = used.tolist()
        isfinite = math.isfinite
        for step, plans, step_q in zip(steps, all_plans, plan_q):
            if plans is None or step_q is None:
                out.append(Decision(step, _INVALID_STATE))
                continue
            mons: list[MonitorDecision] = []
            for name, (_row, entries, reasons, mass), qis in zip(MONITORS, plans, step_q):
                entries_used: tuple[str, ...]
                if isinstance(qis, tuple):  # the credible union: the entry that decides it
                    score = [
                        (vals[q] if isfinite(vals[q]) else -math.inf)
                        if grid[q]
                        else (math.inf if outside[q] else -math.inf)
                        for q in qis
                    ]
                    union = credible_union(np.asarray(score), np.asarray(mass), self.delta).tolist()
                    qi = qis[union[-1]]  # the union's least safe entry decides
                    entries_used = tuple(entries[k] for k in union[-1:] + union[:-1])
                else:
                    qi = qis
                    u = usedl[qi]
                    entries_used = (entries[u],) if 0 <= u < len(entries) else entries
                v = vals[qi]
                if not grid[qi]:
                    if outside[qi]:
                        mons.append(
                            MonitorDecision(
                                name,
                                v if isfinite(v) else NO_LOOKUP_VALUE,
                                False,
                                entries_used,
                                bool(reasons),
                                "; ".join(reasons + ("outside grid, proven safe by the distance bound",)),
                                (0.0, 0.0),
                            )
                        )
                    else:
                        mons.append(
                            MonitorDecision(
                                name,
                                v if isfinite(v) else NO_LOOKUP_VALUE,
                                True,
                                entries_used,
                                True,
                                "; ".join(reasons + ("outside grid",)),
                                (0.0, 0.0),
                            )
                        )
                    continue
                if not isfinite(v):
                    mons.append(
                        MonitorDecision(
                            name,
                            NO_LOOKUP_VALUE,
                            True,
                            entries_used,
                            True,
                            "; ".join(reasons + ("invalid lookup value",)),
                            (0.0, 0.0),
                        )
                    )
                    continue
                cq = ctrl[qi]
                mons.append(
                    MonitorDecision(
                        name, v, v < 0.0, entries_used, bool(reasons), "; ".join(reasons), (cq[0], cq[1])
                    )
                )
            out.append(Decision(step, tuple(mons)))
        return out


def to_verdict(decision: Decision, run: str, latency_ms: Mapping[str, float], worker: str) -> Any:
    """The wire ``Verdict`` of one decision (``common.messages``)."""
    from nabrt.common.messages import MonitorVerdict, Verdict

    st = decision.step
    mons = tuple(
        MonitorVerdict(
            monitor=m.monitor,
            value=float(m.value),
            breach=bool(m.breach),
            entries=tuple(m.entries),
            degraded=bool(m.degraded),
            reason=m.reason[:4000],
            control=(float(m.control[0]), float(m.control[1])),
        )
        for m in decision.monitors
    )
    return Verdict(
        run=run,
        log=st.log,
        ego=int(st.ego),
        other=int(st.other),
        seq=int(st.seq),
        timestamp_ms=int(st.timestamp_ms),
        monitors=mons,
        latency_ms={k: max(0.0, float(v)) for k, v in latency_ms.items()},
        worker=worker,
    )


def step_inputs(
    frame: Any,
    pairs_present: Sequence[tuple[int, int]],
    predictions: Mapping[int, Any],
    negotiations: Mapping[tuple[int, int], Any],
    pred_note: str = "",
    nego_note: str = "",
) -> list[PairStep]:
    """The ``PairStep``s of one frame: each present pair's states from the frame, the other car's
    prediction and the pair's negotiation result (absent ones ``None``, with the note saying why).
    The in-process pipeline and the arbiter service build their steps with this."""
    by_id = {a.track_id: a for a in frame.agents}
    out = []
    for ego, other in pairs_present:
        e, o = by_id[ego], by_id[other]
        out.append(
            PairStep(
                log=frame.log,
                ego=ego,
                other=other,
                seq=frame.seq,
                timestamp_ms=frame.timestamp_ms,
                ego_state=(e.x_m, e.y_m, e.psi_rad, e.v_mps),
                other_state=(o.x_m, o.y_m, o.psi_rad, o.v_mps),
                prediction=predictions.get(other),
                negotiation=negotiations.get((ego, other)),
                prediction_note=pred_note,
                negotiation_note=nego_note,
            )
        )
    return out
