"""The negotiation game of every pair of one frame in one compiled pass (numba).

Why: per pair the game is a 200 x 200 interaction (human controller k against robot controller m)
followed by a best response and two quantal responses. Done in numpy it needs a (K, M) float
slab per time step, written and read back; here one loop per (pair, k) keeps the robot set's
accumulators (M + 1 floats per feature) in L1 cache, and interaction, best response and the two Q
vectors of the quantal responses come out of the same pass. Rollouts, path positions and the
own features are not done in that pass: they depend on one car only and are computed once per
car per frame by the caller (``NegotiationModel.games``), shared by every pair the car is in,
with the compiled per-car helpers below (``speed_profiles_own``, ``place``, ``headings``,
``conflict_pair``, and ``game.py``'s paths through ``_polyline``/``_extend``/``_project_s``/
``_plan_grid``). Each reproduces numpy's arithmetic operation for operation (np.interp's
complex and float loops, np.einsum's sums, numpy's SIMD complex abs = larger * sqrt(fma(r, r,
1)), its complex division), so every number is the numpy reference's bit for bit;
``headings_exact`` probes the abs/division match once per process (else numpy is used), and
tests/test_negotiation_geometry.py checks each against numpy.

Inputs, per frame: ``H`` distinct humans and ``E`` distinct egos; pair p plays human ``ph[p]``
against ego ``pe[p]``.

* ``hx, hy`` (H, N+1, K): human positions on the time grid (x, y, metres, any common frame);
* ``rx, ry`` (E, N+1, M+1): robot set positions; column M is the robot's plan (the follower's
  reply is to the plan, the leader's to each BR);
* ``own_h`` (H, K), ``own_r`` (E, M): the own-feature part of beta Q (theta . phi_own);
* ``extra_h`` (P, K), ``extra_r`` (P, M): additive per-pair terms of beta Q_h, beta Q_r that depend
  on one car's controller and the pair (not on both controllers); zeros today;
* ``th_h``, ``th_r`` (len(INTERACTION_FEATURES),): beta w of the interaction features, looked up
  by name in ``rewards.FEATURES`` (the robot's seen from the human's side: takes_way, gives_way
  swapped);
* ``conflict``: per pair a flag (no conflict point / human first / robot first at constant speeds)
  and the arrival times at the conflict point of every human controller and robot column;
* ``box``: unit headings along the paths of every human controller and robot column, and the car
  size and box gap.

Outputs: ``q_f`` (P, K) = beta Q_h(pi_h, plan), ``q_l`` (P, K) = beta Q_h(pi_h, BR(pi_h)) and
``br`` (P, K) = argmax_m beta Q_r(pi_h, pi_m) (lowest index on ties, as ``np.argmax``).

Adding an interaction feature (one that depends on both controllers): append its name to
``INTERACTION_FEATURES``, give it an accumulator like ``_accumulate``/``_accumulate_box`` (per time,
per robot column; conditional expressions rather than branches, so the loop over columns compiles
to SIMD code) or a per-column term like ``_conflict_q_all``, and its weight in
``_interaction_q_all``; then the same in the numpy reference (``NegotiationModel.games_reference``
with ``rewards``'s functions), which stays the oracle of tests/test_negotiation_core.py's parity
tests. A feature of one car alone goes into ``rewards.own_features_tm`` (both paths use it as is);
one of one car's controller and the pair into ``extra_h``/``extra_r``. While the weights give a
feature the kernel lacks a non-zero weight (``kernel_matches``), the model runs the reference.

Pruning is exact: a time at which a human controller's position is at least R from the bounding
box of the robot set adds nothing to proximity or collision, and is skipped; the box terms are
skipped at the times the reference skips them (the sets' boxes L + G apart along x or y) and for
a controller farther than sqrt(2) (E + G) from the robot set's box, E = (L + sqrt(L^2 + W^2)) / 2
(the gap is then at least G against every column, so both box terms are 0).

Compiled with ``cache=True`` (the disk cache next to this file, or ``NUMBA_CACHE_DIR``); without
a writable cache it compiles once per process; without numba ``available()`` is False and the
model uses the numpy reference.
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from typing import Any

import numpy as np

__all__ = [
    "INTERACTION_FEATURES",
    "N_INTERACTION",
    "NO_CONFLICT",
    "HUMAN_FIRST",
    "ROBOT_FIRST",
    "available",
    "kernel_matches",
    "frame_games",
]

log = logging.getLogger(__name__)

#: the interaction features the kernel computes, in the order of ``rewards.FEATURES`` after the own
#: ones; the weight vectors it takes always have all of them (a model without the conflict terms
#: passes zeros there); see ``kernel_matches`` for features it lacks
INTERACTION_FEATURES = (
    "proximity",
    "collision",
    "conflict",
    "takes_way",
    "gives_way",
    "box_proximity",
    "contact",
)
N_INTERACTION = len(INTERACTION_FEATURES)
#: a pair's conflict flag: no conflict point; the human first at constant speeds; the robot first
NO_CONFLICT, HUMAN_FIRST, ROBOT_FIRST = 0, 1, 2

try:
    import numba

    _HAVE_NUMBA = True
except ImportError:  # pragma: no cover - numba is a dependency; the reference path covers this
    numba = None  # type: ignore[assignment]
    _HAVE_NUMBA = False


def _jit(**kw: Any) -> Any:
    def wrap(fn: Any) -> Any:
        if not _HAVE_NUMBA:
            return None
        try:
            return numba.njit(cache=True, nogil=True, error_model="numpy", **kw)(fn)
        except RuntimeError as exc:  # no writable cache directory: compile once per process
            log.warning("negotiation kernel %s compiled without a disk cache (%s)", fn.__name__, exc)
            return numba.njit(nogil=True, error_model="numpy", **kw)(fn)

    return wrap


_F32_0 = np.float32(0.0)


def _inline(fn: Any) -> Any:
    return numba.njit(inline="always")(fn) if _HAVE_NUMBA else fn


# ------------------------------------------------------------------ the features (extend here)
@_inline
def _accumulate(acc, qmax, rxn, ryn, x, y, R2, n_cols):  # pragma: no cover - compiled
    """One time step of one human controller at (x, y) against every robot column: the proximity
    hinge ``max(0, R^2 - d^2)`` summed (``acc``) and its maximum (``qmax``, for the collision).
    Conditional expressions, not ``max()``: so the loop compiles to SIMD code."""
    for m in range(n_cols):
        dx = rxn[m] - x
        dy = ryn[m] - y
        q = R2 - (dx * dx + dy * dy)
        q = q if q > 0 else _F32_0
        acc[m] += q
        qmax[m] = qmax[m] if qmax[m] > q else q


@_inline
def _accumulate_box(
    bacc, gmin, rxn, ryn, urxn, uryn, x, y, uhx, uhy, L, W, inv_G, n_cols
):  # pragma: no cover
    """One time step of the box terms (``rewards.box_features``): the gap g between the cars'
    boxes in the human's frame (the other's centre and heading rotated by the human's heading),
    ``clip(1 - g / G, 0, 1)`` summed (``bacc``) and the smallest g (``gmin``, contact if <= 0)."""
    one = np.float32(1.0)
    half = np.float32(0.5)
    for m in range(n_cols):
        dx = rxn[m] - x
        dy = ryn[m] - y
        rel_x = dx * uhx + dy * uhy
        rel_y = dy * uhx - dx * uhy
        c = abs(urxn[m] * uhx + uryn[m] * uhy)
        sn = abs(uryn[m] * uhx - urxn[m] * uhy)
        ex = half * L + half * (c * L + sn * W)
        ey = half * W + half * (sn * L + c * W)
        gx = abs(rel_x) - ex
        gy = abs(rel_y) - ey
        g = gx if gx > gy else gy
        b = one - g * inv_G
        b = b if b > 0 else _F32_0
        b = b if b < one else one
        bacc[m] += b
        gmin[m] = gmin[m] if gmin[m] < g else g


@_inline
def _interaction_q_all(
    qr, acc, qmax, bacc, gmin, th, inv_norm, coll_level, inv_n1, n_cols
):  # pragma: no cover
    """qr[m] += theta . (proximity, collision, box_proximity, contact) of every column m < n_cols:
    proximity = mean hinge / R^2; collision = 1 if the centres came within r_c (hinge >= R^2 -
    r_c^2) at any grid time; box_proximity = mean of the box term; contact = 1 if the boxes
    touched (g <= 0) at any grid time."""
    t0 = th[0] * inv_norm
    t1 = th[1]
    t5 = th[5] * inv_n1
    t6 = th[6]
    for m in range(n_cols):
        qr[m] += (
            t0 * acc[m]
            + (t1 if qmax[m] >= coll_level else 0.0)
            + t5 * bacc[m]
            + (t6 if gmin[m] <= 0 else 0.0)
        )


@_inline
def _conflict_q_all(qr, th, t_h, t_r, flag, tau_c, horizon, n_cols):  # pragma: no cover - compiled
    """qr[m] += theta . (conflict, takes_way, gives_way) from the human's side (``flag`` != 0:
    the pair has a conflict point; ``t_h`` this human controller's arrival there, ``t_r[m]``
    column m's): conflict = max(0, 1 - |t_h - t_r| / tau_c); takes_way = 1 if the human passes
    first though the robot is first at constant speeds (flag 2), gives_way = 1 if it passes second
    though it is first (flag 1), both only if min(t_h, t_r) <= T (``rewards.conflict_features``)."""
    inv_tau = 1.0 / tau_c
    lim = horizon + 1e-9
    for m in range(n_cols):
        tr = t_r[m]
        c = 1.0 - abs(t_h - tr) * inv_tau
        q = th[2] * (c if c > 0.0 else 0.0)
        if (t_h if t_h < tr else tr) <= lim:
            if flag == 2 and t_h < tr:
                q += th[3]
            elif flag == 1 and t_h > tr:
                q += th[4]
        qr[m] += q


# ------------------------------------------------------------------ the game
@_inline
def _zero_acc(acc, qmax, bacc, gmin, use_box, M1):  # pragma: no cover - compiled
    """One controller's accumulators back to nothing seen (box ones only where they are used)."""
    for m in range(M1):
        acc[m] = 0.0
        qmax[m] = 0.0
    if use_box:
        for m in range(M1):
            bacc[m] = 0.0
            gmin[m] = np.inf


@_jit()
def _frame_games(
    hx, hy, rx, ry, off_x, off_y, own_h, own_r, extra_h, extra_r, ph, pe, th_h, th_r, R2, coll_level,
    flags, t_h, t_r, tau_c, horizon, uhx, uhy, urx, ury, box, q_f, q_l, br,
):  # fmt: skip  # pragma: no cover - compiled
    H, n1, K = hx.shape
    E = rx.shape[0]
    M1 = rx.shape[2]
    M = M1 - 1
    P = ph.shape[0]
    R2f = np.float32(R2)
    inv_norm = 1.0 / (R2 * n1)
    acc = np.empty(M1, np.float32)
    qmax = np.empty(M1, np.float32)
    bacc = np.zeros(M1, np.float32)
    gmin = np.full(M1, np.inf, np.float32)
    # box terms: box = (use, L, W, G); a human point farther than Rb from the robot set's box has
    # g >= G against every column (g >= max(|dx|, |dy|) - E, E = (L + sqrt(L^2 + W^2)) / 2), so
    # it adds nothing; the set-level skip is the reference's (boxes L + G apart in x or y)
    use_box = box[0] != 0.0
    Lf, Wf = np.float32(box[1]), np.float32(box[2])
    inv_G = np.float32(1.0 / box[3])
    Rb = np.sqrt(2.0) * (0.5 * (box[1] + np.sqrt(box[1] ** 2 + box[2] ** 2)) + box[3])
    Rb2 = Rb * Rb
    reach_b = box[1] + box[3]
    inv_n1 = 1.0 / n1
    prox_on = np.zeros(n1, np.bool_)
    box_on = np.zeros(n1, np.bool_)
    qr = np.empty(M1)
    qh = np.empty(M1)
    bx0 = np.empty(n1, np.float32)
    bx1 = np.empty(n1, np.float32)
    by0 = np.empty(n1, np.float32)
    by1 = np.empty(n1, np.float32)
    active = np.empty(n1, np.int64)
    # the pair's robot set in its human's frame: each car's positions are relative to its own origin,
    # shifted here by the pair's offset (float32, from float64 origins), so a pair's numbers depend
    # on its two cars alone, not on which other pairs share the call
    rxp = np.empty((n1, M1), np.float32)
    ryp = np.empty((n1, M1), np.float32)
    for p in range(P):
        h = ph[p]
        e = pe[p]
        flag = flags[p]
        ox = np.float32(off_x[e] - off_x[E + h])
        oy = np.float32(off_y[e] - off_y[E + h])
        for n in range(n1):
            for m in range(M1):
                rxp[n, m] = rx[e, n, m] + ox
                ryp[n, m] = ry[e, n, m] + oy
        # per time: the robot set's box (plan included), and whether the human set's box is near it
        n_act = 0
        for n in range(n1):
            rxn = rxp[n]
            ryn = ryp[n]
            a0, a1, b0, b1 = rxn[0], rxn[0], ryn[0], ryn[0]
            for m in range(1, M1):
                a0 = a0 if a0 < rxn[m] else rxn[m]
                a1 = a1 if a1 > rxn[m] else rxn[m]
                b0 = b0 if b0 < ryn[m] else ryn[m]
                b1 = b1 if b1 > ryn[m] else ryn[m]
            bx0[n], bx1[n], by0[n], by1[n] = a0, a1, b0, b1
            hxn = hx[h, n]
            hyn = hy[h, n]
            c0, c1, d0, d1 = hxn[0], hxn[0], hyn[0], hyn[0]
            for k in range(1, K):
                c0 = c0 if c0 < hxn[k] else hxn[k]
                c1 = c1 if c1 > hxn[k] else hxn[k]
                d0 = d0 if d0 < hyn[k] else hyn[k]
                d1 = d1 if d1 > hyn[k] else hyn[k]
            gx = max(0.0, max(a0 - c1, c0 - a1))
            gy = max(0.0, max(b0 - d1, d0 - b1))
            prox_on[n] = gx * gx + gy * gy < R2
            box_on[n] = use_box and not (gx > reach_b or gy > reach_b)
            if prox_on[n] or box_on[n]:
                active[n_act] = n
                n_act += 1
        # the robot's best reply where nothing of the human's controller matters to it
        best0 = 0
        for m in range(1, M):
            if own_r[e, m] + extra_r[p, m] > own_r[e, best0] + extra_r[p, best0]:
                best0 = m
        for k in range(K):
            base = own_h[h, k] + extra_h[p, k]
            hit = False  # the accumulators are zeroed at the first hit (most controllers have none)
            for i in range(n_act):
                n = active[i]
                x = hx[h, n, k]
                y = hy[h, n, k]
                gx = max(0.0, max(bx0[n] - x, x - bx1[n]))
                gy = max(0.0, max(by0[n] - y, y - by1[n]))
                d2 = gx * gx + gy * gy
                near_p = prox_on[n] and d2 < R2
                near_b = box_on[n] and d2 < Rb2
                if (near_p or near_b) and not hit:
                    hit = True
                    _zero_acc(acc, qmax, bacc, gmin, use_box, M1)
                if near_p:
                    _accumulate(acc, qmax, rxp[n], ryp[n], x, y, R2f, M1)
                if near_b:
                    _accumulate_box(
                        bacc, gmin, rxp[n], ryp[n], urx[e, n], ury[e, n], x, y,
                        uhx[h, n, k], uhy[h, n, k], Lf, Wf, inv_G, M1,
                    )  # fmt: skip
            if not hit and flag == 0:  # every feature of this controller is 0 against every column
                q_f[p, k] = base
                q_l[p, k] = base
                br[p, k] = best0
                continue
            if not hit:
                _zero_acc(acc, qmax, bacc, gmin, use_box, M1)
            # the robot's Q over its set (columns < M) and the human's against every column
            for m in range(M):
                qr[m] = own_r[e, m] + extra_r[p, m]
            qr[M] = 0.0
            for m in range(M1):
                qh[m] = 0.0
            _interaction_q_all(qr, acc, qmax, bacc, gmin, th_r, inv_norm, coll_level, inv_n1, M1)
            _interaction_q_all(qh, acc, qmax, bacc, gmin, th_h, inv_norm, coll_level, inv_n1, M1)
            if flag != 0:
                _conflict_q_all(qr, th_r, t_h[p, k], t_r[p], flag, tau_c, horizon, M1)
                _conflict_q_all(qh, th_h, t_h[p, k], t_r[p], flag, tau_c, horizon, M1)
            best = 0
            for m in range(1, M):
                if qr[m] > qr[best]:
                    best = m
            br[p, k] = best
            q_f[p, k] = base + qh[M]
            q_l[p, k] = base + qh[best]


# ------------------------------------------------------------------ rollouts (one car's, shared)
@_jit()
def _rollouts(v0, lo, width, unit_tm, dt, v_max, v, s, a):  # pragma: no cover - compiled
    """``game.speed_profiles_tm`` of the sets ``lo[c] + width[c] * unit_tm`` (one per car c), in
    the same operations and order, so bit for bit the same: v, s (N+1, C*K), a (N, C*K)."""
    n1, K = unit_tm.shape
    C = v0.shape[0]
    half = 0.5 * dt
    inv_dt = 1.0 / dt
    for c in range(C):
        for k in range(K):
            col = c * K + k
            x = v0[c]
            x = x if x > 0.0 else 0.0
            x = x if x < v_max else v_max
            v[0, col] = x
            s[0, col] = 0.0
            acc_s = 0.0
            for n in range(n1 - 1):
                adt = (unit_tm[n, k] * width[c] + lo[c]) * dt
                y = x + adt
                y = y if y > 0.0 else 0.0
                y = y if y < v_max else v_max
                v[n + 1, col] = y
                acc_s = acc_s + (y + x) * half
                s[n + 1, col] = acc_s
                a[n, col] = (y - x) * inv_dt
                x = y


@_inline
def _range_on1(c0, c1, c2, t0, t1):  # pragma: no cover - compiled
    """``profile_bands.quadratic_range_on`` of one quadratic, in its operations and order."""
    a0 = c0 + c1 * t0 + c2 * t0 * t0
    a1 = c0 + c1 * t1 + c2 * t1 * t1
    if abs(c2) > 1e-15:
        tv = -c1 / (2.0 * c2)
    else:
        tv = t0
    if tv > t0 and tv < t1:
        av = c0 + c1 * tv + c2 * tv * tv
    else:
        av = a0
    lo = a0 if a0 < a1 else a1
    lo = lo if lo < av else av
    hi = a0 if a0 > a1 else a1
    hi = hi if hi > av else av
    return lo, hi


@_jit()
def _acting_intervals(coef, T, v0, tau, out):  # pragma: no cover - compiled
    """``controllers.ControllerSet.acting_intervals`` (the numpy reference there), per controller,
    in the same operations and order: bit for bit the same (no fused multiply-adds: numba leaves
    them out without fastmath). ``tau`` the stop grid (``np.linspace(0, T, G)``), ``out`` (K, 2)."""
    K = coef.shape[0]
    G = tau.shape[0]
    for k in range(K):
        c0 = coef[k, 0]
        c1 = coef[k, 1]
        c2 = coef[k, 2]
        lo, hi = _range_on1(c0, c1, c2, 0.0, T)
        m = lo if lo < 0.0 else 0.0
        if not (v0 + T * m <= 0.0):  # never stops: the whole range
            out[k, 0] = lo
            out[k, 1] = hi
            continue
        h1 = c1 / 2.0
        i_stop = G - 1
        for g in range(G):
            t = tau[g]
            if v0 + t * (c0 + t * (h1 + t * c2 / 3.0)) <= 0.0:
                i_stop = g
                break
        t_stop = tau[i_stop]
        i_go = -1
        for g in range(i_stop, G):
            t = tau[g]
            if c0 + t * (c1 + t * c2) > 0.0:
                i_go = g
                break
        has_go = i_go >= 0
        t_go = tau[i_go - 1 if i_go - 1 > 0 else 0] if has_go else T
        slo, shi = _range_on1(c0, c1, c2, 0.0, t_stop)
        if has_go:
            lo_go, hi_go = _range_on1(c0, c1, c2, t_go, T)
            slo = slo if slo < lo_go else lo_go
            shi = shi if shi > hi_go else hi_go
        if t_go > t_stop + 1e-12:  # some time at rest under a braking command
            slo = slo if slo < 0.0 else 0.0
        out[k, 0] = slo
        out[k, 1] = shi


def acting_intervals(coef: np.ndarray, horizon_s: float, v0_mps: float, tau: np.ndarray) -> np.ndarray:
    """(K, 2) acting ranges of the quadratics ``coef`` (K, 3) from speed ``v0_mps`` (already >= 0)
    on the stop grid ``tau``: ``ControllerSet.acting_intervals``, compiled."""
    if not _HAVE_NUMBA:
        raise RuntimeError("the compiled acting intervals need numba")
    c = np.ascontiguousarray(coef, np.float64)
    out = np.empty((c.shape[0], 2))
    _acting_intervals(c, float(horizon_s), float(v0_mps), np.ascontiguousarray(tau, np.float64), out)
    return out


def speed_profiles(
    v0_mps: np.ndarray, lo: np.ndarray, width: np.ndarray, unit_tm: np.ndarray, dt_s: float, v_max_mps: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Time-major (v, s (N+1, C*K), a (N, C*K)) of C cars, car c's set ``lo[c] + width[c] * unit_tm``
    (``unit_tm`` (N+1, K)) from speed ``v0_mps[c]``: ``game.speed_profiles_tm``, compiled."""
    unit = np.ascontiguousarray(unit_tm, np.float64)
    n1, K = unit.shape
    v0 = np.ascontiguousarray(v0_mps, np.float64).reshape(-1)
    C = v0.shape[0]
    v, s, a = np.empty((n1, C * K)), np.empty((n1, C * K)), np.empty((n1 - 1, C * K))
    _rollouts(
        v0,
        np.ascontiguousarray(lo, np.float64).reshape(C),
        np.ascontiguousarray(width, np.float64).reshape(C),
        unit,
        float(dt_s),
        float(v_max_mps),
        v,
        s,
        a,
    )
    return v, s, a


def available() -> bool:
    """Whether the compiled kernel can run here (numba importable)."""
    return _HAVE_NUMBA


def kernel_matches(
    features: tuple[str, ...], n_own: int, weights: tuple[np.ndarray, ...] | None = None
) -> bool:
    """Whether the kernel computes the game of these features: every interaction feature
    (``features[n_own:]``) is one of ``INTERACTION_FEATURES``, or weighs 0 in all of ``weights``
    (then it adds nothing to any Q, and leaving it out is exact)."""
    extra = [i for i, f in enumerate(features) if i >= n_own and f not in INTERACTION_FEATURES]
    if not extra:
        return True
    if weights is None:
        return False
    return all(float(np.asarray(w, dtype=np.float64).reshape(-1)[i]) == 0.0 for w in weights for i in extra)


def frame_games(
    hx: np.ndarray,
    hy: np.ndarray,
    rx: np.ndarray,
    ry: np.ndarray,
    own_h: np.ndarray,
    own_r: np.ndarray,
    pair_human: np.ndarray,
    pair_ego: np.ndarray,
    th_h: np.ndarray,
    th_r: np.ndarray,
    prox_radius_m: float,
    collision_radius_m: float,
    extra_h: np.ndarray | None = None,
    extra_r: np.ndarray | None = None,
    conflict: tuple[np.ndarray, np.ndarray, np.ndarray, float, float] | None = None,
    box: tuple[np.ndarray, np.ndarray, float, float, float] | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(q_f, q_l, br), each (P, K), of every pair of one frame; see the module docstring.

    ``th_h``/``th_r``: beta w of ``INTERACTION_FEATURES`` (a shorter vector is padded with zeros),
    the robot's seen from the human's side (its takes_way and gives_way weights swapped).
    ``conflict``: (flags (P,), t_h (P, K), t_r (P, M+1), tau_c_s, horizon_s), or None for none.
    ``box``: (u_h (H, N+1, K), u_r (E, N+1, M+1) unit headings as complex ``cos + i sin``,
    car_length_m, car_width_m, box_gap_m), or None: no box terms.
    """
    if not _HAVE_NUMBA:
        raise RuntimeError("the compiled negotiation kernel needs numba")
    f64, f32 = np.float64, np.float32
    # float32 on coordinates centred at each car's own start (its first position) keeps millimetres
    # within kilometres; the kernel shifts a pair's robot set by the two origins' difference, so the
    # result of a pair does not depend on the other pairs of the call (offline replay is
    # deterministic whatever the batch: a stage over all pairs equals per-shard cores)
    hx, hy, rx, ry = (np.asarray(a, f64) for a in (hx, hy, rx, ry))
    if hx.ndim != 3 or rx.ndim != 3 or hy.shape != hx.shape or ry.shape != rx.shape:
        raise ValueError(
            f"position arrays disagree: human {hx.shape}/{hy.shape}, robot {rx.shape}/{ry.shape}"
        )
    o_hx, o_hy = hx[:, :1, :1], hy[:, :1, :1]
    o_rx, o_ry = rx[:, :1, :1], ry[:, :1, :1]
    off_x = np.concatenate([o_rx.reshape(-1), o_hx.reshape(-1)])  # egos first, then humans
    off_y = np.concatenate([o_ry.reshape(-1), o_hy.reshape(-1)])
    hx, hy = (hx - o_hx).astype(f32), (hy - o_hy).astype(f32)
    rx, ry = (rx - o_rx).astype(f32), (ry - o_ry).astype(f32)
    box32 = None
    if box is not None:
        uh, ur = np.asarray(box[0]), np.asarray(box[1])
        box32 = (
            np.ascontiguousarray(uh.real, f32),
            np.ascontiguousarray(uh.imag, f32),
            np.ascontiguousarray(ur.real, f32),
            np.ascontiguousarray(ur.imag, f32),
            box[2],
            box[3],
            box[4],
        )
    return frame_games_f32(
        hx, hy, rx, ry, off_x, off_y, own_h, own_r, pair_human, pair_ego, th_h, th_r, prox_radius_m,
        collision_radius_m, extra_h, extra_r, conflict, box32,
    )  # fmt: skip


def frame_games_f32(
    hx: np.ndarray,
    hy: np.ndarray,
    rx: np.ndarray,
    ry: np.ndarray,
    off_x: np.ndarray,
    off_y: np.ndarray,
    own_h: np.ndarray,
    own_r: np.ndarray,
    pair_human: np.ndarray,
    pair_ego: np.ndarray,
    th_h: np.ndarray,
    th_r: np.ndarray,
    prox_radius_m: float,
    collision_radius_m: float,
    extra_h: np.ndarray | None = None,
    extra_r: np.ndarray | None = None,
    conflict: tuple[np.ndarray, np.ndarray, np.ndarray, float, float] | None = None,
    box: tuple[Any, ...] | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """:func:`frame_games` on positions already made relative: ``hx, hy`` (H, N+1, K) and ``rx, ry``
    (E, N+1, M+1) float32, each car's positions less its origin, the origins in ``off_x, off_y``
    (float64, the E egos' first, then the H humans'); ``box``: (uhx, uhy (H, N+1, K), urx, ury
    (E, N+1, M+1) float32 unit headings, car_length_m, car_width_m, box_gap_m) or None."""
    if not _HAVE_NUMBA:
        raise RuntimeError("the compiled negotiation kernel needs numba")
    f64, f32 = np.float64, np.float32
    hx, hy, rx, ry = (np.ascontiguousarray(a, f32) for a in (hx, hy, rx, ry))
    if hx.ndim != 3 or rx.ndim != 3:
        raise ValueError(f"position arrays must be 3-D, got human {hx.shape}, robot {rx.shape}")
    H, n1, K = hx.shape
    E, n1r, M1 = rx.shape
    if hy.shape != hx.shape or ry.shape != rx.shape or n1r != n1 or M1 < 2:
        raise ValueError(
            f"position arrays disagree: human {hx.shape}/{hy.shape}, robot {rx.shape}/{ry.shape}"
        )
    ph = np.ascontiguousarray(pair_human, np.int64)
    pe = np.ascontiguousarray(pair_ego, np.int64)
    P = ph.shape[0]
    if pe.shape != (P,) or (P and (ph.min() < 0 or ph.max() >= H or pe.min() < 0 or pe.max() >= E)):
        raise ValueError("pair indices out of range")
    off_x = np.ascontiguousarray(off_x, f64).reshape(-1)
    off_y = np.ascontiguousarray(off_y, f64).reshape(-1)
    if off_x.shape != (E + H,) or off_y.shape != (E + H,):
        raise ValueError(f"origins {off_x.shape}/{off_y.shape} do not fit {E} egos and {H} humans")
    own_h = np.ascontiguousarray(own_h, f64).reshape(H, K)
    own_r = np.ascontiguousarray(own_r, f64).reshape(E, M1 - 1)
    ex_h = np.zeros((P, K)) if extra_h is None else np.ascontiguousarray(extra_h, f64).reshape(P, K)
    ex_r = np.zeros((P, M1 - 1)) if extra_r is None else np.ascontiguousarray(extra_r, f64).reshape(P, M1 - 1)
    th_h, th_r = _padded(th_h), _padded(th_r)
    if conflict is None:
        flags, t_h, t_r = np.zeros(P, np.int64), np.zeros((P, K)), np.zeros((P, M1))
        tau_c, horizon = 1.0, 0.0
    else:
        flags = np.ascontiguousarray(conflict[0], np.int64).reshape(P)
        t_h = np.ascontiguousarray(conflict[1], f64).reshape(P, K)
        t_r = np.ascontiguousarray(conflict[2], f64).reshape(P, M1)
        tau_c, horizon = float(conflict[3]), float(conflict[4])
        if not tau_c > 0:
            raise ValueError(f"conflict tau must be > 0, got {tau_c}")
    if box is None:
        uhx = uhy = np.zeros((1, 1, 1), f32)
        urx = ury = np.zeros((1, 1, 1), f32)
        box_p = np.array([0.0, 1.0, 1.0, 1.0])
    else:
        uhx, uhy, urx, ury = (np.ascontiguousarray(a, f32) for a in box[:4])
        if (
            uhx.shape != (H, n1, K)
            or uhy.shape != uhx.shape
            or urx.shape != (E, n1, M1)
            or ury.shape != urx.shape
        ):
            raise ValueError(f"heading arrays {uhx.shape}, {urx.shape} do not fit the positions")
        box_p = np.array([1.0, float(box[4]), float(box[5]), float(box[6])])
        if not (box_p[1:] > 0).all():
            raise ValueError(f"car length, width and box gap must be > 0, got {box_p[1:]}")
    R2 = float(prox_radius_m) ** 2
    coll_level = R2 - float(collision_radius_m) ** 2
    q_f = np.empty((P, K))
    q_l = np.empty((P, K))
    br = np.empty((P, K), np.int64)
    if P:
        _frame_games(
            hx, hy, rx, ry, off_x, off_y, own_h, own_r, ex_h, ex_r, ph, pe, th_h, th_r, R2, coll_level,
            flags, t_h, t_r, tau_c, horizon, uhx, uhy, urx, ury, box_p, q_f, q_l, br,
        )  # fmt: skip
    return q_f, q_l, br


def _padded(th: np.ndarray) -> np.ndarray:
    v = np.asarray(th, dtype=np.float64).reshape(-1)
    if v.size > N_INTERACTION:
        raise ValueError(f"{v.size} interaction weights, the kernel has {N_INTERACTION} features")
    out = np.zeros(N_INTERACTION)
    out[: v.size] = v
    return out


# ------------------------------------------------------------------ positions along paths (one car's)
# np.interp on complex vertices (numpy's compiled_base.c arr_interp_complex), the same arithmetic:
# slope = (fp[j+1] - fp[j]) * (1 / (xp[j+1] - xp[j])) per component, value = slope * (x - xp[j]) +
# fp[j]; a query at a vertex (or the last one) is that vertex; beyond the ends the end values; NaN
# gives (NaN, 0). Which segment holds a query does not depend on how it is found, so a walking
# search (a rollout's arc lengths grow with time) gives np.interp's values bit for bit.
# The search is written out in each kernel on purpose: one shared helper returning (re, im, j),
# inline="always" or a plain njit call, measured 2.7-4x slower for place + headings (this VM, Dec 2026).
if _HAVE_NUMBA:
    from numba import types as _nb_types
    from numba.extending import intrinsic as _nb_intrinsic

    @_nb_intrinsic
    def _fma(typingctx, a, b, c):  # pragma: no cover - compiled
        """a * b + c rounded once (llvm.fma): what numpy's SIMD complex absolute uses."""
        sig = _nb_types.float64(_nb_types.float64, _nb_types.float64, _nb_types.float64)

        def codegen(context, builder, signature, args):
            return builder.fma(*args)

        return sig, codegen
else:  # pragma: no cover - numba is a dependency
    _fma = None  # type: ignore[assignment]


@_jit()
def _interp_seq(xq, nq, xp, fre, fim, sre, sim, ore, oim, jj):  # pragma: no cover - compiled
    """``ore[i] + 1j oim[i]`` = np.interp(xq[i], xp, fre + 1j fim) for i < nq (``sre``, ``sim``:
    the slopes, :func:`_slopes`); the search walks from the previous query's segment, the first
    from ``jj[0]`` (set to the first query's segment: the next sequence's likely start)."""
    L = xp.shape[0]
    x_first = xp[0]
    x_last = xp[L - 1]
    j = jj[0]
    for i in range(nq):
        x = xq[i]
        if x != x:
            re = x
            im = 0.0
        elif x > x_last:
            re = fre[L - 1]
            im = fim[L - 1]
        elif x < x_first:
            re = fre[0]
            im = fim[0]
        else:
            while j < L - 1 and xp[j + 1] <= x:
                j += 1
            while j > 0 and xp[j] > x:
                j -= 1
            if j == L - 1 or xp[j] == x:
                re = fre[j]
                im = fim[j]
            else:
                re = sre[j] * (x - xp[j]) + fre[j]
                im = sim[j] * (x - xp[j]) + fim[j]
                if re != re:  # NaN one way: the other (np.interp's order)
                    re = sre[j] * (x - xp[j + 1]) + fre[j + 1]
                    if re != re and fre[j] == fre[j + 1]:
                        re = fre[j]
                if im != im:
                    im = sim[j] * (x - xp[j + 1]) + fim[j + 1]
                    if im != im and fim[j] == fim[j + 1]:
                        im = fim[j]
        if i == 0:
            jj[0] = j
        ore[i] = re
        oim[i] = im


@_inline
def _slopes(xp, fre, fim, sre, sim):  # pragma: no cover - compiled
    for i in range(xp.shape[0] - 1):
        inv = 1.0 / (xp[i + 1] - xp[i])
        sre[i] = (fre[i + 1] - fre[i]) * inv
        sim[i] = (fim[i + 1] - fim[i]) * inv


@_inline
def _cabs(re, im):  # pragma: no cover - compiled
    """np.abs of a complex128 (numpy's SIMD loop: larger * sqrt(fma(r, r, 1)), r = smaller / larger)."""
    a = abs(re)
    b = abs(im)
    if a == np.inf or b == np.inf:
        return np.inf
    if a != a or b != b:
        return np.nan
    big = a if a > b else b
    small = b if b < a else a
    if big == 0.0 or small == np.inf:
        r = 0.0
    else:
        r = small / big
    return np.sqrt(_fma(r, r, 1.0)) * big


@_jit()
def _place(s, c, s0, xp, fre, fim, ox, oy, oi, s_abs, relative, bounds):  # pragma: no cover - compiled
    """Car ``c``'s rollouts ``s[:, c, :]`` (time-major, from its start) moved to ``s0`` along the
    path ``(xp, fre + 1j fim)`` (``Polyline._extended``): ``s_abs`` (N+1, K) = ``s[:, c] + s0``;
    ``ox[oi, :, :K]``, ``oy[oi, :, :K]`` = ``Polyline.positions_complex(s_abs)`` bit for bit, less
    the first position (rollout 0 at time 0) when ``relative`` (then in the arrays' dtype: a
    float32 array gets ``(x - x0).astype(float32)``); ``bounds[oi, n]`` = (min x, max x, min y,
    max y) over the rollouts at time n, absolute, float64. Returns the first position."""
    n1 = s.shape[0]
    K = s.shape[2]
    L = xp.shape[0]
    sre = np.empty(L - 1)
    sim = np.empty(L - 1)
    _slopes(xp, fre, fim, sre, sim)
    x_first = xp[0]
    x_last = xp[L - 1]
    js = np.zeros(K, np.int64)  # each rollout's segment: its arc length grows with time
    o_x = 0.0
    o_y = 0.0
    for n in range(n1):  # time-major: one time of every rollout, contiguous
        b0 = np.inf
        b1 = -np.inf
        b2 = np.inf
        b3 = -np.inf
        for k in range(K):
            x = s[n, c, k] + s0
            s_abs[n, k] = x
            if x != x:  # np.interp's cases, in its order
                re = x
                im = 0.0
            elif x > x_last:
                re = fre[L - 1]
                im = fim[L - 1]
            elif x < x_first:
                re = fre[0]
                im = fim[0]
            else:
                j = js[k]
                while j < L - 1 and xp[j + 1] <= x:
                    j += 1
                while j > 0 and xp[j] > x:
                    j -= 1
                js[k] = j
                if j == L - 1 or xp[j] == x:
                    re = fre[j]
                    im = fim[j]
                else:
                    re = sre[j] * (x - xp[j]) + fre[j]
                    im = sim[j] * (x - xp[j]) + fim[j]
                    if re != re:  # NaN one way: the other
                        re = sre[j] * (x - xp[j + 1]) + fre[j + 1]
                        if re != re and fre[j] == fre[j + 1]:
                            re = fre[j]
                    if im != im:
                        im = sim[j] * (x - xp[j + 1]) + fim[j + 1]
                        if im != im and fim[j] == fim[j + 1]:
                            im = fim[j]
            if n == 0 and k == 0 and relative:
                o_x = re
                o_y = im
            b0 = re if re < b0 else b0
            b1 = re if re > b1 else b1
            b2 = im if im < b2 else b2
            b3 = im if im > b3 else b3
            ox[oi, n, k] = re - o_x
            oy[oi, n, k] = im - o_y
        bounds[oi, n, 0] = b0
        bounds[oi, n, 1] = b1
        bounds[oi, n, 2] = b2
        bounds[oi, n, 3] = b3
    return o_x, o_y


@_jit()
def _headings_split(s_abs, rows, xp, fre, fim, ux, uy, ui, col0):  # pragma: no cover - compiled
    """``ux + 1j uy`` at ``[ui, n, col0 + k]`` = ``rewards.path_headings(path, s_abs)[n, k]`` at the times ``rows[n]``
    (the chord from s - 1 to s + 1 over its np.abs; a chord under 1e-9 m: +x), ``1`` elsewhere;
    the quotient as numpy's complex division by ``abs + 0j`` (Smith's: times 1 / abs). ``ux``,
    ``uy`` of any float dtype (float32: the float64 values cast)."""
    n1, K = s_abs.shape
    L = xp.shape[0]
    sre = np.empty(L - 1)
    sim = np.empty(L - 1)
    _slopes(xp, fre, fim, sre, sim)
    x_first = xp[0]
    x_last = xp[L - 1]
    jp = np.zeros(K, np.int64)  # each rollout's segments at s + 1 and s - 1 (time-major)
    jm = np.zeros(K, np.int64)
    for n in range(n1):
        if not rows[n]:
            for k in range(K):
                ux[ui, n, col0 + k] = 1.0
                uy[ui, n, col0 + k] = 0.0
            continue
        for k in range(K):
            x = s_abs[n, k]
            qp = x + 1.0
            qm = x - 1.0
            if qp != qp:  # np.interp's cases, in its order
                pre = qp
                pim = 0.0
            elif qp > x_last:
                pre = fre[L - 1]
                pim = fim[L - 1]
            elif qp < x_first:
                pre = fre[0]
                pim = fim[0]
            else:
                j = jp[k]
                while j < L - 1 and xp[j + 1] <= qp:
                    j += 1
                while j > 0 and xp[j] > qp:
                    j -= 1
                jp[k] = j
                if j == L - 1 or xp[j] == qp:
                    pre = fre[j]
                    pim = fim[j]
                else:
                    pre = sre[j] * (qp - xp[j]) + fre[j]
                    pim = sim[j] * (qp - xp[j]) + fim[j]
                    if pre != pre:
                        pre = sre[j] * (qp - xp[j + 1]) + fre[j + 1]
                        if pre != pre and fre[j] == fre[j + 1]:
                            pre = fre[j]
                    if pim != pim:
                        pim = sim[j] * (qp - xp[j + 1]) + fim[j + 1]
                        if pim != pim and fim[j] == fim[j + 1]:
                            pim = fim[j]
            if qm != qm:  # np.interp's cases, in its order
                mre = qm
                mim = 0.0
            elif qm > x_last:
                mre = fre[L - 1]
                mim = fim[L - 1]
            elif qm < x_first:
                mre = fre[0]
                mim = fim[0]
            else:
                j = jm[k]
                while j < L - 1 and xp[j + 1] <= qm:
                    j += 1
                while j > 0 and xp[j] > qm:
                    j -= 1
                jm[k] = j
                if j == L - 1 or xp[j] == qm:
                    mre = fre[j]
                    mim = fim[j]
                else:
                    mre = sre[j] * (qm - xp[j]) + fre[j]
                    mim = sim[j] * (qm - xp[j]) + fim[j]
                    if mre != mre:
                        mre = sre[j] * (qm - xp[j + 1]) + fre[j + 1]
                        if mre != mre and fre[j] == fre[j + 1]:
                            mre = fre[j]
                    if mim != mim:
                        mim = sim[j] * (qm - xp[j + 1]) + fim[j + 1]
                        if mim != mim and fim[j] == fim[j + 1]:
                            mim = fim[j]
            dre = pre - mre
            dim = pim - mim
            mag = _cabs(dre, dim)
            if mag > 1e-9:
                rat = 0.0 / mag
                scl = 1.0 / (mag + 0.0 * rat)
                ux[ui, n, col0 + k] = (dre + dim * rat) * scl
                uy[ui, n, col0 + k] = (dim - dre * rat) * scl
            else:
                ux[ui, n, col0 + k] = 1.0
                uy[ui, n, col0 + k] = 0.0


_HEADINGS_EXACT: bool | None = None


def headings_exact() -> bool:
    """Whether the compiled headings reproduce numpy's complex absolute and division here (they
    follow numpy's SIMD loops; a numpy built or dispatched otherwise may differ): probed once on
    random chords against ``rewards.path_headings``'s own operations; False: use numpy."""
    global _HEADINGS_EXACT
    if _HEADINGS_EXACT is None:
        if not _HAVE_NUMBA:
            _HEADINGS_EXACT = False
            return False
        rng = np.random.default_rng(12345)
        ok = True
        for scale in (1e-3, 1.0, 40.0):
            xp = np.cumsum(rng.uniform(0.1, 3.0, 64))
            fp = (rng.normal(size=64) + 1j * rng.normal(size=64)) * scale
            s = rng.uniform(xp[0] - 5.0, xp[-1] + 5.0, size=(7, 97))
            d = np.interp(s + 1.0, xp, fp) - np.interp(s - 1.0, xp, fp)
            mag = np.abs(d)
            good = mag > 1e-9
            want = d / np.where(good, mag, 1.0)
            want[~good] = 1.0 + 0j
            gx, gy = np.empty((1, 7, 97)), np.empty((1, 7, 97))
            _headings_split(s, np.ones(7, np.bool_), xp, fp.real.copy(), fp.imag.copy(), gx, gy, 0, 0)
            same = np.array_equal(gx[0].view(np.int64), want.real.view(np.int64))
            ok = ok and same and bool(np.array_equal(gy[0].view(np.int64), want.imag.view(np.int64)))
        _HEADINGS_EXACT = ok
        if not ok:
            log.warning("compiled path headings differ from numpy's here: using numpy's")
    return _HEADINGS_EXACT


def place(
    s_tm: np.ndarray,
    car: int,
    s0: float,
    path: Any,
    out_x: np.ndarray,
    out_y: np.ndarray,
    index: int,
    s_abs: np.ndarray,
    relative: bool = False,
    bounds: np.ndarray | None = None,
) -> tuple[float, float]:
    """Positions of car ``car``'s rollouts ``s_tm`` (N+1, C, K) from arc length ``s0`` along
    ``path`` (a ``game.Polyline``) into ``out_x[index, :, :K]``, ``out_y[index, :, :K]``;
    ``s_abs`` (N+1, K) gets the absolute arc lengths. Bit for bit ``path.positions_complex``;
    ``relative``: less the first position (returned), cast to the outputs' dtype; ``bounds``
    (any, N+1, 4): at ``index`` the absolute (min x, max x, min y, max y) per time."""
    xp, fre, fim = _path_parts(path)
    if bounds is None:
        bounds = np.empty((index + 1, s_tm.shape[0], 4))
    o = _place(
        s_tm, int(car), float(s0), xp, fre, fim, out_x, out_y, int(index), s_abs, bool(relative), bounds
    )
    return float(o[0]), float(o[1])


def headings(s_abs: np.ndarray, rows: np.ndarray, path: Any, out: Any, index: int, col0: int = 0) -> None:
    """``out[index, :, col0:col0 + K]`` = unit headings along ``path`` at ``s_abs`` (N+1, K) at the
    times ``rows`` (bool (N+1,)), ``1`` elsewhere: ``rewards.path_headings`` bit for bit. ``out``:
    a complex array, or a pair (x, y) of real ones (float32: the values cast)."""
    xp, fre, fim = _path_parts(path)
    r = np.ascontiguousarray(rows, np.bool_)
    if isinstance(out, tuple):
        _headings_split(s_abs, r, xp, fre, fim, out[0], out[1], int(index), int(col0))
        return
    n1, K = s_abs.shape
    ux, uy = np.empty((1, n1, K)), np.empty((1, n1, K))
    _headings_split(s_abs, r, xp, fre, fim, ux, uy, 0, 0)
    view = out[index, :, col0 : col0 + K]
    view.real, view.imag = ux[0], uy[0]


def _path_parts(path: Any) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(arc lengths, x, y) of ``path._extended()``, contiguous, kept on the path (it is immutable)."""
    parts = path.__dict__.get("_ext_parts")
    if parts is None:
        xp, fp = path._extended()
        parts = (xp, np.ascontiguousarray(fp.real), np.ascontiguousarray(fp.imag))
        object.__setattr__(path, "_ext_parts", parts)
    return parts


# ------------------------------------------------------------------ a pair's conflict point (rewards)
@_inline
def _arrival(s, v, s_star, dt, min_speed, never, out):  # pragma: no cover - compiled
    """``rewards.arrival_times(s, v, s_star, dt)`` into ``out`` (R,), in its operations."""
    n1, R = s.shape
    for r in range(R):
        idx = -1
        for n in range(n1):
            if s[n, r] >= s_star:
                idx = n
                break
        if idx == 0:
            out[r] = 0.0
        elif idx > 0:
            sa = s[idx - 1, r]
            sb = s[idx, r]
            frac = (s_star - sa) / (sb - sa) if sb > sa else 0.0
            frac = frac if frac > 0.0 else 0.0
            frac = frac if frac < 1.0 else 1.0
            out[r] = (float(idx - 1) + frac) * dt
        else:
            vn = v[n1 - 1, r]
            rest = (s_star - s[n1 - 1, r]) / (vn if vn > min_speed else min_speed)
            late = (n1 - 1) * dt + rest if vn >= min_speed else never
            out[r] = late if late < never else never


@_inline
def _cv_time(dist, v0, min_speed, never):  # pragma: no cover - compiled
    if dist <= 0:
        return 0.0
    return dist / v0 if v0 >= min_speed else never


@_jit()
def _conflict_pair(
    sh, zhr, zhi, box_h, sr, zrr, zri, box_r, eps, s_h, v_h, s_r, v_r, dt, min_speed, never, t_h, t_r
):  # pragma: no cover - compiled
    """``NegotiationModel._conflict_times_of``: the first human sample within ``eps`` of the
    other's samples (``rewards.conflict_point_sampled``: the distance as numpy's np.abs, the
    other's closest sample the first minimum), then both sets' arrival times there into ``t_h``,
    ``t_r``. Returns 0 (no conflict point), 1 (human first at constant speeds) or 2 (robot first)."""
    hx0, hx1, hy0, hy1 = box_h[0], box_h[1], box_h[2], box_h[3]
    rx0, rx1, ry0, ry1 = box_r[0], box_r[1], box_r[2], box_r[3]
    if hx0 - rx1 > eps or rx0 - hx1 > eps or hy0 - ry1 > eps or ry0 - hy1 > eps:
        return 0
    nh = sh.shape[0]
    nr = sr.shape[0]
    hit = -1
    for i in range(nh):
        for j in range(nr):
            dx = zhr[i] - zrr[j]
            dy = zhi[i] - zri[j]
            if abs(dx) > eps or abs(dy) > eps:  # |d| >= max(|dx|, |dy|): not within eps
                continue
            if _cabs(dx, dy) <= eps:
                hit = i
                break
        if hit >= 0:
            break
    if hit < 0:
        return 0
    best = 0
    dbest = np.inf
    for j in range(nr):
        d = _cabs(zhr[hit] - zrr[j], zhi[hit] - zri[j])
        if d < dbest or (d != d and dbest == dbest):  # the first minimum (a NaN first of all)
            dbest = d
            best = j
            if d != d:
                break
    cp_h = sh[hit]
    cp_r = sr[best]
    _arrival(s_h, v_h, cp_h, dt, min_speed, never, t_h)
    _arrival(s_r, v_r, cp_r, dt, min_speed, never, t_r)
    first_h = _cv_time(cp_h - s_h[0, 0], v_h[0, 0], min_speed, never) < _cv_time(
        cp_r - s_r[0, 0], v_r[0, 0], min_speed, never
    )
    return HUMAN_FIRST if first_h else ROBOT_FIRST


def conflict_pair(
    side_h: tuple[Any, ...],
    side_r: tuple[Any, ...],
    eps_m: float,
    dt_s: float,
    min_speed_mps: float,
    never_s: float,
    t_h: np.ndarray,
    t_r: np.ndarray,
) -> int:
    """A pair's conflict flag (``NO_CONFLICT``, ``HUMAN_FIRST``, ``ROBOT_FIRST``) and arrival times
    (into ``t_h`` (K,), ``t_r`` (M+1,)) from each car's side (``NegotiationModel._conflict_side``:
    absolute arc lengths and speeds (N+1, R), samples' arc lengths and complex positions, their
    box, and optionally their x, y and box as arrays); the same numbers as ``_conflict_times_of``
    where :func:`headings_exact` holds."""
    h, r = _side_parts(side_h), _side_parts(side_r)
    flag = _conflict_pair(
        h[2], h[5], h[6], h[7], r[2], r[5], r[6], r[7], float(eps_m),
        h[0], h[1], r[0], r[1], float(dt_s), float(min_speed_mps), float(never_s), t_h, t_r,
    )  # fmt: skip
    return int(flag)


def _side_parts(side: tuple[Any, ...]) -> tuple[Any, ...]:
    """A side with its samples' x, y and box as contiguous arrays (indices 5, 6, 7), made here
    when the caller has not (``NegotiationModel._conflict_side(..., parts=True)`` does)."""
    if len(side) >= 8:
        return side
    zs = side[3]
    return (
        *side[:5],
        np.ascontiguousarray(zs.real),
        np.ascontiguousarray(zs.imag),
        np.asarray(side[4], np.float64),
    )


# ------------------------------------------------------------------ rollouts with their own features
@_jit()
def _rollouts_own(v0, lo, width, unit_tm, dt, v_max, horizon, v, s, feat):  # pragma: no cover
    """:func:`_rollouts` (v, s) and ``rewards.own_features_tm`` of them (``feat`` (C*K, 5)) in
    one pass, each in its operations and order: progress (s_N - s_0) / T, the mean squares of
    the accelerations, of their differences over dt^2, of the speeds after t = 0 and of their
    change from v_0 (np.einsum's sums: in time order from 0, no fused multiply-adds)."""
    n1, K = unit_tm.shape
    C = v0.shape[0]
    N = n1 - 1
    half = 0.5 * dt
    inv_dt = 1.0 / dt
    jerk_norm = (N - 1) * dt * dt
    # time outer, rollouts inner: every rollout's own chain of operations is unchanged, and the
    # rollouts of one car are independent, so the inner loop runs across them (SIMD)
    x = np.empty(K)
    acc_s = np.empty(K)
    sa = np.empty(K)
    sj = np.empty(K)
    sv = np.empty(K)
    sd = np.empty(K)
    a_prev = np.empty(K)
    for c in range(C):
        c0 = c * K
        x0 = v0[c]
        x0 = x0 if x0 > 0.0 else 0.0
        x0 = x0 if x0 < v_max else v_max
        w = width[c]
        lc = lo[c]
        for k in range(K):
            x[k] = x0
            v[0, c0 + k] = x0
            s[0, c0 + k] = 0.0
            acc_s[k] = 0.0
            sa[k] = 0.0
            sj[k] = 0.0
            sv[k] = 0.0
            sd[k] = 0.0
            a_prev[k] = 0.0
        for n in range(N):
            for k in range(K):
                xk = x[k]
                adt = (unit_tm[n, k] * w + lc) * dt
                y = xk + adt
                y = y if y > 0.0 else 0.0
                y = y if y < v_max else v_max
                v[n + 1, c0 + k] = y
                ak = acc_s[k] + (y + xk) * half
                acc_s[k] = ak
                s[n + 1, c0 + k] = ak
                a = (y - xk) * inv_dt
                sa[k] = sa[k] + a * a
                jd = a - a_prev[k]
                sj[k] = sj[k] + (jd * jd if n > 0 else 0.0)
                a_prev[k] = a
                sv[k] = sv[k] + y * y
                dv = y - x0
                sd[k] = sd[k] + dv * dv
                x[k] = y
        for k in range(K):
            col = c0 + k
            feat[col, 0] = (acc_s[k] - 0.0) / horizon
            feat[col, 1] = sa[k] / N
            feat[col, 2] = sj[k] / jerk_norm if N > 1 else 0.0
            feat[col, 3] = sv[k] / N
            feat[col, 4] = sd[k] / N


def speed_profiles_own(
    v0_mps: np.ndarray,
    lo: np.ndarray,
    width: np.ndarray,
    unit_tm: np.ndarray,
    dt_s: float,
    v_max_mps: float,
    horizon_s: float,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(v, s (N+1, C*K), own features (C*K, 5)): :func:`speed_profiles` and
    ``rewards.own_features_tm`` of its result, compiled in one pass (the same numbers)."""
    unit = np.ascontiguousarray(unit_tm, np.float64)
    n1, K = unit.shape
    v0 = np.ascontiguousarray(v0_mps, np.float64).reshape(-1)
    C = v0.shape[0]
    v, s, feat = np.empty((n1, C * K)), np.empty((n1, C * K)), np.empty((C * K, 5))
    _rollouts_own(
        v0,
        np.ascontiguousarray(lo, np.float64).reshape(C),
        np.ascontiguousarray(width, np.float64).reshape(C),
        unit,
        float(dt_s),
        float(v_max_mps),
        float(horizon_s),
        v,
        s,
        feat,
    )
    return v, s, feat


# ------------------------------------------------------------------ paths (game.Polyline, plan_rollout)
_MIN_SEG_M = 1e-6  # game._MIN_SEG_M


@_jit()
def _polyline(xy, out_pts, out_s):  # pragma: no cover - compiled
    """``game.Polyline.from_xy`` of finite ``xy`` (N >= 2, 2) with at least two points left: the
    points (repeats dropped) into ``out_pts``, arc lengths into ``out_s``; returns how many, or 0
    when fewer than two are left (the caller's numpy path decides)."""
    N = xy.shape[0]
    seg = np.empty(N - 1)
    every = True
    for i in range(N - 1):
        seg[i] = np.hypot(xy[i + 1, 0] - xy[i, 0], xy[i + 1, 1] - xy[i, 1])
        if not seg[i] > _MIN_SEG_M:
            every = False
    m = 0
    for i in range(N):
        if i == 0 or seg[i - 1] > _MIN_SEG_M:
            out_pts[m, 0] = xy[i, 0]
            out_pts[m, 1] = xy[i, 1]
            m += 1
    if m < 2:
        return 0
    out_s[0] = 0.0
    acc = 0.0
    for i in range(m - 1):
        if every:
            d = seg[i]
        else:
            d = np.hypot(out_pts[i + 1, 0] - out_pts[i, 0], out_pts[i + 1, 1] - out_pts[i, 1])
        acc = acc + d
        out_s[i + 1] = acc
    return m


@_jit()
def _extend(pts, s, ext_m, out_s, out_pts):  # pragma: no cover - compiled
    """``game.Polyline._extended``'s arc lengths and vertices (before the complex numbers): the
    end tangents (difference over arc length) continued ``ext_m`` beyond both ends."""
    m = pts.shape[0]
    ds0 = s[1] - s[0]
    ds1 = s[m - 1] - s[m - 2]
    d0x = (pts[1, 0] - pts[0, 0]) / ds0
    d0y = (pts[1, 1] - pts[0, 1]) / ds0
    d1x = (pts[m - 1, 0] - pts[m - 2, 0]) / ds1
    d1y = (pts[m - 1, 1] - pts[m - 2, 1]) / ds1
    out_pts[0, 0] = pts[0, 0] - ext_m * d0x
    out_pts[0, 1] = pts[0, 1] - ext_m * d0y
    out_s[0] = s[0] - ext_m
    for i in range(m):
        out_pts[i + 1, 0] = pts[i, 0]
        out_pts[i + 1, 1] = pts[i, 1]
        out_s[i + 1] = s[i]
    out_pts[m + 1, 0] = pts[m - 1, 0] + ext_m * d1x
    out_pts[m + 1, 1] = pts[m - 1, 1] + ext_m * d1y
    out_s[m + 1] = s[m - 1] + ext_m


@_jit()
def _project_s(pts, s, px, py):  # pragma: no cover - compiled
    """``game.Polyline.project_s``: the arc length of the closest point to (px, py), in its
    operations (squared lengths floored at 1e-18, the parameter clipped to [0, 1], the first
    closest segment)."""
    best = 0
    dbest = np.inf
    t_best = 0.0
    l2_best = 1.0
    for i in range(pts.shape[0] - 1):
        ax = pts[i, 0]
        ay = pts[i, 1]
        dx = pts[i + 1, 0] - ax
        dy = pts[i + 1, 1] - ay
        l2 = dx * dx + dy * dy
        l2 = l2 if l2 > 1e-18 else 1e-18
        t = ((px - ax) * dx + (py - ay) * dy) / l2
        t = t if t > 0.0 else 0.0
        t = t if t < 1.0 else 1.0
        qx = ax + t * dx - px
        qy = ay + t * dy - py
        d = qx * qx + qy * qy
        if d < dbest or (d != d and dbest == dbest):
            dbest = d
            best = i
            t_best = t
            l2_best = l2
            if d != d:
                break
    return s[best] + t_best * np.sqrt(l2_best)


@_inline
def _interp_real(x, xp, fp):  # pragma: no cover - compiled
    """np.interp(x, xp, fp) of one value (float fp; numpy's arr_interp arithmetic)."""
    L = xp.shape[0]
    if x != x:
        return x
    if x > xp[L - 1]:
        return fp[L - 1]
    if x < xp[0]:
        return fp[0]
    lo = 0
    hi = L
    while lo < hi:  # the largest j with xp[j] <= x
        mid = (lo + hi) >> 1
        if x >= xp[mid]:
            lo = mid + 1
        else:
            hi = mid
    j = lo - 1
    if j == L - 1 or xp[j] == x:
        return fp[j]
    slope = (fp[j + 1] - fp[j]) / (xp[j + 1] - xp[j])
    r = slope * (x - xp[j]) + fp[j]
    if r != r:
        r = slope * (x - xp[j + 1]) + fp[j + 1]
        if r != r and fp[j] == fp[j + 1]:
            r = fp[j]
    return r


@_jit()
def _plan_grid(t, xy, sp, n_steps, dt, v_max, s_grid, v_grid, a_grid):  # pragma: no cover
    """``game.plan_rollout``'s numbers for a checked, moving plan: arc length (``s_at``: the
    cumulative chord lengths, linear between the plan's times, continued at the end speeds
    outside them) and speed (clipped) on the grid tau_n = n dt, and the accelerations (diff / dt).
    Returns the plan's length (the caller treats <= 1e-6 m as standing)."""
    N = t.shape[0]
    s_at = np.empty(N)
    s_at[0] = 0.0
    acc = 0.0
    for i in range(N - 1):
        acc = acc + np.hypot(xy[i + 1, 0] - xy[i, 0], xy[i + 1, 1] - xy[i, 1])
        s_at[i + 1] = acc
    t0 = t[0]
    t1 = t[N - 1]
    for n in range(n_steps + 1):
        tau = n * dt
        x = _interp_real(tau, t, s_at)
        lo = tau - t0
        lo = lo if lo < 0.0 else 0.0
        hi = tau - t1
        hi = hi if hi > 0.0 else 0.0
        s_grid[n] = x + lo * sp[0] + hi * sp[N - 1]
        v = _interp_real(tau, t, sp)
        v = v if v > 0.0 else 0.0
        v = v if v < v_max else v_max
        v_grid[n] = v
    for n in range(n_steps):
        a_grid[n] = (v_grid[n + 1] - v_grid[n]) / dt
    return s_at[N - 1]


@_jit()
def _conflict_samples(s, v, tau_c, step, max_reach, xp, fre, fim):  # pragma: no cover - compiled
    """``NegotiationModel._conflict_side``'s samples (``rewards.conflict_samples``): the reach
    (the farthest rollout's distance plus ``tau_c`` at the largest final speed, clipped to
    [0, max_reach]), arc lengths s0 + i step (np.arange's values) and their positions along the
    path, and the samples' box. Returns (ss, x, y, box (4,))."""
    n1, R = s.shape
    s0 = s[0, 0]
    s_far = s[n1 - 1, 0]
    v_far = v[n1 - 1, 0]
    for r in range(1, R):
        s_far = s_far if s_far >= s[n1 - 1, r] else s[n1 - 1, r]
        v_far = v_far if v_far >= v[n1 - 1, r] else v[n1 - 1, r]
    reach = s_far - s0 + tau_c * v_far
    rr = reach if reach >= 0.0 else 0.0
    rr = rr if rr <= max_reach else max_reach
    m = int(np.ceil((rr + step - 0.0) / step))
    m = m if m > 0 else 0
    ss = np.empty(m)
    for i in range(m):
        ss[i] = s0 + (0.0 + i * step if i >= 2 else (0.0 if i == 0 else 0.0 + step))
    L = xp.shape[0]
    sre = np.empty(L - 1)
    sim = np.empty(L - 1)
    _slopes(xp, fre, fim, sre, sim)
    zr = np.empty(m)
    zi = np.empty(m)
    jj = np.zeros(1, np.int64)
    _interp_seq(ss, m, xp, fre, fim, sre, sim, zr, zi, jj)
    box = np.empty(4)
    if m:
        box[0] = zr.min()
        box[1] = zr.max()
        box[2] = zi.min()
        box[3] = zi.max()
    return ss, zr, zi, box


def conflict_samples(
    s: np.ndarray, v: np.ndarray, path: Any, tau_c_s: float, step_m: float, max_reach_m: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(ss, x, y, box) of one car's conflict samples along ``path`` from its rollouts ``s``, ``v``
    (N+1, R, absolute arc lengths): ``rewards.conflict_samples`` at ``rewards.conflict_reach``,
    bit for bit, with ``rewards.samples_box``'s box as an array."""
    xp, fre, fim = _path_parts(path)
    return _conflict_samples(
        np.ascontiguousarray(s, np.float64), np.ascontiguousarray(v, np.float64), float(tau_c_s),
        float(step_m), float(max_reach_m), xp, fre, fim,
    )  # fmt: skip


@_jit()
def _conflict_frame(
    ph, pe, hs, hzx, hzy, ho, hb, SH, VH, rs, rzx, rzy, ro, rb, SR, VR, eps, dt, min_speed, never,
    flags, t_h, t_r,
):  # fmt: skip  # pragma: no cover - compiled
    """:func:`_conflict_pair` of every pair of a frame: pair p's human ``ph[p]`` (samples
    ``hs[ho[h]:ho[h+1]]`` etc., box ``hb[h]``, arc lengths ``SH[h]`` (N+1, K), speeds ``VH[:, h]``)
    against its ego ``pe[p]`` (the same with ``r``; ``SR[e]``, ``VR[e]`` (N+1, M+1))."""
    for p in range(ph.shape[0]):
        h = ph[p]
        e = pe[p]
        a0 = ho[h]
        a1 = ho[h + 1]
        b0 = ro[e]
        b1 = ro[e + 1]
        flags[p] = _conflict_pair(
            hs[a0:a1], hzx[a0:a1], hzy[a0:a1], hb[h], rs[b0:b1], rzx[b0:b1], rzy[b0:b1], rb[e], eps,
            SH[h], VH[:, h], SR[e], VR[e], dt, min_speed, never, t_h[p], t_r[p],
        )  # fmt: skip


def conflict_frame(
    pair_human: np.ndarray,
    pair_ego: np.ndarray,
    samples_h: Sequence[tuple[np.ndarray, ...]],
    samples_r: Sequence[tuple[np.ndarray, ...]],
    s_h: np.ndarray,
    v_h: np.ndarray,
    s_r: np.ndarray,
    v_r: np.ndarray,
    eps_m: float,
    dt_s: float,
    min_speed_mps: float,
    never_s: float,
    flags: np.ndarray,
    t_h: np.ndarray,
    t_r: np.ndarray,
) -> None:
    """:func:`conflict_pair` of every pair of a frame in one call: ``samples_h``/``samples_r`` per
    car :func:`conflict_samples`' (ss, x, y, box); ``s_h`` (H, N+1, K) and ``v_h`` (N+1, H, K) the
    humans' arc lengths and speeds, ``s_r``, ``v_r`` (E, N+1, M+1) the egos' (plan as column M);
    writes ``flags`` (P,), ``t_h`` (P, K), ``t_r`` (P, M+1)."""

    def cat(samples: Sequence[tuple[np.ndarray, ...]]) -> tuple[np.ndarray, ...]:
        off = np.zeros(len(samples) + 1, np.int64)
        np.cumsum([len(x[0]) for x in samples], out=off[1:])
        return (
            np.concatenate([x[0] for x in samples]),
            np.concatenate([x[1] for x in samples]),
            np.concatenate([x[2] for x in samples]),
            off,
            np.stack([x[3] for x in samples]),
        )

    hs, hzx, hzy, ho, hb = cat(samples_h)
    rs, rzx, rzy, ro, rb = cat(samples_r)
    _conflict_frame(
        np.ascontiguousarray(pair_human, np.int64), np.ascontiguousarray(pair_ego, np.int64),
        hs, hzx, hzy, ho, hb, s_h, v_h, rs, rzx, rzy, ro, rb, s_r, v_r,
        float(eps_m), float(dt_s), float(min_speed_mps), float(never_s), flags, t_h, t_r,
    )  # fmt: skip
