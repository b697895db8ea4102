"""The CPU fast path of the solver: one compiled pass over the grid per Runge–Kutta stage.

For the 5-D relative car model, a stage computes at every node the upwind derivatives of all five
dimensions (first order, ENO2 or WENO3, the formulas of ``finite_differences``), the
Lax–Friedrichs dissipation, the closed-form Hamiltonian (``systems.RelativeSystem``), min(0, ·)
and the stage update ``out = c_base * base + c_new * (src + h * L(src))`` — in float32, without a
grid-sized temporary. The grid is visited plane by plane: a plane is the contiguous (v_r, v_h)
block at fixed (b, x, y, psi); its neighbours along x, y, psi are whole planes (ghost planes
beyond the x, y ends), and along v_r, v_h it is copied once into a small padded buffer with
ghost nodes. Every loop over a plane is branch-light, contiguous code the compiler vectorises.
Planes are spread over threads (numba ``prange``). Results equal the torch path's to float32
rounding (the order of a few additions differs).

Boundaries as ``finite_differences.pad``: periodic dimensions wrap; the others extrapolate away
from zero, ghost j beyond an end = end + j * sign(end) * |end - neighbour|.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numba
import numpy as np
from numba import prange

__all__ = ["SPACE_CODES", "FusedTables", "fused_stage", "max_threads", "set_threads"]

log = logging.getLogger(__name__)

#: scheme name -> the kernel's integer code
SPACE_CODES = {"first": 0, "eno2": 1, "weno3": 2}

_F32 = np.float32
_WENO_EPS = np.float32(1e-6)  # finite_differences.WENO_EPS


@dataclass(frozen=True)
class FusedTables:
    """What the kernel needs of the relative system, as small contiguous float32 arrays.

    Coordinates ``x`` (n0), ``y`` (n1), ``vr`` (n3); ``vh_cos``/``vh_sin`` (n2, n4) = v_h cos/sin psi;
    per v_r the steering bound's ``sm``/``cm``/``tm`` (sin, cos, tan) and the saturated robot
    acceleration ``r_lo``/``r_hi``; per member ``h_lo``/``h_hi`` (B, n4) and ``om_lo``/``om_hi`` (B,);
    ``alphas``: per dimension the dissipation on its compressed axes, expanded over (v_r, v_h) so that
    a plane's coefficients are contiguous (shape (m0, m1, m2, n3, n4), m_k = n_k or 1).
    """

    x: np.ndarray
    y: np.ndarray
    vr: np.ndarray
    vh_cos: np.ndarray
    vh_sin: np.ndarray
    sm: np.ndarray
    cm: np.ndarray
    tm: np.ndarray
    r_lo: np.ndarray
    r_hi: np.ndarray
    h_lo: np.ndarray
    h_hi: np.ndarray
    om_lo: np.ndarray
    om_hi: np.ndarray
    inv_lr: float
    alphas: tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]

    def select(self, indices: list[int]) -> FusedTables:
        """The tables of some batch members (the dissipation stays shared)."""
        idx = np.asarray(indices, dtype=np.int64)
        return FusedTables(self.x, self.y, self.vr, self.vh_cos, self.vh_sin, self.sm, self.cm, self.tm,
                           self.r_lo, self.r_hi, np.ascontiguousarray(self.h_lo[idx]),
                           np.ascontiguousarray(self.h_hi[idx]), np.ascontiguousarray(self.om_lo[idx]),
                           np.ascontiguousarray(self.om_hi[idx]), self.inv_lr, self.alphas)


def max_threads() -> int:
    """The most threads the kernel can use (numba's pool: the CPU count unless NUMBA_NUM_THREADS says less)."""
    return int(numba.config.NUMBA_NUM_THREADS)


def set_threads(threads: int) -> int:
    """Set numba's thread count for the next kernels (0: all it has); returns the previous count."""
    old = numba.get_num_threads()
    numba.set_num_threads(max(1, min(threads, numba.config.NUMBA_NUM_THREADS)) if threads > 0
                          else numba.config.NUMBA_NUM_THREADS)
    return old


def _jit(**kw):
    def wrap(fn):
        try:
            return numba.njit(cache=True, nogil=True, **kw)(fn)
        except RuntimeError as exc:  # no writable cache directory: compile once per process
            log.warning("solver kernel %s is compiled without a disk cache (%s); set NUMBA_CACHE_DIR",
                        fn.__name__, exc)
            return numba.njit(nogil=True, **kw)(fn)
    return wrap


@numba.njit(inline="always")
def _sign(v):
    if v > 0:
        return _F32(1.0)
    if v < 0:
        return _F32(-1.0)
    return _F32(0.0)


@numba.njit(inline="always")
def _line(q0, o0, q1, o1, q2, o2, q3, o3, q4, o4, n, inv_dx, space, al, oal, pm, opm, diss, odiss, first):
    """Derivatives along one dimension for ``n`` nodes whose stencil values (offsets -2..2) are
    ``q_k[o_k + e]``: the mean of p-, p+ into ``pm[opm + e]`` and alpha * (p+ - p-) added to
    ``diss[odiss + e]`` (stored when ``first``)."""
    half = _F32(0.5)
    if space == 0:
        for e in range(n):
            c = q2[o2 + e]
            left = (c - q1[o1 + e]) * inv_dx
            right = (q3[o3 + e] - c) * inv_dx
            pm[opm + e] = (left + right) * half
            j = (right - left) * al[oal + e]
            diss[odiss + e] = j if first else diss[odiss + e] + j
        return
    for e in range(n):
        vm2 = q0[o0 + e]
        vm1 = q1[o1 + e]
        v0 = q2[o2 + e]
        vp1 = q3[o3 + e]
        vp2 = q4[o4 + e]
        dm = (vm1 - vm2) * inv_dx
        d0 = (v0 - vm1) * inv_dx
        dp = (vp1 - v0) * inv_dx
        dpp = (vp2 - vp1) * inv_dx
        em = d0 - dm
        e0 = dp - d0
        ep = dpp - dp
        if space == 1:  # ENO2: the smaller second difference
            left = d0 + half * (em if abs(em) < abs(e0) else e0)
            right = dp - half * (e0 if abs(e0) < abs(ep) else ep)
        else:  # WENO3
            cen = (d0 + dp) * half
            s_m = em * em + _WENO_EPS
            s_m = s_m * s_m
            s_0 = e0 * e0 + _WENO_EPS
            s_0 = s_0 * s_0
            s_p = ep * ep + _WENO_EPS
            s_p = s_p * s_p
            wl = s_0 / (s_0 + _F32(2.0) * s_m)
            left = cen + wl * ((_F32(1.5) * d0 - half * dm) - cen)
            wr = s_0 / (s_0 + _F32(2.0) * s_p)
            right = cen + wr * ((_F32(1.5) * dp - half * dpp) - cen)
        pm[opm + e] = (left + right) * half
        j = (right - left) * al[oal + e]
        diss[odiss + e] = j if first else diss[odiss + e] + j


@numba.njit(inline="always")
def _ghost_plane(src, o_end, o_next, j, m, out, o_out):
    """Ghost plane ``j`` >= 1 nodes beyond an end: end + j * sign(end) * |end - next|."""
    fj = _F32(j)
    for e in range(m):
        a = src[o_end + e]
        out[o_out + e] = a + fj * (_sign(a) * abs(src[o_next + e] - a))


@numba.njit(inline="always")
def _fill_padded(src, o, n3, n4, periodic3, periodic4, pad):
    """The (v_r, v_h) plane at ``src[o:]`` with two ghost nodes on each side of both axes (row stride n4 + 4)."""
    w = n4 + 4
    for i3 in range(n3):
        r = (i3 + 2) * w
        for i4 in range(n4):
            pad[r + 2 + i4] = src[o + i3 * n4 + i4]
        for k in range(1, 3):
            if periodic4:
                pad[r + 2 - k] = pad[r + 2 + n4 - k]
                pad[r + 1 + n4 + k] = pad[r + 1 + k]
            else:
                a = pad[r + 2]
                pad[r + 2 - k] = a + _F32(k) * (_sign(a) * abs(pad[r + 3] - a))
                b = pad[r + 1 + n4]
                pad[r + 1 + n4 + k] = b + _F32(k) * (_sign(b) * abs(b - pad[r + n4]))
    for k in range(1, 3):
        top = (2 - k) * w
        bottom = (1 + n3 + k) * w
        for c in range(2, n4 + 2):
            if periodic3:
                pad[top + c] = pad[(2 + n3 - k) * w + c]
                pad[bottom + c] = pad[(1 + k) * w + c]
            else:
                a = pad[2 * w + c]
                pad[top + c] = a + _F32(k) * (_sign(a) * abs(pad[3 * w + c] - a))
                b = pad[(1 + n3) * w + c]
                pad[bottom + c] = b + _F32(k) * (_sign(b) * abs(b - pad[n3 * w + c]))


@_jit(parallel=True)
def _stage_kernel(src, base, out, c_base, c_new, h, space, shape, inv_dx, periodic, x, y, vr, vh_cos, vh_sin,
                  sm, cm, tm, r_lo, r_hi, h_lo, h_hi, om_lo, om_hi, inv_lr, a0, a1, a2, a3, a4, ash):
    """One stage over every node of every member: ``out = c_base*base + c_new*(src + h*min(0, H_LF(src)))``.
    Arrays are flat float32 (C order of (B, n0, n1, n2, n3, n4)); ``ash`` (5, 3) holds each alpha's
    compressed extents over (x, y, psi). ``out`` may be ``base`` (read at the same node only), never ``src``."""
    nb, n0, n1, n2, n3, n4 = shape[0], shape[1], shape[2], shape[3], shape[4], shape[5]
    m = n3 * n4
    s2 = m
    s1 = n2 * s2
    s0 = n1 * s1
    sb = n0 * s0
    w = n4 + 4
    for row in prange(nb * n0 * n1):
        b = row // (n0 * n1)
        i0 = (row // n1) % n0
        i1 = row % n1
        pad = np.empty((n3 + 4) * w, np.float32)
        ghost = np.empty(4 * m, np.float32)
        pm = np.empty(5 * m, np.float32)
        diss = np.empty(m, np.float32)
        offs = np.empty(5, np.int64)
        use_ghost = np.zeros(5, np.bool_)
        xs = x[i0]
        ys = y[i1]
        for i2 in range(n2):
            o = b * sb + i0 * s0 + i1 * s1 + i2 * s2
            # dimensions 0, 1, 2: stencils of whole planes (direct, wrapped, or ghost planes)
            for d in range(3):
                if d == 0:
                    i, n, st = i0, n0, s0
                elif d == 1:
                    i, n, st = i1, n1, s1
                else:
                    i, n, st = i2, n2, s2
                base_o = o - i * st  # offset of this line's node 0
                ng = 0
                for k in range(5):
                    j = i + k - 2
                    use_ghost[k] = False
                    if space == 0 and (k == 0 or k == 4):
                        offs[k] = o  # not read at first order
                    elif 0 <= j < n:
                        offs[k] = base_o + j * st
                    elif periodic[d]:
                        offs[k] = base_o + (j % n) * st
                    else:
                        if j < 0:
                            _ghost_plane(src, base_o, base_o + st, -j, m, ghost, ng * m)
                        else:
                            _ghost_plane(src, base_o + (n - 1) * st, base_o + (n - 2) * st, j - n + 1, m, ghost,
                                         ng * m)
                        offs[k] = ng * m
                        use_ghost[k] = True
                        ng += 1
                if d == 0:
                    al, oal = a0, ((i0 if ash[0, 0] > 1 else 0) * ash[0, 1] + (i1 if ash[0, 1] > 1 else 0)) \
                        * ash[0, 2] + (i2 if ash[0, 2] > 1 else 0)
                elif d == 1:
                    al, oal = a1, ((i0 if ash[1, 0] > 1 else 0) * ash[1, 1] + (i1 if ash[1, 1] > 1 else 0)) \
                        * ash[1, 2] + (i2 if ash[1, 2] > 1 else 0)
                else:
                    al, oal = a2, ((i0 if ash[2, 0] > 1 else 0) * ash[2, 1] + (i1 if ash[2, 1] > 1 else 0)) \
                        * ash[2, 2] + (i2 if ash[2, 2] > 1 else 0)
                q0 = ghost if use_ghost[0] else src
                q1 = ghost if use_ghost[1] else src
                q2 = src
                q3 = ghost if use_ghost[3] else src
                q4 = ghost if use_ghost[4] else src
                _line(q0, offs[0], q1, offs[1], q2, offs[2], q3, offs[3], q4, offs[4], m, inv_dx[d], space,
                      al, oal * m, pm, d * m, diss, 0, d == 0)
            # dimensions 3, 4: stencils inside the padded plane, one v_r row at a time
            _fill_padded(src, o, n3, n4, periodic[3], periodic[4], pad)
            oa3 = (((i0 if ash[3, 0] > 1 else 0) * ash[3, 1] + (i1 if ash[3, 1] > 1 else 0)) * ash[3, 2]
                   + (i2 if ash[3, 2] > 1 else 0)) * m
            oa4 = (((i0 if ash[4, 0] > 1 else 0) * ash[4, 1] + (i1 if ash[4, 1] > 1 else 0)) * ash[4, 2]
                   + (i2 if ash[4, 2] > 1 else 0)) * m
            for i3 in range(n3):
                r = (i3 + 2) * w + 2
                _line(pad, r - 2 * w, pad, r - w, pad, r, pad, r + w, pad, r + 2 * w, n4, inv_dx[3], space,
                      a3, oa3 + i3 * n4, pm, 3 * m + i3 * n4, diss, i3 * n4, False)
                _line(pad, r - 2, pad, r - 1, pad, r, pad, r + 1, pad, r + 2, n4, inv_dx[4], space,
                      a4, oa4 + i3 * n4, pm, 4 * m + i3 * n4, diss, i3 * n4, False)
            # the Hamiltonian, dissipation, min(0, .) and the stage update
            omlo = om_lo[b]
            omhi = om_hi[b]
            for i3 in range(n3):
                vr_ = vr[i3]
                sm_ = sm[i3]
                cm_ = cm[i3]
                tm_ = tm[i3]
                rlo = r_lo[i3]
                rhi = r_hi[i3]
                for i4 in range(n4):
                    e = i3 * n4 + i4
                    p1 = pm[e]
                    p2 = pm[m + e]
                    p3 = pm[2 * m + e]
                    p4 = pm[3 * m + e]
                    p5 = pm[4 * m + e]
                    a = (p1 * ys - p2 * xs - p3) * inv_lr - p2
                    bc = -p1
                    absa = abs(a)
                    if bc > 0 and absa <= bc * tm_:
                        steer = np.sqrt(absa * absa + bc * bc)
                    else:
                        steer = bc * cm_ + absa * sm_
                    ham = steer * vr_ + p1 * vh_cos[i2 * n4 + i4] + p2 * vh_sin[i2 * n4 + i4]
                    ham += p4 * (rhi if p4 > 0 else rlo)
                    ham += p5 * (h_lo[b * n4 + i4] if p5 > 0 else h_hi[b * n4 + i4])
                    ham += p3 * (omlo if p3 > 0 else omhi)
                    lval = ham + _F32(0.5) * diss[e]
                    if lval > 0:
                        lval = _F32(0.0)
                    v = src[o + e] + h * lval
                    if c_base != 0:
                        v = c_base * base[o + e] + c_new * v
                    elif c_new != 1:
                        v = c_new * v
                    out[o + e] = v


def fused_stage(src: np.ndarray, base: np.ndarray, out: np.ndarray, c_base: float, c_new: float, h: float,
                space: int, dxs: tuple[float, ...], periodic: tuple[bool, ...], tables: FusedTables) -> None:
    """``out = c_base*base + c_new*(src + h*L(src))`` for value arrays of shape (B, n0, n1, n2, n3, n4)."""
    if src.dtype != np.float32 or out.dtype != np.float32 or base.dtype != np.float32:
        raise TypeError("the fused kernel runs in float32")
    if src.ndim != 6 or not (src.flags.c_contiguous and out.flags.c_contiguous and base.flags.c_contiguous):
        raise ValueError("the fused kernel needs C-ordered (B, n0, n1, n2, n3, n4) arrays")
    if not (src.flags.writeable and base.flags.writeable and out.flags.writeable):
        raise ValueError("the fused kernel takes writable arrays (one compiled signature)")
    if out is src:
        raise ValueError("the fused kernel cannot write over its source")
    if src.shape[0] != len(tables.om_lo):
        raise ValueError(f"{src.shape[0]} value arrays but tables for {len(tables.om_lo)} members")
    shape = np.array(src.shape, dtype=np.int64)
    ash = np.array([a.shape[:3] for a in tables.alphas], dtype=np.int64)
    inv_dx = np.array([1.0 / d for d in dxs], dtype=np.float32)
    t = tables
    _stage_kernel(src.reshape(-1), base.reshape(-1), out.reshape(-1), _F32(c_base), _F32(c_new), _F32(h),
                  int(space), shape, inv_dx, np.array(periodic, dtype=np.bool_), t.x, t.y, t.vr,
                  t.vh_cos.reshape(-1), t.vh_sin.reshape(-1), t.sm, t.cm, t.tm, t.r_lo, t.r_hi,
                  t.h_lo.reshape(-1), t.h_hi.reshape(-1), t.om_lo, t.om_hi, _F32(t.inv_lr),
                  *(a.reshape(-1) for a in t.alphas), ash)
