"""The trajectory model: a small multi-modal MLP (MultiPath-like) over the agent-frame history
and, when a map is given, the nearby candidate lane paths.

Why an MLP: the input is tiny (11 history steps, 3 lane polylines of 12 points), the data set is
small (a few thousand windows) and the service must predict thousands of agents per second on one
CPU core. Each mode is a residual over constant-velocity extrapolation, so an untrained or
uncertain model starts from a sane physical prior.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import torch
from torch import nn

from nabrt.services.predictor.features import HIST_FEATURES, LANE_POINTS, N_LANES

__all__ = ["ModelSpec", "TrajectoryNet"]


@dataclass(frozen=True)
class ModelSpec:
    """Shapes and sizes that the weights file's card records and loading checks."""

    history_steps: int = 11
    horizon_steps: int = 30
    dt_s: float = 0.1
    n_modes: int = 3
    hidden: int = 128
    lane_hidden: int = 64

    def to_dict(self) -> dict:
        return asdict(self)


class TrajectoryNet(nn.Module):
    """History (N, H, F) + lanes (N, L, P, 2) → mode positions (N, K, T, 2) and logits (N, K).

    Positions are in the agent frame (x along the current heading) at t = dt, 2 dt, … T dt.
    Speeds are scaled by 1/10 and positions by 1/20 internally so that all inputs are O(1).
    """

    POS_SCALE_M = 20.0
    SPEED_SCALE_MPS = 10.0
    t_s: torch.Tensor  # (horizon_steps,) registered as a buffer in __init__

    def __init__(self, spec: ModelSpec) -> None:
        super().__init__()
        self.spec = spec
        hist_in = spec.history_steps * HIST_FEATURES
        self.lane_enc = nn.Sequential(
            nn.Linear(LANE_POINTS * 2 + 1, spec.lane_hidden),
            nn.ReLU(),
            nn.Linear(spec.lane_hidden, spec.lane_hidden),
            nn.ReLU(),
        )
        self.trunk = nn.Sequential(
            nn.Linear(hist_in + spec.lane_hidden + 1, spec.hidden),
            nn.ReLU(),
            nn.Linear(spec.hidden, spec.hidden),
            nn.ReLU(),
        )
        self.traj_head = nn.Linear(spec.hidden, spec.n_modes * spec.horizon_steps * 2)
        self.logit_head = nn.Linear(spec.hidden, spec.n_modes)
        with torch.no_grad():  # small residuals at first, but distinct per mode (breaks WTA ties)
            self.traj_head.weight.mul_(0.05)
            self.traj_head.bias.mul_(0.05)
        t = torch.arange(1, spec.horizon_steps + 1, dtype=torch.float32) * spec.dt_s
        self.register_buffer("t_s", t, persistent=False)

    def forward(
        self, hist: torch.Tensor, lanes: torch.Tensor, lane_valid: torch.Tensor, map_flag: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        n = hist.shape[0]
        h = hist.clone()
        h[..., 0:2] = h[..., 0:2] / self.POS_SCALE_M
        h[..., 4] = h[..., 4] / self.SPEED_SCALE_MPS
        lane_in = torch.cat(
            [lanes.reshape(n, N_LANES, LANE_POINTS * 2) / self.POS_SCALE_M, lane_valid[..., None]], dim=-1
        )
        lane_code = self.lane_enc(lane_in) * lane_valid[..., None]
        lane_pool = lane_code.max(dim=1).values
        z = self.trunk(torch.cat([h.reshape(n, -1), lane_pool, map_flag[:, None]], dim=-1))
        k, t = self.spec.n_modes, self.spec.horizon_steps
        resid = self.traj_head(z).reshape(n, k, t, 2) * self.POS_SCALE_M
        v0 = hist[:, -1, 4]
        cv = torch.stack([v0[:, None] * self.t_s[None, :], torch.zeros(n, t, dtype=hist.dtype)], dim=-1)
        return cv[:, None] + resid, self.logit_head(z)
