"""TVD Runge–Kutta time stepping of order 1–3 (Shu–Osher form) for V' = L(V)."""

from __future__ import annotations

from collections.abc import Callable

import torch

__all__ = ["rk_step"]


@torch.no_grad()
def rk_step(rhs: Callable[[torch.Tensor], torch.Tensor], V: torch.Tensor, h: float, rk: int) -> torch.Tensor:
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
