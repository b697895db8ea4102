"""The compiled CPU lookup kernel: multilinear value and exact gradient of a union of BRT entries.

V at a state is the multilinear interpolant of the 2^5 surrounding nodes (psi wrapped onto the
periodic grid), its gradient the interpolant's exact derivative. A union of entries is the
minimum of their values (Algorithm 1), with the gradient of the minimising entry (the first of
equal minima). One compiled kernel (numba, cached on disk) reads straight from the memory maps (no
copy; all workers on a machine share the page cache): per state it computes the cell, the 32
corner offsets and weights once, sums every entry of the state's set with them (vector code), and
differentiates only the minimiser. Large batches are visited in blocks sorted by (x, y) cell, so
that consecutive states read the same few kilobytes of each entry; the order does not change any
result. ``lookup.BRTSet`` is the cache-facing class that uses it.

States outside the grid are clamped onto it for the interpolation and reported with
``in_grid=False``; non-finite states are looked up at 0 in each non-finite coordinate and reported
``in_grid=False``.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numba
import numpy as np
from llvmlite import ir
from numba import types as nbt
from numba.extending import intrinsic, overload

from nabrt.brt_cache.grid import Grid

__all__ = ["EPS_INDEX", "KernelView", "LookupResult", "interpolate"]

log = logging.getLogger(__name__)

EPS_INDEX = (
    1e-6  # in index units: how far beyond a clamped dimension's ends a state still counts as in the grid
)
_EPS = EPS_INDEX
_NDIM = 5  # the kernel is written for the 5-D relative grid (2**5 corners)
_BLOCK = 262144  # states sorted by cell together: more reuse of the entries' cache lines per block


@dataclass(frozen=True)
class LookupResult:
    """``values`` (N,), ``gradients`` (N,5), ``in_grid`` (N,) bool, ``entry_used`` (N,) int32 (index into the set)."""

    values: Any
    gradients: Any
    in_grid: Any
    entry_used: Any


# --- the compiled kernel -------------------------------------------------------------------------
# Entries are handed to the kernel as the addresses of their (memory-mapped) data, so one call can
# read any of them without a container the kernel would have to unpack per access; the caller keeps
# the arrays alive and has checked their size against the grid. float16 data travels as its uint16
# bits and is widened by the hardware conversion (exact for every float16, inf and nan included).


def _compiled(fn):
    """``numba.njit`` with the machine code kept in numba's on-disk cache (compiled once per machine);
    where no cache directory is writable (read-only install, no home), compiled once per process."""
    try:
        return numba.njit(cache=True, nogil=True)(fn)
    except RuntimeError as exc:  # numba: "cannot cache function ...: no locator available"
        log.warning(
            "BRT lookup kernel %s is compiled without a disk cache (%s); set NUMBA_CACHE_DIR",
            fn.__name__,
            exc,
        )
        return numba.njit(nogil=True)(fn)


@intrinsic
def _half_to_f32(typingctx, bits):
    if not (isinstance(bits, nbt.Integer) and bits.bitwidth == 16):
        return None

    def codegen(context, builder, signature, args):
        return builder.fpext(builder.bitcast(args[0], ir.HalfType()), ir.FloatType())

    return nbt.float32(bits), codegen


@intrinsic
def _data_pointer(typingctx, address, like):
    """A typed pointer (element type of the array ``like``) to the integer ``address``."""
    ptr = nbt.CPointer(like.dtype)

    def codegen(context, builder, signature, args):
        return builder.inttoptr(args[0], context.get_value_type(ptr))

    return ptr(address, like), codegen


@intrinsic
def _corner_dot(typingctx, data, idx, w):
    """sum_c w[c] * data[idx[c]] over the 32 corners as vector code. The last dimension's two nodes
    are adjacent (it is not periodic), so each corner pair (idx[2q], idx[2q] + 1) is one load; the 32
    values are widened and multiplied at once and summed as a tree."""
    if not (isinstance(data, nbt.CPointer) and data.dtype in (nbt.uint16, nbt.float32)):
        return None
    half = data.dtype == nbt.uint16

    def codegen(context, builder, signature, args):
        ptr, idx_arr, w_arr = args
        idx_data = context.make_array(signature.args[1])(context, builder, idx_arr).data
        w_data = context.make_array(signature.args[2])(context, builder, w_arr).data
        i32, i64 = ir.IntType(32), ir.IntType(64)
        pair_t = ir.IntType(32 if half else 64)
        f32x32 = ir.VectorType(ir.FloatType(), 32)
        pairs = ir.Constant(ir.VectorType(pair_t, 16), ir.Undefined)
        for q in range(16):
            k = builder.load(builder.gep(idx_data, [ir.Constant(i64, 2 * q)]), typ=i64)
            at = builder.bitcast(builder.gep(ptr, [k]), pair_t.as_pointer())
            pairs = builder.insert_element(
                pairs, builder.load(at, align=2 if half else 4, typ=pair_t), ir.Constant(i32, q)
            )
        if half:
            vals = builder.fpext(builder.bitcast(pairs, ir.VectorType(ir.HalfType(), 32)), f32x32)
        else:
            vals = builder.bitcast(pairs, f32x32)
        weights = builder.load(builder.bitcast(w_data, f32x32.as_pointer()), align=4, typ=f32x32)
        v = builder.fmul(vals, weights)
        width = 32
        while width > 1:
            width //= 2
            lo = builder.shuffle_vector(v, v, ir.Constant(ir.VectorType(i32, width), list(range(width))))
            hi = builder.shuffle_vector(
                v, v, ir.Constant(ir.VectorType(i32, width), list(range(width, 2 * width)))
            )
            v = builder.fadd(lo, hi)
        return builder.extract_element(v, ir.Constant(i32, 0))

    return nbt.float32(data, idx, w), codegen


def _load(data, i):  # pragma: no cover - replaced by the overload inside compiled code
    raise NotImplementedError


@overload(_load, inline="always")
def _load_impl(data, i):
    if data.dtype == nbt.uint16:
        return lambda data, i: _half_to_f32(data[i])
    if data.dtype == nbt.float32:
        return lambda data, i: data[i]
    return None


@numba.njit(inline="always")
def _axis(x, lo, inv_dx, n, periodic, stride):
    """Offsets of the lower and upper node along one dimension, the fraction, and whether x is inside."""
    p = (x - lo) * inv_dx
    inside = True
    if periodic:
        p = p % n
        if not (p >= 0.0 and p <= n):  # inf % n: nothing to wrap
            p = 0.0
            inside = False
        i0 = min(int(p), n - 1)
        i1 = i0 + 1
        if i1 == n:
            i1 = 0
    else:
        inside = p >= -_EPS and p <= n - 1 + _EPS
        p = min(max(p, 0.0), n - 1.0)
        i0 = min(int(p), n - 2)
        i1 = i0 + 1
    return i0 * stride, i1 * stride, p - i0, inside


@numba.njit(inline="always")
def _finite_or_zero(x):
    return x if math.isfinite(x) else 0.0


@numba.njit(inline="always")
def _reduce(v, g, m, f):
    """One level of the lerp tree: v[q] = lerp(v[2q], v[2q+1]), g[q] = v[2q+1] - v[2q]."""
    for q in range(m):
        a = v[2 * q]
        b = v[2 * q + 1]
        g[q] = b - a
        v[q] = a + f * (b - a)


@numba.njit(inline="always")
def _lerp(g, m, f):
    for q in range(m):
        a = g[2 * q]
        g[q] = a + f * (g[2 * q + 1] - a)


@_compiled
def _visit_order(states, lo, inv_dx, shape, block):
    """The order in which the kernel visits the states: within each block of ``block`` states, sorted
    (counting sort, stable) by their (x, y) cell, so that consecutive lookups read the same few
    kilobytes of every entry instead of jumping across all of them. Only the speed depends on it."""
    n = states.shape[0]
    n0 = shape[0]
    n1 = shape[1]
    order = np.empty(n, np.int64)
    key = np.empty(min(n, block), np.int64)
    count = np.empty(n0 * n1 + 1, np.int64)
    for a in range(0, n, block):
        b = min(n, a + block)
        count[:] = 0
        for i in range(a, b):
            p0 = (states[i, 0] - lo[0]) * inv_dx[0]
            p1 = (states[i, 1] - lo[1]) * inv_dx[1]
            k0 = int(min(max(p0, 0.0), n0 - 1.0)) if math.isfinite(p0) else 0
            k1 = int(min(max(p1, 0.0), n1 - 1.0)) if math.isfinite(p1) else 0
            k = k0 * n1 + k1
            key[i - a] = k
            count[k + 1] += 1
        for k in range(n0 * n1):
            count[k + 1] += count[k]
        for i in range(a, b):
            k = key[i - a]
            order[a + count[k]] = i
            count[k] += 1
    return order


@numba.njit(nogil=True)
def _lookup_rows(
    states,
    lo,
    inv_dx,
    shape,
    periodic,
    addresses,
    like,
    set_start,
    set_entries,
    set_index,
    values,
    grads,
    used,
    in_grid,
):
    """Union lookup of ``states`` (N,5), row by row; the entries of set s are
    ``set_entries[set_start[s]:set_start[s+1]]`` (positions in ``addresses``). Corner order: dimension 0 slowest."""
    s3 = shape[4]
    s2 = s3 * shape[3]
    s1 = s2 * shape[2]
    s0 = s1 * shape[1]
    idx = np.empty(32, np.int64)
    w = np.empty(32, np.float32)
    v = np.empty(32, np.float32)
    g0 = np.empty(1, np.float32)
    g1 = np.empty(2, np.float32)
    g2 = np.empty(4, np.float32)
    g3 = np.empty(8, np.float32)
    g4 = np.empty(16, np.float32)
    for i in range(states.shape[0]):
        x0, x1, x2, x3, x4 = states[i, 0], states[i, 1], states[i, 2], states[i, 3], states[i, 4]
        finite = (
            math.isfinite(x0)
            and math.isfinite(x1)
            and math.isfinite(x2)
            and math.isfinite(x3)
            and math.isfinite(x4)
        )
        if not finite:
            x0, x1, x2 = _finite_or_zero(x0), _finite_or_zero(x1), _finite_or_zero(x2)
            x3, x4 = _finite_or_zero(x3), _finite_or_zero(x4)
        a00, a01, f0, ok0 = _axis(x0, lo[0], inv_dx[0], shape[0], periodic[0], s0)
        a10, a11, f1, ok1 = _axis(x1, lo[1], inv_dx[1], shape[1], periodic[1], s1)
        a20, a21, f2, ok2 = _axis(x2, lo[2], inv_dx[2], shape[2], periodic[2], s2)
        a30, a31, f3, ok3 = _axis(x3, lo[3], inv_dx[3], shape[3], periodic[3], s3)
        a40, a41, f4, ok4 = _axis(x4, lo[4], inv_dx[4], shape[4], periodic[4], 1)
        in_grid[i] = finite and ok0 and ok1 and ok2 and ok3 and ok4
        F0, F1, F2, F3, F4 = np.float32(f0), np.float32(f1), np.float32(f2), np.float32(f3), np.float32(f4)
        c = 0
        for b0 in range(2):
            i_0 = a01 if b0 else a00
            w_0 = F0 if b0 else np.float32(1.0) - F0
            for b1 in range(2):
                i_1 = i_0 + (a11 if b1 else a10)
                w_1 = w_0 * (F1 if b1 else np.float32(1.0) - F1)
                for b2 in range(2):
                    i_2 = i_1 + (a21 if b2 else a20)
                    w_2 = w_1 * (F2 if b2 else np.float32(1.0) - F2)
                    for b3 in range(2):
                        i_3 = i_2 + (a31 if b3 else a30)
                        w_3 = w_2 * (F3 if b3 else np.float32(1.0) - F3)
                        idx[c] = i_3 + a40
                        w[c] = w_3 * (np.float32(1.0) - F4)
                        idx[c + 1] = i_3 + a41
                        w[c + 1] = w_3 * F4
                        c += 2
        j0 = set_start[set_index[i]]
        j1 = set_start[set_index[i] + 1]
        best = np.float32(0.0)
        best_j = j0
        for j in range(j0, j1):
            val = _corner_dot(_data_pointer(addresses[set_entries[j]], like), idx, w)
            if j == j0 or val < best:
                best = val
                best_j = j
        values[i] = best
        used[i] = best_j - j0
        # the minimiser's exact gradient: forward mode through the lerp tree, last dimension first
        data = _data_pointer(addresses[set_entries[best_j]], like)
        for c in range(32):
            v[c] = _load(data, idx[c])
        _reduce(v, g4, 16, F4)
        _lerp(g4, 8, F3)
        _reduce(v, g3, 8, F3)
        _lerp(g4, 4, F2)
        _lerp(g3, 4, F2)
        _reduce(v, g2, 4, F2)
        _lerp(g4, 2, F1)
        _lerp(g3, 2, F1)
        _lerp(g2, 2, F1)
        _reduce(v, g1, 2, F1)
        _lerp(g4, 1, F0)
        _lerp(g3, 1, F0)
        _lerp(g2, 1, F0)
        _lerp(g1, 1, F0)
        _reduce(v, g0, 1, F0)
        grads[i, 0] = g0[0] * inv_dx[0]
        grads[i, 1] = g1[0] * inv_dx[1]
        grads[i, 2] = g2[0] * inv_dx[2]
        grads[i, 3] = g3[0] * inv_dx[3]
        grads[i, 4] = g4[0] * inv_dx[4]


@_compiled
def _lookup_kernel(
    states,
    order,
    block,
    lo,
    inv_dx,
    shape,
    periodic,
    addresses,
    like,
    set_start,
    set_entries,
    set_index,
    values,
    grads,
    used,
    in_grid,
):
    """:func:`_lookup_rows` over ``states`` in visit ``order``, a block at a time: the block's rows are
    gathered into small buffers, looked up in order and scattered back (tight loops whose cache misses
    overlap, instead of one miss per row inside the long lookup)."""
    n = states.shape[0]
    m = min(n, block)
    b_states = np.empty((m, states.shape[1]), np.float64)
    b_set = np.empty(m, np.int64)
    b_values = np.empty(m, np.float32)
    b_grads = np.empty((m, grads.shape[1]), np.float32)
    b_used = np.empty(m, np.int32)
    b_in = np.empty(m, np.bool_)
    for a in range(0, n, block):
        k = min(n, a + block) - a
        for t in range(k):
            i = order[a + t]
            for d in range(states.shape[1]):
                b_states[t, d] = states[i, d]
            b_set[t] = set_index[i]
        _lookup_rows(
            b_states[:k],
            lo,
            inv_dx,
            shape,
            periodic,
            addresses,
            like,
            set_start,
            set_entries,
            b_set[:k],
            b_values[:k],
            b_grads[:k],
            b_used[:k],
            b_in[:k],
        )
        for t in range(k):
            i = order[a + t]
            values[i] = b_values[t]
            for d in range(grads.shape[1]):
                grads[i, d] = b_grads[t, d]
            used[i] = b_used[t]
            in_grid[i] = b_in[t]


class KernelView:
    """The kernel's view of a set of equally typed arrays on one grid: their flat data and addresses."""

    def __init__(self, grid: Grid, arrays: Sequence[np.ndarray]) -> None:
        if grid.ndim != _NDIM or grid.periodic[-1]:
            raise ValueError(
                f"the lookup kernel needs a {_NDIM}-D grid whose last dimension is not periodic, "
                f"got {grid.ndim}-D, periodic {grid.periodic}"
            )
        flats = []
        for a in arrays:
            if a.shape != grid.shape:
                raise ValueError(f"values shape {a.shape} does not match the grid {grid.shape}")
            if a.dtype not in (np.float16, np.float32) or not a.flags.c_contiguous:
                a = np.ascontiguousarray(a, dtype=np.float32)  # only for in-memory arrays (interpolate)
            flat = np.asarray(a).reshape(-1)  # a view of the memory map, never a copy
            flats.append(flat.view(np.uint16) if flat.dtype == np.float16 else flat)
        if len({f.dtype for f in flats}) != 1:
            raise ValueError("all arrays of one lookup must have the same dtype")
        self.flats = flats  # keeps the mapped data alive while the addresses are in use
        self.addresses = np.array([f.ctypes.data for f in flats], dtype=np.int64)
        self.like = np.empty(0, dtype=flats[0].dtype)
        self.lo = np.array(grid.lo, dtype=np.float64)
        self.inv_dx = np.array([1.0 / s for s in grid.spacings], dtype=np.float64)
        self.shape = np.array(grid.shape, dtype=np.int64)
        self.periodic = np.array(grid.periodic, dtype=np.bool_)

    def run(
        self, states: np.ndarray, set_start: np.ndarray, set_entries: np.ndarray, set_index: np.ndarray
    ) -> LookupResult:
        n = len(states)
        values = np.empty(n, dtype=np.float32)
        grads = np.empty((n, _NDIM), dtype=np.float32)
        used = np.empty(n, dtype=np.int32)
        in_grid = np.empty(n, dtype=np.bool_)
        states = np.require(states, np.float64, ["C", "W"])
        order = _visit_order(states, self.lo, self.inv_dx, self.shape, _BLOCK)
        _lookup_kernel(
            states,
            order,
            _BLOCK,
            self.lo,
            self.inv_dx,
            self.shape,
            self.periodic,
            self.addresses,
            self.like,
            set_start,
            set_entries,
            set_index,
            values,
            grads,
            used,
            in_grid,
        )
        return LookupResult(values, grads, in_grid, used)


def interpolate(
    grid: Grid, values: np.ndarray, states: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Multilinear value, exact gradient of the interpolant and in-grid flag of one array at ``states`` (N, d)."""
    states = np.asarray(states, dtype=np.float64)
    if states.ndim != 2 or states.shape[1] != grid.ndim:
        raise ValueError(f"states must have shape (N, {grid.ndim}), got {states.shape}")
    values = values if isinstance(values, np.ndarray) else np.asarray(values)
    n = len(states)
    r = KernelView(grid, [values]).run(
        states, np.array([0, 1], dtype=np.int64), np.zeros(1, dtype=np.int64), np.zeros(n, dtype=np.int64)
    )
    return r.values, r.gradients, r.in_grid
