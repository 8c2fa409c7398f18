"""Per-dimension standardisation of the proprioceptive state, with statistics fitted to demonstrations.

The state contract is in metres and a unit quaternion (TCP position, orientation, gripper opening): a
few centimetres of variation around an offset of tenths of a metre. Fed raw into a linear layer,
that variation is a tiny fraction of the token's scale and the policy barely sees where the gripper
is or how far it has closed, which decides the phase of every task. Pretraining fits the mean and
standard deviation on its demonstration frames (a standard deviation floor keeps dimensions that
hardly vary, such as the fixed orientation, from being blown up); they are buffers, so they travel
in every checkpoint and stay fixed during adaptation.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

MIN_STD = 0.01  # floor of the fitted standard deviation, in the state's units


class StateNormalizer(nn.Module):
    def __init__(self, state_dim: int) -> None:
        super().__init__()
        self.register_buffer("mean", torch.zeros(state_dim))  # identity until fitted
        self.register_buffer("std", torch.ones(state_dim))

    @torch.no_grad()
    def fit(self, states: Tensor, min_std: float = MIN_STD) -> None:
        """states (N, state_dim) float -> mean and floored standard deviation per dimension."""
        self.mean.copy_(states.mean(0))
        self.std.copy_(states.std(0, unbiased=False).clamp_min(min_std))

    def forward(self, state: Tensor) -> Tensor:
        """state (B, state_dim) -> the standardised state (B, state_dim)."""
        return (state - self.mean) / self.std
