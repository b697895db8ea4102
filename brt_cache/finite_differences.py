"""Upwind one-sided derivatives on a grid (torch): first order, ENO2 and WENO3.

For each dimension they give the mean of the left and right derivatives p-, p+ and their jump
p+ - p-, which the Lax–Friedrichs Hamiltonian takes. Periodic dimensions wrap; the others are
padded by extrapolation *away from zero* (ghost node j beyond the end = end value + j * sign(end) *
|end - neighbour|), hj_reachability's default boundary condition. The fused CPU kernel
(``fused_kernel.py``) computes the same formulas node by node.
"""

from __future__ import annotations

import torch

__all__ = ["WENO_EPS", "one_sided", "pad"]

WENO_EPS = 1e-6


def pad(V: torch.Tensor, dim: int, k: int, periodic: bool) -> torch.Tensor:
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


def one_sided(V: torch.Tensor, dim: int, dx: float, periodic: bool, space: str):
    """(mean of p- and p+, p+ - p-) along ``dim`` (both shaped like V)."""
    n = V.shape[dim]
    if space == "first":
        P = pad(V, dim, 1, periodic)
        D = P.narrow(dim, 1, n + 1) - P.narrow(dim, 0, n + 1)
        D.mul_(1.0 / dx)
        left, right = D.narrow(dim, 0, n), D.narrow(dim, 1, n)
        mean = left + right
        mean.mul_(0.5)
        return mean, right - left
    P = pad(V, dim, 2, periodic)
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
