"""Level-set solver of the HJI variational inequality for backward-reachable tubes, in torch.

Solves V(s, 0) = l(s), dV/dtau = min(0, H(s, grad V)) backwards over the horizon — exactly the
tube mode of hj_reachability's ``backwards_reachable_tube`` post-processor (V never increases) —
with the Lax–Friedrichs numerical Hamiltonian

    H_LF = H(s, (p- + p+)/2) + sum_i alpha_i(s) * (p+_i - p-_i) / 2,

upwind one-sided derivatives p-/p+ of first order, ENO2 or WENO3, TVD Runge–Kutta of order 1–3
and a CFL-limited step dt = cfl / max_s sum_i alpha_i(s)/dx_i (constant in time, because alpha
depends on the state only). Periodic dimensions wrap; the others extrapolate away from zero, as
hj_reachability does by default.

A *batch* of value functions (one per human bound of a lattice) is solved together on one grid.
Their dissipation alpha is shared — computed for the widest bound of the whole lattice — so a
narrower bound's BRT stays inside the wider one's (NOTES.md: per-entry dissipation broke nesting).

Systems implement :class:`System`: tensors built once on a device, the Hamiltonian of a batch of
gradients, and the shared dissipation coefficients. :class:`RelativeSystem` is the 5-D relative
car model (paper eq. 3) with speeds saturated at the box; :class:`Air3D` the classic 3-D game,
used to cross-check against hj_reachability on a second system.
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass
from typing import Callable, Sequence

import numpy as np
import torch

from nabrt.brt_cache.grid import Grid
from nabrt.common.dynamics import (
    HumanBounds,
    RobotLimits,
    beta_max_at,
    partial_max_magnitudes,
    saturated_accel_bounds,
)

__all__ = ["SOLVER_VERSION", "ACCURACY", "Scheme", "System", "RelativeSystem", "Air3D", "SolveStats",
           "solve_brt", "target_values", "target_spec", "target_reach_m", "car_pair_signed_distance", "resolve_device", "estimate_bytes_per_entry"]

SOLVER_VERSION = "2"  # 2: speed-dependent steering bound, cars target

WENO_EPS = 1e-6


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


class System:
    """A dynamical game on a grid: batch of Hamiltonians and shared dissipation (torch, on a device)."""

    grid: Grid
    batch: int

    def build(self, device: torch.device, dtype: torch.dtype) -> None:
        raise NotImplementedError

    def hamiltonian(self, p: Sequence[torch.Tensor]) -> torch.Tensor:
        """H at every node for gradients ``p[i]`` of shape (B, *grid.shape)."""
        raise NotImplementedError

    def dissipation(self) -> list[np.ndarray]:
        """alpha_i(s) >= max |f_i| over the controls, one float64 array per dimension broadcastable to the grid."""
        raise NotImplementedError

    def select(self, indices: Sequence[int]) -> "System":
        """The same system restricted to some batch members (the dissipation stays shared)."""
        raise NotImplementedError


def _grid_coords(grid: Grid, device, dtype) -> list[torch.Tensor]:
    out = []
    for d, c in enumerate(grid.coordinate_vectors()):
        shape = [1] * (grid.ndim + 1)
        shape[d + 1] = len(c)
        out.append(torch.as_tensor(c, dtype=dtype, device=device).reshape(shape))
    return out


def _compress(a: np.ndarray) -> np.ndarray:
    """Reduce an array along every axis on which it is constant (exactly), keeping broadcastability."""
    for d in range(a.ndim):
        if a.shape[d] > 1 and np.all(a == a.take([0], axis=d)):
            a = a.take([0], axis=d)
    return a


class RelativeSystem(System):
    """The relative car dynamics (paper eq. 3) for a batch of human bounds.

    ``dissipation_bounds`` is the (widest) human bound whose magnitudes set the shared
    Lax–Friedrichs coefficients; by default the union of the batch's bounds.
    """

    def __init__(self, grid: Grid, car, robot: RobotLimits, humans: Sequence[HumanBounds], v_max_mps: float,
                 dissipation_bounds: HumanBounds | None = None) -> None:
        if grid.ndim != 5:
            raise ValueError("RelativeSystem needs a 5-D grid")
        if not humans:
            raise ValueError("need at least one human bound")
        self.grid = grid
        self.car = car
        self.robot = robot
        self.humans = list(humans)
        self.batch = len(self.humans)
        self.v_max_mps = float(v_max_mps)
        if dissipation_bounds is None:
            dissipation_bounds = HumanBounds(min(h.a_lo_mps2 for h in humans), max(h.a_hi_mps2 for h in humans),
                                             min(h.omega_lo_radps for h in humans),
                                             max(h.omega_hi_radps for h in humans))
        self.dissipation_bounds = dissipation_bounds
        self._built = False

    def select(self, indices: Sequence[int]) -> "RelativeSystem":
        return RelativeSystem(self.grid, self.car, self.robot, [self.humans[i] for i in indices], self.v_max_mps,
                              self.dissipation_bounds)

    def build(self, device, dtype) -> None:
        g = self.grid
        x, y, psi, vr, vh = _grid_coords(g, device, dtype)
        self.x, self.y, self.vr = x, y, vr
        self.vh_cos = vh * torch.cos(psi)
        self.vh_sin = vh * torch.sin(psi)
        self.inv_lr = 1.0 / float(self.car.l_r_m)
        vr64 = g.coordinate_vectors()[3]
        # The steering bound may shrink with v_r (lateral-acceleration limit): one value per v_r node.
        bm = beta_max_at(vr64, self.robot, self.car)
        self.sm, self.cm, self.tm = (torch.as_tensor(f(bm), dtype=dtype, device=device).reshape(1, 1, 1, 1, -1, 1)
                                     for f in (np.sin, np.cos, np.tan))
        vh64 = g.coordinate_vectors()[4]
        rlo, rhi = saturated_accel_bounds(vr64, self.robot.a_lo_mps2, self.robot.a_hi_mps2, self.v_max_mps)
        self.r_lo = torch.as_tensor(rlo, dtype=dtype, device=device).reshape(1, 1, 1, 1, -1, 1)
        self.r_hi = torch.as_tensor(rhi, dtype=dtype, device=device).reshape(1, 1, 1, 1, -1, 1)
        hlo, hhi = [], []
        for h in self.humans:
            lo, hi = saturated_accel_bounds(vh64, h.a_lo_mps2, h.a_hi_mps2, self.v_max_mps)
            hlo.append(lo)
            hhi.append(hi)
        B = self.batch
        self.h_lo = torch.as_tensor(np.stack(hlo), dtype=dtype, device=device).reshape(B, 1, 1, 1, 1, -1)
        self.h_hi = torch.as_tensor(np.stack(hhi), dtype=dtype, device=device).reshape(B, 1, 1, 1, 1, -1)
        self.om_lo = torch.as_tensor([h.omega_lo_radps for h in self.humans], dtype=dtype,
                                     device=device).reshape(B, 1, 1, 1, 1, 1)
        self.om_hi = torch.as_tensor([h.omega_hi_radps for h in self.humans], dtype=dtype,
                                     device=device).reshape(B, 1, 1, 1, 1, 1)
        self._built = True

    def hamiltonian(self, p: Sequence[torch.Tensor]) -> torch.Tensor:
        p1, p2, p3, p4, p5 = p
        # Steering: v_r * max_beta (A sin beta + B cos beta), closed form (common.dynamics.steering_value).
        A = p1 * self.y
        A.sub_(p2 * self.x).sub_(p3).mul_(self.inv_lr).sub_(p2)
        Bc = -p1
        absA = A.abs_()
        inside = (Bc > 0) & (absA <= Bc * self.tm)
        steer = torch.where(inside, torch.sqrt(absA * absA + Bc * Bc), Bc * self.cm + absA * self.sm)
        H = steer.mul_(self.vr)
        H.addcmul_(p1, self.vh_cos).addcmul_(p2, self.vh_sin)
        H.addcmul_(p4, torch.where(p4 > 0, self.r_hi, self.r_lo))
        H.addcmul_(p5, torch.where(p5 > 0, self.h_lo, self.h_hi))
        H.addcmul_(p3, torch.where(p3 > 0, self.om_lo, self.om_hi))
        return H

    def dissipation(self) -> list[np.ndarray]:
        g = self.grid
        cv = g.coordinate_vectors()
        out = []
        # alpha_i depends on few coordinates; evaluate on the full grid in slabs of x to bound memory.
        full = []
        for i0 in range(len(cv[0])):
            s = np.stack(np.meshgrid(cv[0][i0:i0 + 1], *cv[1:], indexing="ij"), -1)
            full.append(partial_max_magnitudes(s, self.robot, self.dissipation_bounds, self.car, self.v_max_mps))
        alpha = np.concatenate(full, axis=0)
        for d in range(5):
            out.append(_compress(alpha[..., d]))
        return out


class Air3D(System):
    """Air3D (Mitchell 2005): evader a (controls omega_a, maximises), pursuer b (omega_b, disturbance).

    dx = -v_a + v_b cos(psi) + omega_a*y, dy = v_b sin(psi) - omega_a*x, dpsi = omega_b - omega_a.
    """

    def __init__(self, grid: Grid, v_a: float = 5.0, v_b: float = 5.0, omega_a_max: float = 1.0,
                 omega_b_max: float = 1.0) -> None:
        self.grid = grid
        self.batch = 1
        self.v_a, self.v_b, self.wa, self.wb = v_a, v_b, omega_a_max, omega_b_max

    def select(self, indices):
        return self

    def build(self, device, dtype) -> None:
        self.x, self.y, psi = _grid_coords(self.grid, device, dtype)
        self.fx = -self.v_a + self.v_b * torch.cos(psi)
        self.fy = self.v_b * torch.sin(psi)

    def hamiltonian(self, p):
        p1, p2, p3 = p
        lever = p1 * self.y - p2 * self.x - p3
        return p1 * self.fx + p2 * self.fy + self.wa * lever.abs() - self.wb * p3.abs()

    def dissipation(self):
        x, y, psi = np.meshgrid(*self.grid.coordinate_vectors(), indexing="ij")
        ax = np.abs(-self.v_a + self.v_b * np.cos(psi)) + self.wa * np.abs(y)
        ay = np.abs(self.v_b * np.sin(psi)) + self.wa * np.abs(x)
        ap = np.full(x.shape, self.wa + self.wb)
        return [_compress(a) for a in (ax, ay, ap)]


def target_spec(car) -> dict:
    """The collision target of a ``CarConfig`` as a plain dict (what the manifest records and
    :func:`target_values` takes): ``{"kind": "cars"|"box"|"disc", ...its sizes}``."""
    if car.target == "cars":
        return {"kind": "cars", "ego_length_m": car.length_m, "ego_width_m": car.width_m,
                "other_length_m": car.other_length_m, "other_width_m": car.other_width_m}
    if car.target == "box":
        return {"kind": "box", "half_length_m": car.collision_half_length_m,
                "half_width_m": car.collision_half_width_m}
    return {"kind": "disc", "radius_m": car.collision_radius_m}


def target_reach_m(spec: dict) -> float:
    """Largest centre distance at which the target can hold (l <= 0 only within it)."""
    if spec["kind"] == "disc":
        return float(spec["radius_m"])
    if spec["kind"] == "box":
        return float(math.hypot(spec["half_length_m"], spec["half_width_m"]))
    return 0.5 * (math.hypot(spec["ego_length_m"], spec["ego_width_m"])
                  + math.hypot(spec["other_length_m"], spec["other_width_m"]))


def car_pair_signed_distance(x: np.ndarray, y: np.ndarray, psi: float, ego_half_m: tuple[float, float],
                             other_half_m: tuple[float, float]) -> np.ndarray:
    """Signed distance between the ego's box (centred, axis-aligned) and the other car's box centred
    at (x, y) with heading psi: the distance between them when apart, minus the penetration depth
    when they overlap. It is the signed distance from (x, y) to the Minkowski sum of the two boxes,
    a convex polygon (an octagon at oblique psi), computed exactly.
    """
    from scipy.spatial import ConvexHull

    a, b = ego_half_m
    c, d = other_half_m
    corners = np.array([[1, 1], [-1, 1], [-1, -1], [1, -1]], dtype=np.float64)
    rot = np.array([[math.cos(psi), -math.sin(psi)], [math.sin(psi), math.cos(psi)]])
    sums = (corners * (a, b))[:, None, :] + ((corners * (c, d)) @ rot.T)[None, :, :]
    pts = sums.reshape(-1, 2)
    poly = pts[ConvexHull(pts).vertices]  # counter-clockwise
    p = np.stack(np.broadcast_arrays(np.asarray(x, float), np.asarray(y, float)), -1)
    v0, v1 = poly, np.roll(poly, -1, axis=0)
    edge = v1 - v0
    length = np.linalg.norm(edge, axis=1)
    normal = np.stack([edge[:, 1], -edge[:, 0]], -1) / length[:, None]  # outward for CCW
    rel = p[..., None, :] - v0
    plane = np.einsum("...ke,ke->...k", rel, normal)
    inside_value = plane.max(-1)
    t = np.clip(np.einsum("...ke,ke->...k", rel, edge) / (length ** 2), 0.0, 1.0)
    closest = v0 + t[..., None] * edge
    seg = np.linalg.norm(p[..., None, :] - closest, axis=-1).min(-1)
    return np.where(inside_value <= 0.0, inside_value, seg)


def target_values(grid: Grid, kind: str, *, half_length_m: float = 3.5, half_width_m: float = 1.5,
                  radius_m: float = 3.0, ego_length_m: float = 4.6, ego_width_m: float = 2.1,
                  other_length_m: float = 4.6, other_width_m: float = 2.1) -> np.ndarray:
    """l(s) on the grid (float64). ``cars``: signed distance between the two cars' boxes (depends on
    x, y and psi; zero at contact); ``box``: signed distance to |x|<=hl, |y|<=hw; ``disc``: to a disc."""
    cv = grid.coordinate_vectors()
    x = cv[0].reshape((-1,) + (1,) * (grid.ndim - 1))
    y = cv[1].reshape((1, -1) + (1,) * (grid.ndim - 2))
    if kind == "disc":
        l2 = np.sqrt(x * x + y * y) - radius_m
    elif kind == "box":
        qx, qy = np.abs(x) - half_length_m, np.abs(y) - half_width_m
        outside = np.sqrt(np.maximum(qx, 0) ** 2 + np.maximum(qy, 0) ** 2)
        l2 = outside + np.minimum(np.maximum(qx, qy), 0.0)
    elif kind == "cars":
        if grid.ndim < 3:
            raise ValueError("the cars target needs a psi dimension")
        xx, yy = np.meshgrid(cv[0], cv[1], indexing="ij")
        slabs = [car_pair_signed_distance(xx, yy, float(p), (ego_length_m / 2, ego_width_m / 2),
                                          (other_length_m / 2, other_width_m / 2)) for p in cv[2]]
        l2 = np.stack(slabs, -1).reshape(xx.shape + (len(cv[2]),) + (1,) * (grid.ndim - 3))
    else:
        raise ValueError(f"unknown target {kind!r} (cars, box or disc)")
    return np.broadcast_to(l2, grid.shape).copy()


# ---------------------------------------------------------------------------------------------
# derivatives


def _pad(V: torch.Tensor, dim: int, k: int, periodic: bool) -> torch.Tensor:
    n = V.shape[dim]
    if periodic:
        return torch.cat([V.narrow(dim, n - k, k), V, V.narrow(dim, 0, k)], dim)
    v0, v1 = V.narrow(dim, 0, 1), V.narrow(dim, 1, 1)
    w0, w1 = V.narrow(dim, n - 1, 1), V.narrow(dim, n - 2, 1)
    sl = torch.sign(v0) * (v1 - v0).abs()
    sr = torch.sign(w0) * (w0 - w1).abs()
    left = [v0 + sl * j for j in range(k, 0, -1)]
    right = [w0 + sr * j for j in range(1, k + 1)]
    return torch.cat(left + [V] + right, dim)


def _minabs(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    return torch.where(a.abs() < b.abs(), a, b)


def _one_sided(V: torch.Tensor, dim: int, dx: float, periodic: bool, space: str):
    """(mean of p- and p+, p+ - p-) along ``dim`` (both shaped like V)."""
    n = V.shape[dim]
    if space == "first":
        P = _pad(V, dim, 1, periodic)
        D = P.narrow(dim, 1, n + 1) - P.narrow(dim, 0, n + 1)
        D.mul_(1.0 / dx)
        left, right = D.narrow(dim, 0, n), D.narrow(dim, 1, n)
        mean = left + right
        mean.mul_(0.5)
        return mean, right - left
    P = _pad(V, dim, 2, periodic)
    D = P.narrow(dim, 1, n + 3) - P.narrow(dim, 0, n + 3)  # D[i+1] = D_{i-1/2}
    D.mul_(1.0 / dx)
    E = D.narrow(dim, 1, n + 2) - D.narrow(dim, 0, n + 2)  # E[i+1] = second difference at node i
    Dm, D0, Dp, Dpp = (D.narrow(dim, j, n) for j in range(4))  # D_{i-3/2}, D_{i-1/2}, D_{i+1/2}, D_{i+3/2}
    Em, E0, Ep = (E.narrow(dim, j, n) for j in range(3))
    if space == "eno2":
        left = D0 + 0.5 * _minabs(Em, E0)
        right = Dp - 0.5 * _minabs(E0, Ep)
    else:  # weno3
        cen = (D0 + Dp) * 0.5
        s_m = Em * Em + WENO_EPS
        s_m = s_m * s_m
        s_0 = E0 * E0 + WENO_EPS
        s_0 = s_0 * s_0
        s_p = Ep * Ep + WENO_EPS
        s_p = s_p * s_p
        # left: (1/3) on the upwind stencil (3 D_{i-1/2} - D_{i-3/2})/2, (2/3) on the central one.
        wl_up = s_0 / (s_0 + 2.0 * s_m)  # = (1/3)/s_m / ((1/3)/s_m + (2/3)/s_0)
        left = cen + wl_up * ((1.5 * D0 - 0.5 * Dm) - cen)
        wr_up = s_0 / (s_0 + 2.0 * s_p)
        right = cen + wr_up * ((1.5 * Dp - 0.5 * Dpp) - cen)
    mean = left + right
    mean.mul_(0.5)
    return mean, right.sub_(left)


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
        mean, jump = _one_sided(V, d + 1, dxs[d], periodic[d], space)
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
    n_steps = int(math.ceil(horizon_s / dt - 1e-9))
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
            V = _rk_step(rhs, V, h, scheme.rk)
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


@torch.no_grad()
def _rk_step(rhs, V, h: float, rk: int) -> torch.Tensor:
    """One TVD Runge–Kutta step of order ``rk`` (Shu–Osher form), in place where possible."""
    L = rhs(V)
    if rk == 1:
        return V.add_(L, alpha=h)
    V1 = V + h * L
    del L
    if rk == 2:
        V1.add_(rhs(V1), alpha=h)
        return V1.add_(V).mul_(0.5)
    V1.add_(rhs(V1), alpha=h)  # V1 + h L(V1)
    V2 = V1.mul_(0.25).add_(V, alpha=0.75)
    V2.add_(rhs(V2), alpha=h)
    return V2.mul_(2.0 / 3.0).add_(V, alpha=1.0 / 3.0)
