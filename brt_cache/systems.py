"""The differential games the solver integrates: their Hamiltonian and Lax–Friedrichs dissipation.

A :class:`System` holds, for one grid, the tensors its Hamiltonian needs (built once on a device),
the Hamiltonian of a batch of gradients and the dissipation coefficients alpha_i(s) >= max |f_i|
shared by the batch. :class:`RelativeSystem` is the 5-D relative car model (paper eq. 3) with speeds
saturated at the box, one batch member per human bound; :class:`Air3D` the classic 3-D game, used
to cross-check against hj_reachability on a second system. The closed-form optima come from
``nabrt.common.dynamics``, so the safety controller applies exactly the control the BRT assumed.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Protocol

import numpy as np
import numpy.typing as npt

from nabrt.brt_cache.fused_kernel import FusedTables
from nabrt.brt_cache.grid import Grid
from nabrt.common.dynamics import (
    HumanBounds,
    RobotLimits,
    beta_max_at,
    partial_max_magnitudes,
    saturated_accel_bounds,
)

if TYPE_CHECKING:  # torch is imported where a tensor is built: the fused CPU path runs without it
    import torch

__all__ = [
    "AccelBand",
    "Air3D",
    "CarGeometry",
    "RelativeSystem",
    "System",
    "compress_constant_axes",
    "grid_coordinates",
]


class CarGeometry(Protocol):
    """What the model needs of a car: the rear and front axle distances from the centre of mass."""

    @property
    def l_r_m(self) -> float: ...

    @property
    def l_f_m(self) -> float: ...


@dataclass(frozen=True)
class AccelBand:
    """A time-varying human acceleration bound: a_h(t) in [lo[k], hi[k]] for t in [edges[k], edges[k+1]].

    ``t`` is time from now (the controller's own time, 0 at the lookup), so the band of a profile
    a(t) +- m reads like the profile. The solver integrates in time-to-go tau = T - t and, over
    each of its steps, uses the hull of the pieces the step overlaps: piecewise constant per
    step and never narrower than the band (outward, like the lattice's rounding).
    """

    edges_s: tuple[float, ...]
    lo_mps2: tuple[float, ...]
    hi_mps2: tuple[float, ...]

    def __post_init__(self) -> None:
        e = tuple(float(v) for v in self.edges_s)
        lo = tuple(float(v) for v in self.lo_mps2)
        hi = tuple(float(v) for v in self.hi_mps2)
        if len(e) < 2 or len(lo) != len(e) - 1 or len(hi) != len(lo):
            raise ValueError("a band needs n + 1 edges and n (lo, hi) pieces")
        if e[0] != 0.0 or any(b <= a for a, b in zip(e, e[1:])):
            raise ValueError(f"band edges must start at 0 and increase, got {e}")
        if not all(math.isfinite(v) for v in e + lo + hi) or any(a > b for a, b in zip(lo, hi)):
            raise ValueError("band pieces must be finite with lo <= hi")
        object.__setattr__(self, "edges_s", e)
        object.__setattr__(self, "lo_mps2", lo)
        object.__setattr__(self, "hi_mps2", hi)

    @property
    def horizon_s(self) -> float:
        return self.edges_s[-1]

    @classmethod
    def constant(cls, lo: float, hi: float, horizon_s: float) -> AccelBand:
        return cls((0.0, float(horizon_s)), (float(lo),), (float(hi),))

    def hull(self) -> tuple[float, float]:
        """The smallest interval holding the whole band (what the dissipation must cover)."""
        return min(self.lo_mps2), max(self.hi_mps2)

    def hull_over(self, t0: float, t1: float) -> tuple[float, float]:
        """(lo, hi) over every piece that [t0, t1] (time from now) touches; a point takes its pieces."""
        e = self.edges_s
        eps = 1e-9 * max(1.0, e[-1])
        n = len(self.lo_mps2)
        if t1 - t0 <= eps:  # a point: the pieces it lies in (both at an edge)
            ks = [k for k in range(n) if e[k] <= t0 + eps and e[k + 1] >= t0 - eps]
        else:
            ks = [k for k in range(n) if e[k] < t1 - eps and e[k + 1] > t0 + eps]
        if not ks:  # outside the band's time range: the nearest end piece
            ks = [0] if t1 <= e[0] + eps else [n - 1]
        return min(self.lo_mps2[k] for k in ks), max(self.hi_mps2[k] for k in ks)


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

    def select(self, indices: Sequence[int]) -> System:
        """The same system restricted to some batch members (the dissipation stays shared)."""
        raise NotImplementedError

    def fused_tables(self, alphas: Sequence[np.ndarray]) -> FusedTables | None:
        """The coefficients of the fused CPU kernel (``fused_kernel``), or None where it has none."""
        return None

    def step_accel(
        self, tau0_s: float, tau1_s: float, horizon_s: float
    ) -> tuple[np.ndarray, np.ndarray] | None:
        """Per member and v_h node the saturated human acceleration bound over the solver step from
        time-to-go ``tau0_s`` to ``tau1_s``, or ``None`` when the bounds do not vary in time."""
        return None

    def set_step_accel(self, lo: np.ndarray, hi: np.ndarray) -> None:
        """Use ``step_accel``'s bounds in the torch Hamiltonian (after :meth:`build`)."""
        raise NotImplementedError


def grid_coordinates(grid: Grid, device: torch.device, dtype: torch.dtype) -> list[torch.Tensor]:
    """The grid's coordinate vectors as tensors shaped to broadcast over (B, *grid.shape)."""
    import torch

    out = []
    for d, c in enumerate(grid.coordinate_vectors()):
        shape = [1] * (grid.ndim + 1)
        shape[d + 1] = len(c)
        out.append(torch.as_tensor(c, dtype=dtype, device=device).reshape(shape))
    return out


def compress_constant_axes(a: np.ndarray) -> np.ndarray:
    """Reduce an array along every axis on which it is constant (exactly), keeping broadcastability."""
    for d in range(a.ndim):
        if a.shape[d] > 1 and np.all(a == a.take([0], axis=d)):
            a = a.take([0], axis=d)
    return a


class RelativeSystem(System):
    """The relative car dynamics (paper eq. 3) for a batch of human bounds.

    ``dissipation_bounds`` is the (widest) human bound whose magnitudes set the shared
    Lax–Friedrichs coefficients; by default the union of the batch's bounds.

    ``bands`` (one per member, ``None`` for a constant one) make a member's acceleration bound vary
    in time (:class:`AccelBand`, the time-varying Hamiltonian); its ``humans`` entry must hold the
    band's hull (checked), which sets the dissipation and the omega bound.
    """

    def __init__(
        self,
        grid: Grid,
        car: CarGeometry,
        robot: RobotLimits,
        humans: Sequence[HumanBounds],
        v_max_mps: float,
        dissipation_bounds: HumanBounds | None = None,
        bands: Sequence[AccelBand | None] | None = None,
    ) -> None:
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
            dissipation_bounds = HumanBounds(
                min(h.a_lo_mps2 for h in humans),
                max(h.a_hi_mps2 for h in humans),
                min(h.omega_lo_radps for h in humans),
                max(h.omega_hi_radps for h in humans),
            )
        self.dissipation_bounds = dissipation_bounds
        self.h_lo: torch.Tensor  # (B, 1, 1, 1, 1, n4), set by build (and per step by set_step_accel)
        self.h_hi: torch.Tensor
        self.bands: list[AccelBand | None] = [None] * self.batch if bands is None else list(bands)
        if len(self.bands) != self.batch:
            raise ValueError(f"{len(self.bands)} bands for {self.batch} human bounds")
        for h, band in zip(self.humans, self.bands):
            if band is None:
                continue
            lo, hi = band.hull()
            if lo < h.a_lo_mps2 - 1e-9 or hi > h.a_hi_mps2 + 1e-9:
                raise ValueError(f"band hull ({lo}, {hi}) is not inside its human bound {h}")
        self._built = False

    def select(self, indices: Sequence[int]) -> RelativeSystem:
        return RelativeSystem(
            self.grid,
            self.car,
            self.robot,
            [self.humans[i] for i in indices],
            self.v_max_mps,
            self.dissipation_bounds,
            [self.bands[i] for i in indices],
        )

    def step_accel(
        self, tau0_s: float, tau1_s: float, horizon_s: float
    ) -> tuple[np.ndarray, np.ndarray] | None:
        if all(b is None for b in self.bands):
            return None
        for b in self.bands:
            if b is not None and abs(b.horizon_s - horizon_s) > 1e-6:
                raise ValueError(f"a band over {b.horizon_s} s cannot be solved over a {horizon_s} s horizon")
        vh64 = self.grid.coordinate_vectors()[4]
        los, his = [], []
        for h, band in zip(self.humans, self.bands):
            if band is None:
                a_lo, a_hi = h.a_lo_mps2, h.a_hi_mps2
            else:  # time-to-go [tau0, tau1] is time from now [T - tau1, T - tau0]
                a_lo, a_hi = band.hull_over(horizon_s - tau1_s, horizon_s - tau0_s)
            lo, hi = saturated_accel_bounds(vh64, a_lo, a_hi, self.v_max_mps)
            los.append(lo)
            his.append(hi)
        return np.stack(los), np.stack(his)

    def set_step_accel(self, lo: np.ndarray, hi: np.ndarray) -> None:
        import torch

        B = self.batch
        self.h_lo = torch.as_tensor(lo, dtype=self.h_lo.dtype, device=self.h_lo.device).reshape(
            B, 1, 1, 1, 1, -1
        )
        self.h_hi = torch.as_tensor(hi, dtype=self.h_hi.dtype, device=self.h_hi.device).reshape(
            B, 1, 1, 1, 1, -1
        )

    def build(self, device: torch.device, dtype: torch.dtype) -> None:
        import torch

        g = self.grid
        x, y, psi, vr, vh = grid_coordinates(g, device, dtype)
        self.x, self.y, self.vr = x, y, vr
        self.vh_cos = vh * torch.cos(psi)
        self.vh_sin = vh * torch.sin(psi)
        self.inv_lr = 1.0 / float(self.car.l_r_m)
        vr64 = g.coordinate_vectors()[3]
        # The steering bound may shrink with v_r (lateral-acceleration limit): one value per v_r node.
        bm = beta_max_at(vr64, self.robot, self.car)
        self.sm, self.cm, self.tm = (
            torch.as_tensor(f(bm), dtype=dtype, device=device).reshape(1, 1, 1, 1, -1, 1)
            for f in (np.sin, np.cos, np.tan)
        )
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
        self.om_lo = torch.as_tensor(
            [h.omega_lo_radps for h in self.humans], dtype=dtype, device=device
        ).reshape(B, 1, 1, 1, 1, 1)
        self.om_hi = torch.as_tensor(
            [h.omega_hi_radps for h in self.humans], dtype=dtype, device=device
        ).reshape(B, 1, 1, 1, 1, 1)
        self._built = True

    def hamiltonian(self, p: Sequence[torch.Tensor]) -> torch.Tensor:
        import torch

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

    def fused_tables(self, alphas: Sequence[np.ndarray]) -> FusedTables:
        """The kernel's float32 tables, the same quantities :meth:`build` puts in tensors; ``alphas``
        are :meth:`dissipation`'s arrays (shared by the batch)."""
        g = self.grid
        f32 = np.float32
        x, y, psi, vr, vh = (np.asarray(c, dtype=f32) for c in g.coordinate_vectors())
        vr64, vh64 = g.coordinate_vectors()[3], g.coordinate_vectors()[4]
        bm = beta_max_at(vr64, self.robot, self.car)
        rlo, rhi = saturated_accel_bounds(vr64, self.robot.a_lo_mps2, self.robot.a_hi_mps2, self.v_max_mps)
        hb = [saturated_accel_bounds(vh64, h.a_lo_mps2, h.a_hi_mps2, self.v_max_mps) for h in self.humans]
        n3, n4 = g.shape[3], g.shape[4]
        expanded = []
        for a in alphas:
            a = np.asarray(a)
            if a.ndim != 5:
                raise ValueError(f"dissipation arrays must be 5-D, got shape {a.shape}")
            expanded.append(np.ascontiguousarray(np.broadcast_to(a, a.shape[:3] + (n3, n4)), dtype=f32))

        def c(v: npt.ArrayLike) -> np.ndarray:
            return np.ascontiguousarray(v, dtype=f32)

        return FusedTables(
            x=x,
            y=y,
            vr=vr,
            vh_cos=c(vh[None, :] * np.cos(psi)[:, None]),
            vh_sin=c(vh[None, :] * np.sin(psi)[:, None]),
            sm=c(np.sin(bm)),
            cm=c(np.cos(bm)),
            tm=c(np.tan(bm)),
            r_lo=c(rlo),
            r_hi=c(rhi),
            h_lo=c(np.stack([lo for lo, _ in hb])),
            h_hi=c(np.stack([hi for _, hi in hb])),
            om_lo=c([h.omega_lo_radps for h in self.humans]),
            om_hi=c([h.omega_hi_radps for h in self.humans]),
            inv_lr=1.0 / float(self.car.l_r_m),
            alphas=tuple(expanded),
        )

    def dissipation(self) -> list[np.ndarray]:
        g = self.grid
        cv = g.coordinate_vectors()
        out = []
        # alpha_i depends on few coordinates; evaluate on the full grid in slabs of x to bound memory.
        full = []
        for i0 in range(len(cv[0])):
            s = np.stack(np.meshgrid(cv[0][i0 : i0 + 1], *cv[1:], indexing="ij"), -1)
            full.append(
                partial_max_magnitudes(s, self.robot, self.dissipation_bounds, self.car, self.v_max_mps)
            )
        alpha = np.concatenate(full, axis=0)
        for d in range(5):
            out.append(compress_constant_axes(alpha[..., d]))
        return out


class Air3D(System):
    """Air3D (Mitchell 2005): evader a (controls omega_a, maximises), pursuer b (omega_b, disturbance).

    dx = -v_a + v_b cos(psi) + omega_a*y, dy = v_b sin(psi) - omega_a*x, dpsi = omega_b - omega_a.
    """

    def __init__(
        self,
        grid: Grid,
        v_a: float = 5.0,
        v_b: float = 5.0,
        omega_a_max: float = 1.0,
        omega_b_max: float = 1.0,
    ) -> None:
        self.grid = grid
        self.batch = 1
        self.v_a, self.v_b, self.wa, self.wb = v_a, v_b, omega_a_max, omega_b_max

    def select(self, indices: Sequence[int]) -> Air3D:
        return self

    def build(self, device: torch.device, dtype: torch.dtype) -> None:
        import torch

        self.x, self.y, psi = grid_coordinates(self.grid, device, dtype)
        self.fx = -self.v_a + self.v_b * torch.cos(psi)
        self.fy = self.v_b * torch.sin(psi)

    def hamiltonian(self, p: Sequence[torch.Tensor]) -> torch.Tensor:
        p1, p2, p3 = p
        lever = p1 * self.y - p2 * self.x - p3
        return p1 * self.fx + p2 * self.fy + self.wa * lever.abs() - self.wb * p3.abs()

    def dissipation(self) -> list[np.ndarray]:
        x, y, psi = np.meshgrid(*self.grid.coordinate_vectors(), indexing="ij")
        ax = np.abs(-self.v_a + self.v_b * np.cos(psi)) + self.wa * np.abs(y)
        ay = np.abs(self.v_b * np.sin(psi)) + self.wa * np.abs(x)
        ap = np.full(x.shape, self.wa + self.wb)
        return [compress_constant_axes(a) for a in (ax, ay, ap)]
