"""Offline behaviour cloning of a policy's trainable pathway on demonstrations, the prefix frozen.

The supervised baseline beside online adaptation: the learner's own L_BC (eq. actor_objective, the
squared L2 error of the one-step chunk, summed over the chunk and averaged over the batch) on the same
adaptation demonstrations, with no critic, no online data and no human. What it reaches says how far
the demonstrations alone move the prior, so an online run can be read against it.

The prefix is frozen, as during adaptation, so its outputs are computed once per window and kept in
memory (about 0.4 MB per window in float32: the ten demonstrations of a task are a few hundred windows).
Dimension legend: W windows, B batch, H horizon, A action dim.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import torch

from graft_core import losses
from graft_core.demos import demo_dataset
from graft_core.model.policy import GraftPolicy
from graft_core.types import EpisodeRecord, PrefixOutput

PREFIX_BATCH = 64  # windows per prefix pass while the outputs are precomputed


@dataclass(frozen=True)
class DemoFinetuneConfig:
    lr: float = 3e-5  # the second prior's final pretraining learning rate (3e-4 x its 10 % cosine floor)
    batch_size: int = 64  # the learner's batch
    lambda_bc: float = 0.5  # eq. (actor_objective); with Adam only the gradient's direction matters
    grad_clip: float = 1.0
    expert_labels: bool = False  # clone the expert's noiseless labels (DART) instead of the executed chunks
    seed: int = 0


class DemoFinetuner:
    """Adam on `policy.trainable_parameters()` against the demonstrated chunks of `records`."""

    def __init__(self, policy: GraftPolicy, records: Sequence[EpisodeRecord], cfg: DemoFinetuneConfig) -> None:
        self.policy, self.cfg = policy, cfg
        expert = policy.cfg.expert
        self.data = demo_dataset(records, policy.cfg.prefix, expert.horizon, expert_labels=cfg.expert_labels)
        self.prefix = self._encode_all()
        self.optimizer = torch.optim.Adam(policy.trainable_parameters(), lr=cfg.lr)
        self.generator = torch.Generator().manual_seed(cfg.seed)  # batches and head noise
        self.steps = 0

    @property
    def num_windows(self) -> int:
        return self.data.num_windows

    def _encode_all(self) -> dict[str, torch.Tensor]:
        """The frozen prefix's outputs of every window's start frame, as {name: (W, ...)} tensors."""
        parts: list[dict[str, torch.Tensor]] = []
        for first in range(0, self.num_windows, PREFIX_BATCH):
            obs, _ = self.data.batch(torch.arange(first, min(first + PREFIX_BATCH, self.num_windows)))
            parts.append(self.policy.encode(obs).to_tensors())
        return {name: torch.cat([p[name] for p in parts]) for name in parts[0]}

    def train(self, steps: int) -> list[float]:
        """`steps` more optimizer steps; returns the L_BC of each."""
        if steps < 0:
            raise ValueError(f"steps must be >= 0, got {steps}")
        self.policy.train()
        history: list[float] = []
        for _ in range(steps):
            rows = torch.randint(0, self.num_windows, (self.cfg.batch_size,), generator=self.generator)  # (B,)
            prefix = PrefixOutput.from_tensors({name: t[rows] for name, t in self.prefix.items()})
            out = self.policy.act(prefix, self.data.states[rows], generator=self.generator)
            no_q = torch.zeros(len(rows))  # (B,): L_Q is off (lambda_q = 0)
            loss, info = losses.actor_loss(out.raw_actions, self.data.chunks[rows], no_q, self.cfg.lambda_bc, 0.0)
            self.optimizer.zero_grad(set_to_none=True)
            loss.backward()
            torch.nn.utils.clip_grad_norm_(self.policy.trainable_parameters(), self.cfg.grad_clip)
            self.optimizer.step()
            self.steps += 1
            history.append(info["actor/bc"])
        self.policy.eval()
        return history
