"""Level-set solver of the HJI variational inequality for backward-reachable tubes.

Solves V(s, 0) = l(s), dV/dtau = min(0, H(s, grad V)) backwards over the horizon — exactly the
tube mode of hj_reachability's ``backwards_reachable_tube`` post-processor (V never increases) —
with the Lax–Friedrichs numerical Hamiltonian

    H_LF = H(s, (p- + p+)/2) + sum_i alpha_i(s) * (p+_i - p-_i) / 2,

upwind one-sided derivatives p-/p+ (``finite_differences``), TVD Runge–Kutta of order 1–3
(``time_integration``) and a CFL-limited step dt = cfl / max_s sum_i alpha_i(s)/dx_i (constant in
time, because alpha depends on the state only). The games are in ``systems``, the targets in
``targets``.

Two backends compute the same scheme. On the CPU the default is ``fused_kernel``: one compiled
pass over the grid per Runge–Kutta stage (derivatives, dissipation, Hamiltonian and update fused,
float32, vectorised, threads chosen by timing), about 10–20 times faster than hj_reachability
0.7.0 here (benchmarks/bench_solver.py). The torch path (``finite_differences``,
``time_integration``, optionally ``torch.compile``) serves CUDA and systems without a fused kernel.

A *batch* of value functions (one per human bound of a lattice) is solved together on one grid.
A member's acceleration bound may vary in time (``systems.AccelBand``: a band that follows a
controller's profile): over each step the Hamiltonian then uses the band's hull over that step,
in both backends; the step and the dissipation stay those of the widest bound.
Their dissipation alpha is shared — computed for the widest bound of the whole lattice — so a
narrower bound's BRT stays inside the wider one's (NOTES.md: per-entry dissipation broke nesting).
"""

from __future__ import annotations

import logging
import math
import re
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from importlib.util import find_spec
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from nabrt.brt_cache.grid import Grid
from nabrt.brt_cache.systems import Air3D, RelativeSystem, System
from nabrt.brt_cache.targets import (
    car_pair_signed_distance,
    target_reach_m,
    target_spec,
    target_values,
)

if TYPE_CHECKING:
    import torch

# The systems and targets are re-exported: code written against ``solver`` keeps working.
__all__ = [
    "device_kind",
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
    import torch

    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name == "cuda" and not torch.cuda.is_available():
        raise RuntimeError(
            "device 'cuda' requested but torch sees no CUDA device (torch "
            f"{torch.__version__}); use --device cpu"
        )
    return torch.device(name)


def device_kind(device: str | torch.device) -> str:
    """ "cpu" or "cuda" for a device name or object, importing torch only where it must: a CPU-only
    torch build (no CUDA in ``torch/version.py``) makes "auto" the CPU without loading torch (seconds
    of a command's start); every other case asks torch (``resolve_device``)."""
    if not isinstance(device, str):
        return device.type
    if device == "cpu":
        return "cpu"
    if device == "auto" and "torch" not in sys.modules and not _torch_build_has_gpu():
        return "cpu"
    return resolve_device(device).type


def _torch_build_has_gpu() -> bool:
    """Whether the installed torch was built with CUDA or ROCm, read from its version file (True when unsure)."""
    try:
        spec = find_spec("torch")
        if spec is None or spec.origin is None:
            return True
        text = (Path(spec.origin).parent / "version.py").read_text()
    except (OSError, ValueError, ImportError):
        return True
    none = [re.search(rf"^{k}\s*(:[^=]*)?=\s*None\s*$", text, re.M) is not None for k in ("cuda", "hip")]
    return not all(none)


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
    backend: str = "torch"  # "fused" (the compiled CPU kernel of fused_kernel.py) or "torch"
    threads: int = 0  # CPU threads the fused kernel ran with at the end (0: not the fused path)


#: the solver's backends: "auto" picks "fused" on the CPU for systems that have a fused kernel
BACKENDS = ("auto", "fused", "torch")


def estimate_bytes_per_entry(grid: Grid, scheme: Scheme, itemsize: int = 4, backend: str = "torch") -> int:
    """Working memory of one batch member (measured layout: values, RK stages, gradients, temporaries).
    The fused kernel holds only the values and one (RK1) or two (RK2, RK3) stage buffers."""
    n = grid.n_nodes
    if backend == "fused":
        return (2 if scheme.rk == 1 else 3) * n * itemsize
    per = {"first": 14, "eno2": 20, "weno3": 24}[scheme.space] + 2 * (scheme.rk - 1)
    return per * n * itemsize


def _rhs(
    system: System,
    V: torch.Tensor,
    alphas: list[torch.Tensor],
    dxs: Sequence[float],
    periodic: Sequence[bool],
    space: str,
) -> torch.Tensor:
    """min(0, H_LF(V)) at every node (the BRT time derivative in tau = -t)."""
    from nabrt.brt_cache.finite_differences import one_sided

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
    assert diss is not None  # a grid has at least one dimension
    H.add_(diss, alpha=0.5)
    return H.clamp_(max=0.0)


def solve_brt(
    system: System,
    target: np.ndarray,
    horizon_s: float,
    scheme: Scheme,
    *,
    cfl: float = 0.75,
    device: str | torch.device = "cpu",
    dtype: torch.dtype | None = None,
    memory_budget_bytes: int | None = None,
    batch_size: int | None = None,
    progress: Callable[[int, int], None] | None = None,
    on_chunk: Callable[[list[int], np.ndarray], None] | None = None,
    compile: str = "auto",
    threads: int = 0,
    backend: str = "auto",
) -> tuple[np.ndarray | None, SolveStats]:
    """Solve the BRT of every batch member from ``target`` (l on the grid) over ``horizon_s``.

    Returns (values of shape (B, *grid.shape) as float32 — or ``None`` when ``on_chunk`` takes each
    chunk of batch members as it finishes — and stats). Members are solved in chunks of
    ``batch_size`` (default: as many as ``memory_budget_bytes`` allows, default 4 GiB).
    ``progress(done_steps, total_steps)`` is called after each step of each chunk.

    ``backend``: ``"auto"`` (the default) runs the fused CPU kernel (``fused_kernel``: one compiled
    pass per Runge–Kutta stage, float32, in place) when the device is the CPU, the dtype float32 and
    the system has one (the relative car model), else torch; ``"fused"`` insists (a clear error
    where it cannot), ``"torch"`` forces the torch path. ``compile`` concerns the torch path only:
    ``"on"`` runs its right-hand side through ``torch.compile``, ``"auto"`` does so when the solve is
    large enough to repay the compile time, and a compile failure falls back to eager mode with a
    warning. ``threads`` > 0 sets the CPU threads for the solve only (restored afterwards); 0 lets
    the fused path choose between one thread and all by timing its own steps (re-checked as it
    goes: on a shared, loaded machine one thread can beat two contended ones), and torch use its
    default. ``dtype``: the torch path's (default float32; the fused kernel runs in float32 only).
    The CUDA path is the torch path; where no GPU is lent it is tested on the CPU only (the same
    code with ``backend="torch"``), not on a GPU.
    """
    if backend not in BACKENDS:
        raise ValueError(f"unknown solver backend {backend!r} ({', '.join(BACKENDS)})")
    if not (horizon_s > 0 and math.isfinite(horizon_s)):
        raise ValueError(f"horizon must be positive, got {horizon_s}")
    if tuple(target.shape) != system.grid.shape:
        raise ValueError(f"target shape {target.shape} does not match the grid {system.grid.shape}")
    kind = device_kind(device)
    f32 = dtype is None or str(dtype) == "torch.float32"
    fused_ok = kind == "cpu" and f32 and system.grid.ndim == 5 and _has_fused(system)
    if backend == "fused" and not fused_ok:
        raise RuntimeError(
            f"the fused solver kernel needs the CPU, float32 and a system with a fused kernel "
            f"(got device {kind}, {dtype or 'float32'}, {type(system).__name__}); use backend 'torch'"
        )
    if backend == "fused" or (backend == "auto" and fused_ok):
        return _solve_fused(
            system,
            target,
            horizon_s,
            scheme,
            cfl,
            memory_budget_bytes,
            batch_size,
            progress,
            on_chunk,
            threads,
        )
    import torch

    dev = resolve_device(device) if isinstance(device, str) else device
    dtype = torch.float32 if dtype is None else dtype
    old_threads = torch.get_num_threads()
    if threads > 0:
        torch.set_num_threads(threads)
    try:
        return _solve(
            system,
            target,
            horizon_s,
            scheme,
            cfl,
            dev,
            dtype,
            memory_budget_bytes,
            batch_size,
            progress,
            on_chunk,
            compile,
        )
    finally:
        torch.set_num_threads(old_threads)


def _has_fused(system: System) -> bool:
    return type(system).fused_tables is not System.fused_tables


def _time_step(system: System, horizon_s: float, cfl: float) -> tuple[list[np.ndarray], float, int]:
    """(dissipation arrays, dt, number of steps): dt = cfl / max_s sum_i alpha_i(s) / dx_i."""
    grid = system.grid
    alphas64 = system.dissipation()
    dxs = grid.spacings
    rate = (
        sum(np.broadcast_to(a, grid.shape) / dx for a, dx in zip(alphas64, dxs))
        if grid.n_nodes < 5e6
        else None
    )
    if rate is None:  # bound memory for large grids: max of a sum <= evaluate slab by slab
        rate_max = 0.0
        for i0 in range(grid.shape[0]):
            acc: float | np.ndarray = 0.0
            for a, dx in zip(alphas64, dxs):
                ai = a[i0 : i0 + 1] if a.shape[0] > 1 else a
                acc = acc + ai / dx
            rate_max = max(rate_max, float(np.max(acc)))
    else:
        rate_max = float(np.max(rate))
    dt = cfl / rate_max if rate_max > 0 else horizon_s
    return alphas64, dt, math.ceil(horizon_s / dt - 1e-9)


def _chunks(
    B: int, grid: Grid, scheme: Scheme, memory_budget_bytes: int | None, batch_size: int | None, backend: str
) -> list[list[int]]:
    if batch_size is None:
        budget = memory_budget_bytes or 4 * 2**30
        batch_size = max(1, min(B, budget // max(1, estimate_bytes_per_entry(grid, scheme, backend=backend))))
    return [list(range(i, min(B, i + batch_size))) for i in range(0, B, batch_size)]


#: Runge–Kutta stages as (c_base, c_new): stage = c_base * V + c_new * (src + h L(src)) (Shu–Osher)
_RK_STAGES = {
    1: ((0.0, 1.0),),
    2: ((0.0, 1.0), (0.5, 0.5)),
    3: ((0.0, 1.0), (0.75, 0.25), (1.0 / 3.0, 2.0 / 3.0)),
}
_PROBE_EVERY = 64  # steps between two timings of one thread against all (fused path, threads = 0)
_ONE_THREAD_MARGIN = 0.85  # one thread is chosen only when its step takes less than this fraction of all's


def _solve_fused(
    system, target, horizon_s, scheme, cfl, memory_budget_bytes, batch_size, progress, on_chunk, threads
):
    from nabrt.brt_cache import fused_kernel as fk

    grid = system.grid
    alphas64, dt, n_steps = _time_step(system, horizon_s, cfl)
    tables = system.fused_tables(alphas64)
    B = system.batch
    chunks = _chunks(B, grid, scheme, memory_budget_bytes, batch_size, "fused")
    out = None if on_chunk is not None else np.empty((B,) + grid.shape, dtype=np.float32)
    space = fk.SPACE_CODES[scheme.space]
    stages = _RK_STAGES[scheme.rk]
    most = fk.max_threads()
    choice = ThreadChoice(most) if threads <= 0 else None
    old = fk.set_threads(threads if threads > 0 else most)
    t0 = time.perf_counter()
    total = n_steps * len(chunks)
    done = 0
    try:
        for idx in chunks:
            sub = tables.select(idx)
            sub_system = system.select(idx)
            V = np.empty((len(idx),) + grid.shape, dtype=np.float32)
            V[:] = target
            work = [np.empty_like(V) for _ in range(min(2, len(stages)))]
            t = 0.0
            for _ in range(n_steps):
                h = min(dt, horizon_s - t)
                if h <= 0:
                    break
                if choice is not None:
                    fk.set_threads(choice.next_threads())
                ts = time.perf_counter()
                acc = sub_system.step_accel(t, t + h, horizon_s)  # a time-varying band: this step's bound
                step_tables = sub if acc is None else sub.with_human_accel(*acc)
                V = _fused_rk_step(fk, V, work, h, space, stages, grid, step_tables)
                if choice is not None:
                    choice.record(time.perf_counter() - ts)
                t += h
                done += 1
                if progress is not None:
                    progress(done, total)
            if on_chunk is not None:
                on_chunk(idx, V)
            else:
                out[idx[0] : idx[-1] + 1] = V
            del V, work
        used = choice.current if choice is not None else threads
    finally:
        fk.set_threads(old)
    wall = time.perf_counter() - t0
    stats = SolveStats(
        steps=n_steps,
        dt_s=dt,
        wall_s=wall,
        ns_per_node_step=wall * 1e9 / (grid.n_nodes * B * max(1, n_steps)),
        device="cpu",
        batch_chunks=len(chunks),
        backend="fused",
        threads=used,
    )
    return out, stats


def _fused_rk_step(
    fk,
    V: np.ndarray,
    work: list[np.ndarray],
    h: float,
    space: int,
    stages: tuple[tuple[float, float], ...],
    grid: Grid,
    tables,
) -> np.ndarray:
    """One TVD RK step with the fused kernel; returns the array holding the new values (V or a work buffer)."""
    dxs, periodic = grid.spacings, grid.periodic
    a = work[0]
    fk.fused_stage(V, V, a, 0.0, 1.0, h, space, dxs, periodic, tables)  # a = V + h L(V)
    if len(stages) == 1:
        work[0] = V
        return a
    if len(stages) == 2:
        fk.fused_stage(a, V, V, 0.5, 0.5, h, space, dxs, periodic, tables)  # V = V/2 + (a + h L(a))/2
        return V
    b = work[1]
    fk.fused_stage(a, V, b, 0.75, 0.25, h, space, dxs, periodic, tables)
    fk.fused_stage(b, V, V, 1.0 / 3.0, 2.0 / 3.0, h, space, dxs, periodic, tables)
    return V


class ThreadChoice:
    """Chooses the fused kernel's thread count by timing its own steps: the first steps alternate
    ``most`` threads and one, then the faster runs, and every ``_PROBE_EVERY`` steps both are timed
    again (the load of a shared machine changes). Each count is timed twice and its faster step
    counts; one thread wins only if clearly faster (by ``_ONE_THREAD_MARGIN``): single timings are
    noisy, and on the demo build a noise-driven switch to one thread doubled the time (72.6 s against
    36.9 s with two, load ~2). Every timed step is a real step."""

    def __init__(self, most: int) -> None:
        self.most = max(1, most)
        self.current = self.most
        self._step = 0
        self._probe: list[int] = []
        self._times: dict[int, float] = {}
        self._pending: int | None = None
        if self.most > 1:
            self._probe = [self.most, 1, self.most, 1]

    def next_threads(self) -> int:
        if not self._probe and self.most > 1 and self._step and self._step % _PROBE_EVERY == 0:
            self._probe = [1, self.most, 1, self.most]
            self._times = {}
        self._pending = self._probe.pop(0) if self._probe else None
        return self._pending if self._pending is not None else self.current

    def record(self, seconds: float) -> None:
        self._step += 1
        if self._pending is None:
            return
        k = self._pending
        self._times[k] = min(seconds, self._times.get(k, float("inf")))
        if not self._probe and len(self._times) == 2:
            one, most = self._times[1], self._times[self.most]
            self.current = 1 if one < _ONE_THREAD_MARGIN * most else self.most


def _solve(
    system,
    target,
    horizon_s,
    scheme,
    cfl,
    dev,
    dtype,
    memory_budget_bytes,
    batch_size,
    progress,
    on_chunk,
    compile,
):
    import torch

    from nabrt.brt_cache.time_integration import rk_step

    grid = system.grid
    alphas64, dt, n_steps = _time_step(system, horizon_s, cfl)
    dxs = grid.spacings
    B = system.batch
    chunks = _chunks(B, grid, scheme, memory_budget_bytes, batch_size, "torch")
    alphas = [torch.as_tensor(a[None], dtype=dtype, device=dev) for a in alphas64]
    out = None if on_chunk is not None else np.empty((B,) + grid.shape, dtype=np.float32)
    t0 = time.perf_counter()
    total = n_steps * len(chunks)
    done = 0
    work = grid.n_nodes * B * n_steps * scheme.rk
    use_compile = compile == "on" or (compile == "auto" and work > _COMPILE_MIN_WORK)
    # a time-varying band swaps the Hamiltonian's bound tensors every step: a compiled graph would not see it
    use_compile = use_compile and all(b is None for b in getattr(system, "bands", [None]))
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
            acc = sub.step_accel(t, t + h, horizon_s)  # a time-varying band: this step's bound
            if acc is not None:
                sub.set_step_accel(*acc)
            V = rk_step(rhs, V, h, scheme.rk)
            t += h
            done += 1
            if progress is not None:
                progress(done, total)
        arr = V.to("cpu", torch.float32).numpy()
        if on_chunk is not None:
            on_chunk(idx, arr)
        else:
            out[idx[0] : idx[-1] + 1] = arr
        del V
    if dev.type == "cuda":
        torch.cuda.synchronize()
    wall = time.perf_counter() - t0
    stats = SolveStats(
        steps=n_steps,
        dt_s=dt,
        wall_s=wall,
        ns_per_node_step=wall * 1e9 / (grid.n_nodes * B * max(1, n_steps)),
        device=str(dev),
        batch_chunks=len(chunks),
        compile_s=compile_s,
    )
    return out, stats


# Node-stage evaluations above which "auto" compiles (31x31x15x9x9 WENO3: 103 s eager, 35 s compiled incl. 14 s compile).
_COMPILE_MIN_WORK = (
    5e8  # break-even measured near 2e8: compiled ~20 ns vs eager ~96 ns per node-stage, 14 s cold compile
)

log = logging.getLogger(__name__)


def _make_rhs(system, alphas, dxs, periodic, space, use_compile: bool, V_example: torch.Tensor):
    import torch

    def eager(V):
        return _rhs(system, V, alphas, dxs, periodic, space)

    if not use_compile:
        return eager
    try:
        compiled = torch.compile(eager, dynamic=False)
        with torch.no_grad():
            compiled(V_example.clone())  # compile now, so that a failure falls back before the solve
        return compiled
    except Exception as exc:
        log.warning(
            "torch.compile of the solver step failed (%s: %s); running eagerly", type(exc).__name__, exc
        )
        return eager
