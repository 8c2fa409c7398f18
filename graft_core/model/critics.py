"""Twin critics Q(s, a) over the whole action chunk, with Polyak-averaged targets.

Dimension legend: B batch, C critics, d prefix width, H horizon, A action dim.
"""

from __future__ import annotations

import copy

import torch
from torch import Tensor, nn

from graft_core.config import CriticConfig


class TwinCritic(nn.Module):
    """C independent MLPs on [pooled context c, state, flattened chunk]; the frozen prefix gives c."""

    def __init__(self, cfg: CriticConfig, context_dim: int, state_dim: int, horizon: int, action_dim: int) -> None:
        super().__init__()
        in_dim = context_dim + state_dim + horizon * action_dim
        self.nets = nn.ModuleList(
            nn.Sequential(
                nn.Linear(in_dim, cfg.hidden),
                nn.LayerNorm(cfg.hidden),
                nn.SiLU(),
                nn.Linear(cfg.hidden, cfg.hidden),
                nn.LayerNorm(cfg.hidden),
                nn.SiLU(),
                nn.Linear(cfg.hidden, 1),
            )
            for _ in range(cfg.num_critics)
        )

    def forward(self, context: Tensor, state: Tensor, actions: Tensor) -> Tensor:
        """context (B, d), state (B, 8), actions (B, H, A) -> Q values (C, B)."""
        x = torch.cat([context, state, actions.flatten(1)], dim=-1)  # (B, d + 8 + H*A)
        return torch.stack([net(x).squeeze(-1) for net in self.nets])  # (C, B)


def make_target(critic: TwinCritic) -> TwinCritic:
    target = copy.deepcopy(critic)
    target.requires_grad_(False)
    return target


@torch.no_grad()
def polyak_update(target: nn.Module, online: nn.Module, tau: float) -> None:
    """target <- (1 - tau) target + tau online."""
    for t, o in zip(target.parameters(), online.parameters(), strict=True):
        t.lerp_(o, tau)
