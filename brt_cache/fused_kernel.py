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

import dataclasses
import logging
from dataclasses import dataclass
from functools import cached_property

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
    alphas: tuple[np.ndarray, ...]  # one dissipation coefficient array per dimension (five)

    @property
    def row_tables(self) -> tuple[np.ndarray, ...]:
        """The same coefficients laid out per node of a row e = (i2 * n3 + i3) * n4 + i4 (a row: all
        nodes at fixed (b, x, y), contiguous), so that the kernel's Hamiltonian is one loop over a row:
        vr, sm, cm, tm, r_lo, r_hi, vh_cos, vh_sin (n2 * m,), h_lo, h_hi (B * n2 * m,); the x, y and psi
        dissipation expanded over psi (a row's coefficients contiguous), and the v_h dissipation
        transposed to e' = i4 * n3 + i3 within a plane."""
        st = self._static_rows
        return (*st[:8], *self._human_rows, *st[8:])

    @cached_property
    def _human_rows(self) -> tuple[np.ndarray, np.ndarray]:
        n2, n3, n4 = self.vh_cos.shape[0], len(self.vr), self.vh_cos.shape[1]

        def per_psi_vh(v: np.ndarray) -> np.ndarray:  # (k, n4) -> (k * n2 * n3 * n4,)
            return np.ascontiguousarray(
                np.broadcast_to(v[:, None, None, :], (v.shape[0], n2, n3, n4)), np.float32
            ).reshape(-1)

        return per_psi_vh(self.h_lo), per_psi_vh(self.h_hi)

    @cached_property
    def _static_rows(self) -> tuple[np.ndarray, ...]:
        n2, n3, n4 = self.vh_cos.shape[0], len(self.vr), self.vh_cos.shape[1]

        def per_vr(v: np.ndarray) -> np.ndarray:
            return np.ascontiguousarray(np.broadcast_to(v[None, :, None], (n2, n3, n4)), np.float32).reshape(
                -1
            )

        vh_cos = np.ascontiguousarray(
            np.broadcast_to(self.vh_cos[:, None, :], (n2, n3, n4)), np.float32
        ).reshape(-1)
        vh_sin = np.ascontiguousarray(
            np.broadcast_to(self.vh_sin[:, None, :], (n2, n3, n4)), np.float32
        ).reshape(-1)
        over_psi = tuple(
            np.ascontiguousarray(np.broadcast_to(a, a.shape[:2] + (n2, n3, n4)), np.float32)
            for a in self.alphas[:3]
        )
        a4t = np.ascontiguousarray(np.swapaxes(self.alphas[4], 3, 4), np.float32)
        return (
            per_vr(self.vr),
            per_vr(self.sm),
            per_vr(self.cm),
            per_vr(self.tm),
            per_vr(self.r_lo),
            per_vr(self.r_hi),
            vh_cos,
            vh_sin,
            *over_psi,
            np.ascontiguousarray(self.alphas[3], np.float32),
            a4t,
        )

    def with_human_accel(self, h_lo: np.ndarray, h_hi: np.ndarray) -> FusedTables:
        """The same tables with other (B, n4) human acceleration bounds: one solver step of a
        time-varying band. The grid-sized static rows are shared, not rebuilt."""
        if h_lo.shape != self.h_lo.shape or h_hi.shape != self.h_hi.shape:
            raise ValueError(f"human bounds of shape {h_lo.shape}, expected {self.h_lo.shape}")
        new = dataclasses.replace(
            self, h_lo=np.ascontiguousarray(h_lo, np.float32), h_hi=np.ascontiguousarray(h_hi, np.float32)
        )
        new.__dict__["_static_rows"] = self._static_rows  # cached_property's slot: share, do not rebuild
        return new

    def select(self, indices: list[int]) -> FusedTables:
        """The tables of some batch members (the dissipation stays shared)."""
        idx = np.asarray(indices, dtype=np.int64)
        return FusedTables(
            self.x,
            self.y,
            self.vr,
            self.vh_cos,
            self.vh_sin,
            self.sm,
            self.cm,
            self.tm,
            self.r_lo,
            self.r_hi,
            np.ascontiguousarray(self.h_lo[idx]),
            np.ascontiguousarray(self.h_hi[idx]),
            np.ascontiguousarray(self.om_lo[idx]),
            np.ascontiguousarray(self.om_hi[idx]),
            self.inv_lr,
            self.alphas,
        )


def _numba_pool_size() -> int:
    """numba's thread pool size (``numba.config.NUMBA_NUM_THREADS``, set at import; not in its stubs)."""
    return int(getattr(numba.config, "NUMBA_NUM_THREADS"))  # noqa: B009 - untyped module attribute


def max_threads() -> int:
    """The most threads the kernel can use (numba's pool: the CPU count unless NUMBA_NUM_THREADS says less)."""
    return _numba_pool_size()


def set_threads(threads: int) -> int:
    """Set numba's thread count for the next kernels (0: all it has); returns the previous count."""
    old = numba.get_num_threads()
    numba.set_num_threads(max(1, min(threads, _numba_pool_size())) if threads > 0 else _numba_pool_size())
    return old


def _jit(**kw):
    def wrap(fn):
        try:
            return numba.njit(cache=True, nogil=True, error_model="numpy", **kw)(fn)
        except RuntimeError as exc:  # no writable cache directory: compile once per process
            log.warning(
                "solver kernel %s is compiled without a disk cache (%s); set NUMBA_CACHE_DIR",
                fn.__name__,
                exc,
            )
            return numba.njit(nogil=True, error_model="numpy", **kw)(fn)

    return wrap


@numba.njit(inline="always")
def _sign(v):
    if v > 0:
        return _F32(1.0)
    if v < 0:
        return _F32(-1.0)
    return _F32(0.0)


@numba.njit(nogil=True, error_model="numpy", cache=True)
def _line(q0, o0, q1, o1, q2, o2, q3, o3, q4, o4, n, inv_dx, space, al, oal, pm, opm, diss, odiss, first):
    """Derivatives along one dimension for ``n`` nodes whose stencil values (offsets -2..2) are
    ``q_k[o_k + e]``: the mean of p-, p+ into ``pm[opm + e]`` and alpha * (p+ - p-) added to
    ``diss[odiss + e]`` (stored when ``first``). The loops index views from 0 (no negative-index
    wrap-around in the loop body, so the compiler vectorises them)."""
    if space == 0:
        _line_first(
            q1[o1 : o1 + n],
            q2[o2 : o2 + n],
            q3[o3 : o3 + n],
            n,
            inv_dx,
            al[oal : oal + n],
            pm[opm : opm + n],
            diss[odiss : odiss + n],
            first,
        )
    elif space == 1:
        _line_eno2(
            q0[o0 : o0 + n],
            q1[o1 : o1 + n],
            q2[o2 : o2 + n],
            q3[o3 : o3 + n],
            q4[o4 : o4 + n],
            n,
            inv_dx,
            al[oal : oal + n],
            pm[opm : opm + n],
            diss[odiss : odiss + n],
            first,
        )
    else:
        _line_weno3(
            q0[o0 : o0 + n],
            q1[o1 : o1 + n],
            q2[o2 : o2 + n],
            q3[o3 : o3 + n],
            q4[o4 : o4 + n],
            n,
            inv_dx,
            al[oal : oal + n],
            pm[opm : opm + n],
            diss[odiss : odiss + n],
            first,
        )


@numba.njit(inline="always")
def _line_first(vm1, v0, vp1, n, inv_dx, al, pm, diss, first):
    half = _F32(0.5)
    for e in range(n):
        c = v0[e]
        left = (c - vm1[e]) * inv_dx
        right = (vp1[e] - c) * inv_dx
        pm[e] = (left + right) * half
        j = (right - left) * al[e]
        diss[e] = j if first else diss[e] + j


@numba.njit(inline="always")
def _line_eno2(vm2, vm1, v0, vp1, vp2, n, inv_dx, al, pm, diss, first):
    half = _F32(0.5)
    for e in range(n):
        dm = (vm1[e] - vm2[e]) * inv_dx
        d0 = (v0[e] - vm1[e]) * inv_dx
        dp = (vp1[e] - v0[e]) * inv_dx
        dpp = (vp2[e] - vp1[e]) * inv_dx
        em = d0 - dm
        e0 = dp - d0
        ep = dpp - dp
        left = d0 + half * (em if abs(em) < abs(e0) else e0)  # ENO2: the smaller second difference
        right = dp - half * (e0 if abs(e0) < abs(ep) else ep)
        pm[e] = (left + right) * half
        j = (right - left) * al[e]
        diss[e] = j if first else diss[e] + j


@numba.njit(inline="always")
def _line_weno3(vm2, vm1, v0, vp1, vp2, n, inv_dx, al, pm, diss, first):
    half = _F32(0.5)
    for e in range(n):
        dm = (vm1[e] - vm2[e]) * inv_dx
        d0 = (v0[e] - vm1[e]) * inv_dx
        dp = (vp1[e] - v0[e]) * inv_dx
        dpp = (vp2[e] - vp1[e]) * inv_dx
        em = d0 - dm
        e0 = dp - d0
        ep = dpp - dp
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
        pm[e] = (left + right) * half
        j = (right - left) * al[e]
        diss[e] = j if first else diss[e] + j


@numba.njit(inline="always")
def _ghost_plane(src, o_end, o_next, j, m, out, o_out):
    """Ghost plane ``j`` >= 1 nodes beyond an end: end + j * sign(end) * |end - next|."""
    fj = _F32(j)
    for e in range(m):
        a = src[o_end + e]
        out[o_out + e] = a + fj * (_sign(a) * abs(src[o_next + e] - a))


@numba.njit(inline="always")
def _extend_rows(ext, rows, cols, periodic):
    """Two ghost rows above and below the ``rows`` x ``cols`` block stored from row 2 of ``ext``."""
    for k in range(1, 3):
        top = (2 - k) * cols
        bottom = (1 + rows + k) * cols
        if periodic:
            for c in range(cols):
                ext[top + c] = ext[(2 + rows - k) * cols + c]
                ext[bottom + c] = ext[(1 + k) * cols + c]
        else:
            fk = _F32(k)
            for c in range(cols):
                a = ext[2 * cols + c]
                ext[top + c] = a + fk * (_sign(a) * abs(ext[3 * cols + c] - a))
                b = ext[(1 + rows) * cols + c]
                ext[bottom + c] = b + fk * (_sign(b) * abs(b - ext[rows * cols + c]))


@numba.njit(inline="always")
def _alpha_offset(ash, d, i0, i1, i2):
    return ((i0 if ash[d, 0] > 1 else 0) * ash[d, 1] + (i1 if ash[d, 1] > 1 else 0)) * ash[d, 2] + (
        i2 if ash[d, 2] > 1 else 0
    )


@_jit(parallel=True)
def _stage_kernel(
    src,
    base,
    out,
    c_base,
    c_new,
    h,
    space,
    shape,
    inv_dx,
    periodic,
    x,
    y,
    vr,
    sm,
    cm,
    tm,
    r_lo,
    r_hi,
    vh_cos,
    vh_sin,
    h_lo,
    h_hi,
    om_lo,
    om_hi,
    inv_lr,
    a0,
    a1,
    a2,
    a3,
    a4t,
    ash,
):
    """One stage over every node of every member: ``out = c_base*base + c_new*(src + h*min(0, H_LF(src)))``.
    Arrays are flat float32 (C order of (B, n0, n1, n2, n3, n4)); the coefficient arrays are
    ``FusedTables.row_tables``; ``ash`` (5, 3) holds each alpha's extents over (x, y, psi).
    ``out`` may be ``base`` (read at the same node only), never ``src``.

    A thread takes a row (fixed b, x, y: n2 * n3 * n4 contiguous nodes): the x and y stencils are
    whole neighbouring rows (ghost rows beyond the ends), the psi stencils a copy of the row with two
    planes wrapped (or ghost planes) on each side, the v_r and v_h ones per (v_r, v_h) plane; the
    Hamiltonian and the update one loop over the row."""
    nb, n0, n1, n2, n3, n4 = shape[0], shape[1], shape[2], shape[3], shape[4], shape[5]
    m = n3 * n4
    L = n2 * m
    s1 = L
    s0 = n1 * s1
    sb = n0 * s0
    for row in prange(nb * n0 * n1):
        b = row // (n0 * n1)
        i0 = (row // n1) % n0
        i1 = row % n1
        ghost = np.empty(4 * L, np.float32)
        ext2 = np.empty((n2 + 4) * m, np.float32)  # the row with two planes on each side along psi
        ext3 = np.empty((n3 + 4) * n4, np.float32)  # a plane with ghost rows along v_r
        ext4 = np.empty((n4 + 4) * n3, np.float32)  # a plane transposed, with ghost rows along v_h
        pm = np.empty(5 * L, np.float32)
        diss = np.empty(L, np.float32)
        pm4t = np.empty(m, np.float32)
        diss4t = np.empty(m, np.float32)
        offs = np.empty(5, np.int64)
        use_ghost = np.zeros(5, np.bool_)
        o = b * sb + i0 * s0 + i1 * s1
        # dimensions 0, 1: stencils of whole rows (direct, wrapped, or ghost rows)
        for d in range(2):
            if d == 0:
                i, n, st, al = i0, n0, s0, a0
            else:
                i, n, st, al = i1, n1, s1, a1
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
                        _ghost_plane(src, base_o, base_o + st, -j, L, ghost, ng * L)
                    else:
                        _ghost_plane(
                            src, base_o + (n - 1) * st, base_o + (n - 2) * st, j - n + 1, L, ghost, ng * L
                        )
                    offs[k] = ng * L
                    use_ghost[k] = True
                    ng += 1
            q0 = ghost if use_ghost[0] else src
            q1 = ghost if use_ghost[1] else src
            q3 = ghost if use_ghost[3] else src
            q4 = ghost if use_ghost[4] else src
            _line(
                q0,
                offs[0],
                q1,
                offs[1],
                src,
                offs[2],
                q3,
                offs[3],
                q4,
                offs[4],
                L,
                inv_dx[d],
                space,
                al,
                _alpha_offset(ash, d, i0, i1, 0) * m,
                pm,
                d * L,
                diss,
                0,
                d == 0,
            )
        # dimension 2 (psi, stride m in the row): the row with two planes on each side, one loop
        for e in range(L):
            ext2[2 * m + e] = src[o + e]
        if periodic[2]:
            for e in range(2 * m):
                ext2[e] = ext2[n2 * m + e]
                ext2[(n2 + 2) * m + e] = ext2[2 * m + e]
        else:
            for k in range(1, 3):
                _ghost_plane(ext2, 2 * m, 3 * m, k, m, ext2, (2 - k) * m)
                _ghost_plane(ext2, (n2 + 1) * m, n2 * m, k, m, ext2, (n2 + 1 + k) * m)
        _line(
            ext2,
            0,
            ext2,
            m,
            ext2,
            2 * m,
            ext2,
            3 * m,
            ext2,
            4 * m,
            L,
            inv_dx[2],
            space,
            a2,
            _alpha_offset(ash, 2, i0, i1, 0) * m,
            pm,
            2 * L,
            diss,
            0,
            False,
        )
        for i2 in range(n2):
            op = o + i2 * m
            r2 = i2 * m
            # dimension 3 (v_r, stride n4 in the plane): the plane with ghost rows, one loop over it
            for e in range(m):
                ext3[2 * n4 + e] = src[op + e]
            _extend_rows(ext3, n3, n4, periodic[3])
            _line(
                ext3,
                0,
                ext3,
                n4,
                ext3,
                2 * n4,
                ext3,
                3 * n4,
                ext3,
                4 * n4,
                m,
                inv_dx[3],
                space,
                a3,
                _alpha_offset(ash, 3, i0, i1, i2) * m,
                pm,
                3 * L + r2,
                diss,
                r2,
                False,
            )
            # dimension 4 (v_h, contiguous): the same on the transposed plane, transposed back
            for i3 in range(n3):
                for i4 in range(n4):
                    ext4[(i4 + 2) * n3 + i3] = src[op + i3 * n4 + i4]
            _extend_rows(ext4, n4, n3, periodic[4])
            _line(
                ext4,
                0,
                ext4,
                n3,
                ext4,
                2 * n3,
                ext4,
                3 * n3,
                ext4,
                4 * n3,
                m,
                inv_dx[4],
                space,
                a4t,
                _alpha_offset(ash, 4, i0, i1, i2) * m,
                pm4t,
                0,
                diss4t,
                0,
                True,
            )
            for i3 in range(n3):
                for i4 in range(n4):
                    pm[4 * L + r2 + i3 * n4 + i4] = pm4t[i4 * n3 + i3]
                    diss[r2 + i3 * n4 + i4] += diss4t[i4 * n3 + i3]
        # the Hamiltonian, dissipation, min(0, .) and the stage update: one loop over the row
        xs = x[i0]
        ys = y[i1]
        omlo = om_lo[b]
        omhi = om_hi[b]
        ob = b * L
        for e in range(L):
            p1 = pm[e]
            p2 = pm[L + e]
            p3 = pm[2 * L + e]
            p4 = pm[3 * L + e]
            p5 = pm[4 * L + e]
            a = (p1 * ys - p2 * xs - p3) * inv_lr - p2
            bc = -p1
            absa = abs(a)
            inside = (bc > 0) & (absa <= bc * tm[e])
            s_in = np.sqrt(absa * absa + bc * bc)
            s_out = bc * cm[e] + absa * sm[e]
            steer = s_in if inside else s_out
            ham = steer * vr[e] + p1 * vh_cos[e] + p2 * vh_sin[e]
            ham += p4 * (r_hi[e] if p4 > 0 else r_lo[e])
            ham += p5 * (h_lo[ob + e] if p5 > 0 else h_hi[ob + e])
            ham += p3 * (omlo if p3 > 0 else omhi)
            lval = ham + _F32(0.5) * diss[e]
            lval = lval if lval < 0 else _F32(0.0)
            out[o + e] = c_base * base[o + e] + c_new * (src[o + e] + h * lval)


def fused_stage(
    src: np.ndarray,
    base: np.ndarray,
    out: np.ndarray,
    c_base: float,
    c_new: float,
    h: float,
    space: int,
    dxs: tuple[float, ...],
    periodic: tuple[bool, ...],
    tables: FusedTables,
) -> None:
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
    t = tables
    vr, sm, cm, tm, r_lo, r_hi, vh_cos, vh_sin, h_lo, h_hi, a0, a1, a2, a3, a4t = t.row_tables
    ash = np.array([a.shape[:3] for a in (a0, a1, a2, a3, a4t)], dtype=np.int64)
    inv_dx = np.array([1.0 / d for d in dxs], dtype=np.float32)
    _stage_kernel(
        src.reshape(-1),
        base.reshape(-1),
        out.reshape(-1),
        _F32(c_base),
        _F32(c_new),
        _F32(h),
        int(space),
        shape,
        inv_dx,
        np.array(periodic, dtype=np.bool_),
        t.x,
        t.y,
        vr,
        sm,
        cm,
        tm,
        r_lo,
        r_hi,
        vh_cos,
        vh_sin,
        h_lo,
        h_hi,
        t.om_lo,
        t.om_hi,
        _F32(t.inv_lr),
        a0.reshape(-1),
        a1.reshape(-1),
        a2.reshape(-1),
        a3.reshape(-1),
        a4t.reshape(-1),
        ash,
    )
