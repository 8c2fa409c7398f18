"""Twin critics Q(s, a) over the whole action chunk, with Polyak-averaged targets.

Dimension legend: B batch, C critics, d prefix width, H horizon, A action dim.
"""

from __future__ import annotations

import copy

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from graft_core.config import CriticConfig, RunConfig
from graft_core.model.weights import check_state_fits
from graft_core.types import PrefixOutput


class TwinCritic(nn.Module):
    """C independent MLPs on [observation features, state, flattened chunk]; the frozen prefix gives the
    observation, either its pooled context c (B, d) or, with `token_width` set, every view's final-layer
    patch tokens (B, V, P, d), which each critic projects token by token to `token_width` channels and
    flattens in patch order, so where things are in each view survives (mean pooling averages it away).
    """

    def __init__(
        self,
        cfg: CriticConfig,
        context_dim: int,
        state_dim: int,
        horizon: int,
        action_dim: int,
        num_tokens: int | None = None,
        token_width: int | None = None,
    ) -> None:
        super().__init__()
        if (num_tokens is None) != (token_width is None):
            raise ValueError("a token-reading critic needs both num_tokens (V * P) and token_width")
        self.reads_tokens = token_width is not None
        obs_dim = context_dim if token_width is None else num_tokens * token_width
        in_dim = obs_dim + state_dim + horizon * action_dim
        self.readers = nn.ModuleList(
            nn.Linear(context_dim, token_width) if token_width is not None else nn.Identity()
            for _ in range(cfg.num_critics)
        )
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

    def forward(self, obs: Tensor, state: Tensor, actions: Tensor) -> Tensor:
        """obs (B, d) pooled context or (B, V, P, d) view tokens, state (B, 8), actions (B, H, A) -> Q (C, B)."""
        chunk = actions.flatten(1)  # (B, H*A)
        features = self._features(obs)
        q = [
            net(torch.cat([feats, state, chunk], dim=-1)).squeeze(-1)
            for feats, net in zip(features, self.nets, strict=True)
        ]
        return torch.stack(q)  # (C, B)

    def _features(self, obs: Tensor) -> list[Tensor]:
        """Each critic's observation features: the context (B, d) itself, or its reader's projection of every
        token flattened (B, V*P*token_width). The C readers run as one matrix product (one pass over the
        tokens instead of C), which equals each reader applied on its own."""
        if not self.reads_tokens:
            return [obs] * len(self.nets)
        weight = torch.cat([reader.weight for reader in self.readers])  # (C * tw, d)
        bias = torch.cat([reader.bias for reader in self.readers])
        projected = F.linear(obs, weight, bias)  # (B, V, P, C * tw)
        per_critic = projected.unflatten(-1, (len(self.readers), -1))  # (B, V, P, C, tw)
        return [per_critic[..., c, :].flatten(1) for c in range(len(self.readers))]


def make_target(critic: TwinCritic) -> TwinCritic:
    target = copy.deepcopy(critic)
    target.requires_grad_(False)
    return target


@torch.no_grad()
def polyak_update(target: nn.Module, online: nn.Module, tau: float) -> None:
    """target <- (1 - tau) target + tau online."""
    for t, o in zip(target.parameters(), online.parameters(), strict=True):
        t.lerp_(o, tau)


def make_critics(cfg: RunConfig, context_dim: int, views: tuple[str, ...], patches_per_view: int) -> TwinCritic:
    """The run's critics, reading the pooled context (d = `context_dim`) or, with `learner.critic_input`
    "view_tokens", every view's patch tokens."""
    expert, tokens = cfg.model.expert, cfg.learner.critic_input == "view_tokens"
    return TwinCritic(
        cfg.model.critic,
        context_dim,
        expert.state_dim,
        expert.horizon,
        expert.action_dim,
        num_tokens=len(views) * patches_per_view if tokens else None,
        token_width=cfg.learner.critic_token_width if tokens else None,
    )


def critic_obs(prefix: PrefixOutput, critic_input: str, views: tuple[str, ...]) -> Tensor:
    """What the critics read of a prefix output: the pooled context (B, d), or with `critic_input`
    "view_tokens" every view's patch tokens stacked (B, V, P, d)."""
    if critic_input == "view_tokens":
        return torch.stack([prefix.view_tokens[v] for v in views], dim=1)
    return prefix.context


class ChunkValue:
    """The learner's critics on the actor's side: their mean value of the chunks the actor samples, loaded
    from the learner's published snapshots (`load`); None until the first one arrives."""

    def __init__(self, critic: TwinCritic, critic_input: str, views: tuple[str, ...], state_norm: nn.Module) -> None:
        self.critic, self.critic_input, self.views, self.state_norm = critic.eval(), critic_input, views, state_norm
        self.loaded = False
        self.ready = False  # the learner trusts these weights to rank chunks (WeightSnapshot.critics_ready)

    def load(self, state: dict[str, Tensor], ready: bool = False) -> None:
        """The critics' weights; a state of other names or shapes raises, leaving the critics as they were."""
        check_state_fits(self.critic.state_dict(), state, "critic weights")
        self.critic.load_state_dict(state)
        self.loaded, self.ready = True, ready

    @torch.no_grad()
    def __call__(self, prefix: PrefixOutput, state: Tensor, actions: Tensor) -> Tensor | None:
        """The critics' mean value (B,) of chunks `actions` (B, H, A) at `prefix` and raw states (B, 8)."""
        if not self.loaded:
            return None
        obs = critic_obs(prefix, self.critic_input, self.views)
        return self.critic(obs, self.state_norm(state), actions).mean(0)
