"""The inverse dynamics model ``a_t = f(s_t, s_{t+1})`` of the planner (``sec:rl``, ``app:expr_details``)."""

from __future__ import annotations

import torch
from torch import Tensor, nn

__all__ = ["InverseDynamics"]


class InverseDynamics(nn.Module):
    """MLP ``[s, s'] -> a`` with 2 hidden layers (1024 units, ReLU, dropout 0.1 in the paper).

    States are the planner's normalized states; actions are the environment's raw actions.
    """

    def __init__(self, obs_dim: int, act_dim: int, hidden: int = 1024, dropout: float = 0.1) -> None:
        super().__init__()
        self.obs_dim, self.act_dim = obs_dim, act_dim
        self.mlp = nn.Sequential(
            nn.Linear(2 * obs_dim, hidden), nn.ReLU(), nn.Dropout(dropout),
            nn.Linear(hidden, hidden), nn.ReLU(), nn.Dropout(dropout),
            nn.Linear(hidden, act_dim),
        )

    def forward(self, s: Tensor, s_next: Tensor) -> Tensor:
        if s.shape[-1] != self.obs_dim or s_next.shape[-1] != self.obs_dim:
            raise ValueError(f"InverseDynamics expects states with {self.obs_dim} features, "
                             f"got {s.shape[-1]} and {s_next.shape[-1]}")
        return self.mlp(torch.cat([s, s_next], dim=-1))


