"""Pretraining's layout objective: each expert's keypoints must say where the task's objects were placed.

The lookahead objective teaches the keypoints the layout only through where the gripper heads next, and
the shipped prior follows it only in part (docs/research/priors.md). This objective asks for the layout
itself on every frame: a small MLP per expert reads that expert's soft-argmax keypoint positions and its
state and predicts the planar offset the episode's seed gave each randomised object group (the dish, the
rack and the rotor, the reservoir and the plate, the tip rack), in units of the offsets' spread. It is a
pretraining-only probe: it is not part of the prior, so a prior made with it loads and acts as any other,
and its weights live in the run's resumable training state.
Dimension legend: B batch, G object groups, V views, K keypoints per view.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from graft_core.model.action_expert import ActionExpert
from graft_core.model.layers import MLP
from graft_core.types import PrefixOutput


class LayoutProbe(nn.Module):
    """One MLP per expert: (keypoints (B, V * K * 2), expert state (B, 8)) -> layout (B, G, 2)."""

    def __init__(self, experts: dict[str, ActionExpert], groups: int) -> None:
        super().__init__()
        if groups < 1:
            raise ValueError("the layout objective needs at least one randomised object group")
        self.groups = groups
        heads = {}
        for name, expert in experts.items():
            if expert.keypoints is None:
                raise ValueError("the layout objective needs keypoints (ExpertConfig.keypoints > 0)")
            inputs = expert.keypoints.out.in_features + expert.cfg.state_dim
            heads[name] = MLP(inputs, expert.cfg.width, out_dim=groups * 2)
        self.heads = nn.ModuleDict(heads)

    def loss(
        self, experts: dict[str, ActionExpert], prefix: PrefixOutput, state: Tensor, target: Tensor, mask: Tensor
    ) -> Tensor:
        """Mean over the experts of the masked MSE to the standardised layout: target (B, G, 2), mask (B, G)."""
        weight = mask.float()[..., None].expand_as(target)  # (B, G, 2)
        total = target.new_zeros(())
        for name, head in self.heads.items():
            expert = experts[name]
            inputs = torch.cat([expert.keypoints.positions(prefix.view_tokens), expert.expert_state(state)], dim=1)
            predicted = head(inputs).unflatten(1, (self.groups, 2))  # (B, G, 2)
            total = total + ((predicted - target).pow(2) * weight).sum() / weight.sum().clamp_min(1.0)
        return total / len(self.heads)
