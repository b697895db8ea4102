"""Level-set solver of the HJI variational inequality for backward-reachable tubes.

Solves V(s, 0) = l(s), dV/dtau = min(0, H(s, grad V)) backwards over the horizon — exactly the
tube mode of hj_reachability's ``backwards_reachable_tube`` post-processor (V never increases) —
with the Lax–Friedrichs numerical Hamiltonian

    H_LF = H(s, (p- + p+)/2) + sum_i alpha_i(s) * (p+_i - p-_i) / 2,

upwind one-sided derivatives p-/p+ (``finite_differences``), TVD Runge–Kutta of order 1–3
(``time_integration``) and a CFL-limited step dt = cfl / max_s sum_i alpha_i(s)/dx_i (constant in
time, because alpha depends on the state only). The games are in ``systems``, the targets in
``targets``.

A *batch* of value functions (one per human bound of a lattice) is solved together on one grid.
Their dissipation alpha is shared — computed for the widest bound of the whole lattice — so a
narrower bound's BRT stays inside the wider one's (NOTES.md: per-entry dissipation broke nesting).
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import torch
from nabrt.brt_cache.finite_differences import one_sided
from nabrt.brt_cache.grid import Grid
from nabrt.brt_cache.systems import Air3D, RelativeSystem, System
from nabrt.brt_cache.targets import (
    car_pair_signed_distance,
    target_reach_m,
    target_spec,
    target_values,
)
from nabrt.brt_cache.time_integration import rk_step

# The systems and targets are re-exported: code written against ``solver`` keeps working.
__all__ = [
    "ACCURACY",
    "SOLVER_VERSION",
    "Air3D",
    "RelativeSystem",
    "Scheme",
    "SolveStats",
    "System",
    "car_pair_signed_distance",
    "estimate_bytes_per_entry",
    "resolve_device",
    "solve_brt",
    "target_reach_m",
    "target_spec",
    "target_values",
]

SOLVER_VERSION = "2"  # 2: speed-dependent steering bound, cars target


@dataclass(frozen=True)
class Scheme:
    """Spatial derivative scheme and TVD Runge–Kutta order."""

    space: str  # "first", "eno2", "weno3"
    rk: int

    def __post_init__(self) -> None:
        if self.space not in ("first", "eno2", "weno3"):
            raise ValueError(f"unknown spatial scheme {self.space!r} (first, eno2, weno3)")
        if self.rk not in (1, 2, 3):
            raise ValueError(f"Runge–Kutta order must be 1, 2 or 3, got {self.rk}")

    def to_dict(self) -> dict:
        return {"space": self.space, "rk": self.rk}


# The names hj_reachability uses (its "high" is WENO3/RK3, "medium" ENO2/RK2, "low" first order/RK1).
ACCURACY: dict[str, Scheme] = {
    "low": Scheme("first", 1),
    "medium": Scheme("eno2", 2),
    "high": Scheme("weno3", 3),
}


def resolve_device(name: str) -> torch.device:
    """``auto`` → CUDA if available else CPU; ``cuda`` without a GPU is a clear error."""
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name == "cuda" and not torch.cuda.is_available():
        raise RuntimeError("device 'cuda' requested but torch sees no CUDA device (torch "
                           f"{torch.__version__}); use --device cpu")
    return torch.device(name)



# ---------------------------------------------------------------------------------------------
# the solve


@dataclass
class SolveStats:
    steps: int
    dt_s: float
    wall_s: float
    ns_per_node_step: float
    device: str
    batch_chunks: int
    compile_s: float = 0.0  # time spent in torch.compile (included in wall_s)


def estimate_bytes_per_entry(grid: Grid, scheme: Scheme, itemsize: int = 4) -> int:
    """Working memory of one batch member (measured layout: values, RK stages, gradients, temporaries)."""
    n = grid.n_nodes
    per = {"first": 14, "eno2": 20, "weno3": 24}[scheme.space] + 2 * (scheme.rk - 1)
    return per * n * itemsize


def _rhs(system: System, V: torch.Tensor, alphas: list[torch.Tensor], dxs, periodic, space) -> torch.Tensor:
    """min(0, H_LF(V)) at every node (the BRT time derivative in tau = -t)."""
    grads = []
    diss = None
    for d in range(len(dxs)):
        mean, jump = one_sided(V, d + 1, dxs[d], periodic[d], space)
        grads.append(mean)
        jump.mul_(alphas[d])
        if diss is None:
            diss = jump
        else:
            diss.add_(jump)
    H = system.hamiltonian(grads)
    del grads
    H.add_(diss, alpha=0.5)
    return H.clamp_(max=0.0)


def solve_brt(system: System, target: np.ndarray, horizon_s: float, scheme: Scheme, *, cfl: float = 0.75,
              device: str | torch.device = "cpu", dtype: torch.dtype = torch.float32,
              memory_budget_bytes: int | None = None, batch_size: int | None = None,
              progress: Callable[[int, int], None] | None = None,
              on_chunk: Callable[[list[int], np.ndarray], None] | None = None,
              compile: str = "auto", threads: int = 0) -> tuple[np.ndarray | None, SolveStats]:
    """Solve the BRT of every batch member from ``target`` (l on the grid) over ``horizon_s``.

    Returns (values of shape (B, *grid.shape) as float32 — or ``None`` when ``on_chunk`` takes each
    chunk of batch members as it finishes — and stats). Members are solved in chunks of
    ``batch_size`` (default: as many as ``memory_budget_bytes`` allows, default 4 GiB).
    ``progress(done_steps, total_steps)`` is called after each step of each chunk. ``compile``:
    ``"on"`` runs the right-hand side through ``torch.compile`` (fused loops, several times faster
    on CPU), ``"auto"`` does so when the solve is large enough to repay the compile time, and any
    compile failure falls back to eager mode with a warning. ``threads`` > 0 sets torch's CPU
    threads for the solve only (restored afterwards; on a shared, loaded machine 1 thread can be
    several times faster than 2 contended ones).
    """
    old_threads = torch.get_num_threads()
    if threads > 0:
        torch.set_num_threads(threads)
    try:
        return _solve(system, target, horizon_s, scheme, cfl, device, dtype, memory_budget_bytes, batch_size,
                      progress, on_chunk, compile)
    finally:
        torch.set_num_threads(old_threads)


def _solve(system, target, horizon_s, scheme, cfl, device, dtype, memory_budget_bytes, batch_size, progress,
           on_chunk, compile):
    if not (horizon_s > 0 and math.isfinite(horizon_s)):
        raise ValueError(f"horizon must be positive, got {horizon_s}")
    grid = system.grid
    if tuple(target.shape) != grid.shape:
        raise ValueError(f"target shape {target.shape} does not match the grid {grid.shape}")
    dev = resolve_device(device) if isinstance(device, str) else device
    alphas64 = system.dissipation()
    dxs = grid.spacings
    rate = sum(np.broadcast_to(a, grid.shape) / dx for a, dx in zip(alphas64, dxs)) if grid.n_nodes < 5e6 else None
    if rate is None:  # bound memory for large grids: max of a sum <= evaluate slab by slab
        rate_max = 0.0
        for i0 in range(grid.shape[0]):
            acc = 0.0
            for a, dx in zip(alphas64, dxs):
                ai = a[i0:i0 + 1] if a.shape[0] > 1 else a
                acc = acc + ai / dx
            rate_max = max(rate_max, float(np.max(acc)))
    else:
        rate_max = float(np.max(rate))
    dt = cfl / rate_max if rate_max > 0 else horizon_s
    n_steps = math.ceil(horizon_s / dt - 1e-9)
    B = system.batch
    if batch_size is None:
        budget = memory_budget_bytes or 4 * 2**30
        batch_size = max(1, min(B, budget // max(1, estimate_bytes_per_entry(grid, scheme))))
    chunks = [list(range(i, min(B, i + batch_size))) for i in range(0, B, batch_size)]
    alphas = [torch.as_tensor(a[None], dtype=dtype, device=dev) for a in alphas64]
    out = None if on_chunk is not None else np.empty((B,) + grid.shape, dtype=np.float32)
    t0 = time.perf_counter()
    total = n_steps * len(chunks)
    done = 0
    work = grid.n_nodes * B * n_steps * scheme.rk
    use_compile = compile == "on" or (compile == "auto" and work > _COMPILE_MIN_WORK)
    compile_s = 0.0
    for idx in chunks:
        sub = system.select(idx)
        sub.build(dev, dtype)
        V = torch.as_tensor(target, dtype=dtype, device=dev).unsqueeze(0).repeat(len(idx), *([1] * grid.ndim))
        tc = time.perf_counter()
        rhs = _make_rhs(sub, alphas, dxs, grid.periodic, scheme.space, use_compile, V)
        compile_s += time.perf_counter() - tc if use_compile else 0.0
        t = 0.0
        for _ in range(n_steps):
            h = min(dt, horizon_s - t)
            if h <= 0:
                break
            V = rk_step(rhs, V, h, scheme.rk)
            t += h
            done += 1
            if progress is not None:
                progress(done, total)
        arr = V.to("cpu", torch.float32).numpy()
        if on_chunk is not None:
            on_chunk(idx, arr)
        else:
            out[idx[0]:idx[-1] + 1] = arr
        del V
    if dev.type == "cuda":
        torch.cuda.synchronize()
    wall = time.perf_counter() - t0
    stats = SolveStats(steps=n_steps, dt_s=dt, wall_s=wall,
                       ns_per_node_step=wall * 1e9 / (grid.n_nodes * B * max(1, n_steps)),
                       device=str(dev), batch_chunks=len(chunks), compile_s=compile_s)
    return out, stats


# Node-stage evaluations above which "auto" compiles (31x31x15x9x9 WENO3: 103 s eager, 35 s compiled incl. 14 s compile).
_COMPILE_MIN_WORK = 5e8  # break-even measured near 2e8: compiled ~20 ns vs eager ~96 ns per node-stage, 14 s cold compile

log = logging.getLogger(__name__)


def _make_rhs(system, alphas, dxs, periodic, space, use_compile: bool, V_example: torch.Tensor):
    def eager(V):
        return _rhs(system, V, alphas, dxs, periodic, space)

    if not use_compile:
        return eager
    try:
        compiled = torch.compile(eager, dynamic=False)
        with torch.no_grad():
            compiled(V_example.clone())  # compile now, so that a failure falls back before the solve
        return compiled
    except Exception as exc:  # noqa: BLE001 - any backend failure: the eager path computes the same
        log.warning("torch.compile of the solver step failed (%s: %s); running eagerly", type(exc).__name__, exc)
        return eager
