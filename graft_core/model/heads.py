"""Two action heads behind one interface: a one-step consistency head and a K-step flow-matching head.

Both wrap the same ActionExpert and differ only in how they turn its output into a chunk.
Dimension legend: B batch, H horizon, A action dim.
"""

from __future__ import annotations

import abc
import math
from dataclasses import dataclass

import torch
from torch import Tensor, nn

from graft_core import losses
from graft_core.config import ExpertConfig
from graft_core.model.action_expert import ActionExpert
from graft_core.types import PrefixOutput


@dataclass
class HeadSample:
    actions: Tensor  # (B, H, A) in [-1, 1]
    raw: Tensor  # (B, H, A) before clamping (behaviour cloning regresses this, so no gradient is lost)
    action_attention: Tensor | None  # (B, H, T) final-layer action-token attention, when asked


def _noise(shape: tuple[int, ...], like: Tensor, generator: torch.Generator | None) -> Tensor:
    return torch.randn(shape, generator=generator, device=like.device, dtype=like.dtype)


class ActionHead(nn.Module, abc.ABC):
    """sample() draws a chunk; generative_loss() is the head's own training objective."""

    def __init__(self, cfg: ExpertConfig, expert: ActionExpert) -> None:
        super().__init__()
        self.cfg, self.expert = cfg, expert

    @property
    @abc.abstractmethod
    def num_steps(self) -> int:
        """Expert forward passes per sampled chunk."""

    @abc.abstractmethod
    def sample(
        self,
        prefix: PrefixOutput,
        state: Tensor,
        anchor_tokens: Tensor | None,
        generator: torch.Generator | None = None,
        return_attention: bool = False,
    ) -> HeadSample: ...

    @abc.abstractmethod
    def generative_loss(
        self,
        prefix: PrefixOutput,
        state: Tensor,
        anchor_tokens: Tensor | None,
        actions: Tensor,
        generator: torch.Generator | None = None,
    ) -> tuple[Tensor, dict[str, float]]: ...

    def chunk_shape(self, batch: int) -> tuple[int, int, int]:
        return batch, self.cfg.horizon, self.cfg.action_dim


class ConsistencyHead(ActionHead):
    """Consistency policy: one expert pass from sigma_max gives a chunk.

    Parameterisation (Karras/EDM, as Consistency Policy and ConRFT use):
        f(x, sigma) = c_skip(sigma) x + c_out(sigma) F(c_in(sigma) x, c_noise(sigma)),
        c_skip = sd^2 / ((sigma - sigma_min)^2 + sd^2), c_out = sd (sigma - sigma_min) / sqrt(sd^2 + sigma^2),
        c_in = 1 / sqrt(sigma^2 + sd^2), c_noise = ln(sigma) / 4,
    so f(x, sigma_min) = x exactly. Sampling: x = sigma_max w, w ~ N(0, I); a = clamp(f(x, sigma_max)).
    Stochastic exploration comes from w, with no iterative sampling.

    Training (improved consistency training, Song & Dhariwal 2023): Karras schedule of N noise levels
    sigma_i = (sigma_min^(1/rho) + i/(N-1) (sigma_max^(1/rho) - sigma_min^(1/rho)))^rho, rho = 7;
    an adjacent pair (sigma_i, sigma_{i+1}) drawn from the lognormal proposal (P_mean, P_std); with
    z ~ N(0, I), loss = (1 / (sigma_{i+1} - sigma_i)) * pseudo_huber(f(a + sigma_{i+1} z, sigma_{i+1}),
    stopgrad f(a + sigma_i z, sigma_i)). The actor objective then regresses and maximises the one-step
    sample f(sigma_max w, sigma_max).
    """

    def __init__(self, cfg: ExpertConfig, expert: ActionExpert) -> None:
        super().__init__(cfg, expert)
        sigmas = losses.karras_sigmas(cfg.cm_steps, cfg.sigma_min, cfg.sigma_max, cfg.rho)
        self.register_buffer("sigmas", sigmas, persistent=False)
        self.register_buffer(
            "pair_probs", losses.ict_noise_index_probs(sigmas, cfg.cm_p_mean, cfg.cm_p_std), persistent=False
        )
        self.huber_c = 0.00054 * math.sqrt(cfg.horizon * cfg.action_dim)

    @property
    def num_steps(self) -> int:
        return 1

    def denoise(
        self,
        prefix: PrefixOutput,
        state: Tensor,
        anchor_tokens: Tensor | None,
        x: Tensor,
        sigma: Tensor,
        return_attention: bool = False,
    ) -> tuple[Tensor, Tensor | None]:
        """x (B, H, A) noisy chunk at noise level sigma (B,) -> estimate of the clean chunk."""
        sd, smin = self.cfg.sigma_data, self.cfg.sigma_min
        s = sigma[:, None, None]  # (B, 1, 1)
        c_skip = sd**2 / ((s - smin) ** 2 + sd**2)
        c_out = sd * (s - smin) / torch.sqrt(sd**2 + s**2)
        c_in = 1.0 / torch.sqrt(s**2 + sd**2)
        out, attn = self.expert(prefix, state, anchor_tokens, c_in * x, 0.25 * torch.log(sigma), return_attention)
        return c_skip * x + c_out * out, attn

    def sample(self, prefix, state, anchor_tokens, generator=None, return_attention=False) -> HeadSample:
        b = state.shape[0]
        sigma = torch.full((b,), self.cfg.sigma_max, device=state.device)
        x = self.cfg.sigma_max * _noise(self.chunk_shape(b), state, generator)  # (B, H, A)
        raw, attn = self.denoise(prefix, state, anchor_tokens, x, sigma, return_attention)
        return HeadSample(actions=raw.clamp(-1.0, 1.0), raw=raw, action_attention=attn)

    def generative_loss(self, prefix, state, anchor_tokens, actions, generator=None):
        b = actions.shape[0]
        pair = torch.multinomial(self.pair_probs, b, replacement=True, generator=generator)  # (B,)
        sigma_cur, sigma_next = self.sigmas[pair], self.sigmas[pair + 1]
        z = _noise(actions.shape, actions, generator)
        student, _ = self.denoise(prefix, state, anchor_tokens, actions + sigma_next[:, None, None] * z, sigma_next)
        with torch.no_grad():
            target, _ = self.denoise(prefix, state, anchor_tokens, actions + sigma_cur[:, None, None] * z, sigma_cur)
        return losses.consistency_training_loss(student, target, sigma_next, sigma_cur, self.huber_c)


class FlowMatchingHead(ActionHead):
    """Flow matching (pi0 convention): x_tau = tau noise + (1 - tau) a, velocity target noise - a.

    Sampling integrates from tau = 1 (noise) to tau = 0 with K Euler steps.
    """

    @property
    def num_steps(self) -> int:
        return self.cfg.flow_steps

    def sample(self, prefix, state, anchor_tokens, generator=None, return_attention=False) -> HeadSample:
        b = state.shape[0]
        x = _noise(self.chunk_shape(b), state, generator)  # (B, H, A)
        dt = 1.0 / self.cfg.flow_steps
        attn = None
        for step in range(self.cfg.flow_steps):
            tau = torch.full((b,), 1.0 - step * dt, device=state.device)
            last = step == self.cfg.flow_steps - 1
            velocity, attn = self.expert(prefix, state, anchor_tokens, x, tau, return_attention and last)
            x = x - dt * velocity
        return HeadSample(actions=x.clamp(-1.0, 1.0), raw=x, action_attention=attn)

    def generative_loss(self, prefix, state, anchor_tokens, actions, generator=None):
        b = actions.shape[0]
        tau = torch.rand(b, generator=generator, device=actions.device)  # (B,)
        noise = _noise(actions.shape, actions, generator)
        x_tau = tau[:, None, None] * noise + (1 - tau[:, None, None]) * actions
        velocity, _ = self.expert(prefix, state, anchor_tokens, x_tau, tau)
        return losses.flow_matching_loss(velocity, noise - actions)


def make_head(cfg: ExpertConfig, expert: ActionExpert) -> ActionHead:
    if cfg.head == "consistency":
        return ConsistencyHead(cfg, expert)
    if cfg.head == "flow":
        return FlowMatchingHead(cfg, expert)
    raise ValueError(f"unknown action head {cfg.head!r}; expected 'consistency' or 'flow'")
