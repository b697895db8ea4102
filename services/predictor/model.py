"""The trajectory model: a small multi-modal MLP whose modes are acceleration and heading-rate
profiles integrated from the current state (a kinematic output), over the agent-frame history
and, when a map is given, the nearby candidate lane paths.

Why this shape:
- The input is tiny (11 history steps, 3 lane polylines of 12 points) and the data set small
  (tens of thousands of correlated windows from a handful of intersections); the service must
  predict thousands of agents per second on one CPU core: an MLP.
- A mode is not a free set of 30 positions but two smooth profiles, longitudinal acceleration
  a(t) and heading rate omega(t), each piecewise linear between ``n_knots`` knots over the
  horizon, integrated from the current speed along the current heading. Zero output is exactly
  constant velocity, every output is a drivable path (no sideways jumps, no negative speed), and
  the 2 x n_knots numbers per mode leave little room to memorise one recording's tracking noise:
  on recordings never seen in training a free-position model was worse than constant velocity.
- ``hist_len`` (the fraction of the history grid that is observed) lets one model serve a track
  that appeared less than ``history_s`` ago; missing samples are filled by
  ``features.encode_histories`` and flagged per step.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import torch
from torch import nn

from nabrt.services.predictor.features import HIST_FEATURES, LANE_POINTS, N_LANES

__all__ = ["ModelSpec", "TrajectoryNet", "A_SCALE_MPS2", "OMEGA_SCALE_RADPS"]

#: Output scales: a raw head output of 1 is this much acceleration / heading rate.
A_SCALE_MPS2 = 2.0
OMEGA_SCALE_RADPS = 0.3
#: Integrated profiles are clipped to what cars do (m/s^2, rad/s).
A_CLIP_MPS2 = 8.0
OMEGA_CLIP_RADPS = 1.2


@dataclass(frozen=True)
class ModelSpec:
    """Shapes and sizes that the weights file's card records and loading checks."""

    history_steps: int = 11
    horizon_steps: int = 30
    dt_s: float = 0.1
    n_modes: int = 3
    hidden: int = 128
    lane_hidden: int = 64
    n_knots: int = 7
    output: str = "kinematic"
    #: Shrink towards constant velocity, chosen on held-out recordings after training (1 = the net as
    #: trained, 0 = constant velocity): the acceleration and heading-rate profiles are scaled by these.
    shrink_a: float = 1.0
    shrink_omega: float = 1.0

    def to_dict(self) -> dict:
        return asdict(self)


def hat_basis(n_knots: int, steps: int) -> torch.Tensor:
    """(n_knots, steps) piecewise-linear interpolation weights from knots evenly spaced over the
    horizon to the middle of each integration step."""
    if n_knots < 2:
        raise ValueError(f"n_knots must be >= 2, got {n_knots}")
    t = (torch.arange(steps, dtype=torch.float32) + 0.5) / steps * (n_knots - 1)
    knots = torch.arange(n_knots, dtype=torch.float32)
    return torch.clamp(1.0 - torch.abs(t[None, :] - knots[:, None]), min=0.0)


class TrajectoryNet(nn.Module):
    """History (N, H, F) + lanes (N, L, P, 2) → mode positions (N, K, T, 2) and logits (N, K).

    Positions are in the agent frame (x along the current heading) at t = dt, 2 dt, … T dt.
    Speeds are scaled by 1/10 and positions by 1/20 internally so that all inputs are O(1).
    ``profiles`` gives the (N, K, T) acceleration and heading-rate profiles behind the positions.
    """

    POS_SCALE_M = 20.0
    SPEED_SCALE_MPS = 10.0
    basis: torch.Tensor  # (n_knots, horizon_steps) buffer

    def __init__(self, spec: ModelSpec) -> None:
        super().__init__()
        if spec.output not in ("kinematic", "residual"):
            raise ValueError(
                f"unknown model output {spec.output!r} ('kinematic', or 'residual' for old files)"
            )
        if not (0.0 <= spec.shrink_a <= 1.0 and 0.0 <= spec.shrink_omega <= 1.0):
            raise ValueError(f"shrink factors must be in [0, 1], got {spec.shrink_a}, {spec.shrink_omega}")
        self.spec = spec
        hist_in = spec.history_steps * HIST_FEATURES
        self.lane_enc = nn.Sequential(
            nn.Linear(LANE_POINTS * 2 + 1, spec.lane_hidden),
            nn.ReLU(),
            nn.Linear(spec.lane_hidden, spec.lane_hidden),
            nn.ReLU(),
        )
        self.trunk = nn.Sequential(
            nn.Linear(hist_in + spec.lane_hidden + 2, spec.hidden),
            nn.ReLU(),
            nn.Linear(spec.hidden, spec.hidden),
            nn.ReLU(),
        )
        self.logit_head = nn.Linear(spec.hidden, spec.n_modes)
        if spec.output == "residual":
            # weights files written before the kinematic output: free positions over constant velocity
            self.trunk[0] = nn.Linear(hist_in + spec.lane_hidden + 1, spec.hidden)
            self.traj_head = nn.Linear(spec.hidden, spec.n_modes * spec.horizon_steps * 2)
            self.register_buffer("basis", hat_basis(2, spec.horizon_steps), persistent=False)
            return
        self.profile_head = nn.Linear(spec.hidden, spec.n_modes * 2 * spec.n_knots)
        with torch.no_grad():  # near constant velocity at first, but distinct per mode (breaks WTA ties)
            self.profile_head.weight.mul_(0.1)
            self.profile_head.bias.mul_(0.1)
        self.register_buffer("basis", hat_basis(spec.n_knots, spec.horizon_steps), persistent=False)

    def raw_profiles(
        self, hist: torch.Tensor, lanes: torch.Tensor, lane_valid: torch.Tensor, map_flag: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """(N, K, 2, T) unscaled acceleration / heading-rate profiles (before shrink, scale and clip)
        and (N, K) logits."""
        n = hist.shape[0]
        scale = hist.new_tensor(
            [1 / self.POS_SCALE_M, 1 / self.POS_SCALE_M, 1.0, 1.0, 1 / self.SPEED_SCALE_MPS, 1.0]
        )
        h = hist * scale
        lane_in = torch.cat(
            [lanes.reshape(n, N_LANES, LANE_POINTS * 2) / self.POS_SCALE_M, lane_valid[..., None]], dim=-1
        )
        lane_code = self.lane_enc(lane_in) * lane_valid[..., None]
        lane_pool = lane_code.max(dim=1).values
        hist_len = hist[:, :, 5].mean(dim=1, keepdim=True)
        z = self.trunk(torch.cat([h.reshape(n, -1), lane_pool, map_flag[:, None], hist_len], dim=-1))
        k, nk = self.spec.n_modes, self.spec.n_knots
        c = self.profile_head(z).reshape(n, k, 2, nk)
        return c @ self.basis, self.logit_head(z)

    @staticmethod
    def scale_profiles(
        raw: torch.Tensor, shrink_a: float, shrink_omega: float
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """(N, K, T) acceleration (m/s^2) and heading rate (rad/s) from :meth:`raw_profiles`."""
        accel = torch.clamp(raw[:, :, 0] * (A_SCALE_MPS2 * shrink_a), -A_CLIP_MPS2, A_CLIP_MPS2)
        omega = torch.clamp(
            raw[:, :, 1] * (OMEGA_SCALE_RADPS * shrink_omega), -OMEGA_CLIP_RADPS, OMEGA_CLIP_RADPS
        )
        return accel, omega

    def profiles(
        self, hist: torch.Tensor, lanes: torch.Tensor, lane_valid: torch.Tensor, map_flag: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """(N, K, T) acceleration (m/s^2) and heading rate (rad/s) per step, and (N, K) logits."""
        raw, logits = self.raw_profiles(hist, lanes, lane_valid, map_flag)
        accel, omega = self.scale_profiles(raw, self.spec.shrink_a, self.spec.shrink_omega)
        return accel, omega, logits

    def integrate(self, v0: torch.Tensor, accel: torch.Tensor, omega: torch.Tensor) -> torch.Tensor:
        """(N, K, T, 2) agent-frame positions from speed ``v0`` (N,) under the (N, K, T) profiles
        (speed never below 0; midpoint rule for speed and heading within each step)."""
        dt = self.spec.dt_s
        v_end = torch.clamp(v0[:, None, None] + torch.cumsum(accel, dim=-1) * dt, min=0.0)
        v_start = torch.cat([v0[:, None, None].expand(-1, accel.shape[1], 1), v_end[..., :-1]], dim=-1)
        psi_end = torch.cumsum(omega, dim=-1) * dt
        psi_mid = psi_end - 0.5 * omega * dt
        ds = 0.5 * (v_start + v_end) * dt
        x = torch.cumsum(ds * torch.cos(psi_mid), dim=-1)
        y = torch.cumsum(ds * torch.sin(psi_mid), dim=-1)
        return torch.stack([x, y], dim=-1)

    def forward(
        self, hist: torch.Tensor, lanes: torch.Tensor, lane_valid: torch.Tensor, map_flag: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        if self.spec.output == "residual":
            return self._residual_forward(hist, lanes, lane_valid, map_flag)
        accel, omega, logits = self.profiles(hist, lanes, lane_valid, map_flag)
        return self.integrate(hist[:, -1, 4], accel, omega), logits

    def _residual_forward(
        self, hist: torch.Tensor, lanes: torch.Tensor, lane_valid: torch.Tensor, map_flag: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """The old output: free per-step residuals over constant velocity (loads old weights files)."""
        n = hist.shape[0]
        h = hist.clone()
        h[..., 0:2] = h[..., 0:2] / self.POS_SCALE_M
        h[..., 4] = h[..., 4] / self.SPEED_SCALE_MPS
        lane_in = torch.cat(
            [lanes.reshape(n, N_LANES, LANE_POINTS * 2) / self.POS_SCALE_M, lane_valid[..., None]], dim=-1
        )
        lane_pool = (self.lane_enc(lane_in) * lane_valid[..., None]).max(dim=1).values
        z = self.trunk(torch.cat([h.reshape(n, -1), lane_pool, map_flag[:, None]], dim=-1))
        k, t = self.spec.n_modes, self.spec.horizon_steps
        resid = self.traj_head(z).reshape(n, k, t, 2) * self.POS_SCALE_M
        steps = torch.arange(1, t + 1, dtype=hist.dtype) * self.spec.dt_s
        cv = torch.stack(
            [hist[:, -1, 4][:, None] * steps[None, :], torch.zeros(n, t, dtype=hist.dtype)], dim=-1
        )
        return cv[:, None] + resid, self.logit_head(z)
