"""The action expert: suffix tokens [state, anchors, time, noisy chunk] attending to the prefix K/V.

The state and time embeddings are also added to every action token (pi0 fuses time into its action
tokens): as separate tokens alone, they are two keys among ~170 that attention must first learn to
find, and behaviour cloning fitted more slowly (`graft bench fit`).

As in pi0, expert layer l attends to the keys and values of prefix layer l concatenated with its own,
so the prefix runs once per observation and its K/V can be cached. Attention inside the suffix is full.

Dimension legend: B batch, S suffix tokens, T prefix tokens, H horizon, A action dim, d_e expert width,
nh query heads, H_kv key/value heads, hd head dim.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from graft_core.config import ExpertConfig
from graft_core.model.layers import (
    MLP,
    GatedMLP,
    RMSNorm,
    attention,
    attention_probs,
    merge_heads,
    rotary,
    sinusoidal_embedding,
    split_heads,
)
from graft_core.model.prefix import PrefixEncoder
from graft_core.model.state_norm import StateNormalizer
from graft_core.types import PrefixOutput


class ExpertLayer(nn.Module):
    def __init__(self, cfg: ExpertConfig, num_kv_heads: int, head_dim: int) -> None:
        super().__init__()
        if cfg.num_heads % num_kv_heads:
            raise ValueError(f"expert heads ({cfg.num_heads}) must be a multiple of prefix kv heads ({num_kv_heads})")
        self.num_heads, self.num_kv_heads = cfg.num_heads, num_kv_heads
        gemma = cfg.layer_style == "gemma"
        self.norm_attn = RMSNorm(cfg.width, gemma=gemma)
        self.q = nn.Linear(cfg.width, cfg.num_heads * head_dim, bias=False)
        self.kv = nn.Linear(cfg.width, 2 * num_kv_heads * head_dim, bias=False)
        self.out = nn.Linear(cfg.num_heads * head_dim, cfg.width, bias=False)
        self.norm_mlp = RMSNorm(cfg.width, gemma=gemma)
        self.mlp = GatedMLP(cfg.width, cfg.mlp_width) if gemma else MLP(cfg.width, cfg.mlp_width)

    def forward(
        self,
        x: Tensor,
        prefix_k: Tensor,
        prefix_v: Tensor,
        key_mask: Tensor,
        want_probs: bool = False,
        positions: Tensor | None = None,
    ) -> tuple[Tensor, Tensor | None]:
        """`positions` (B, S): the suffix tokens' rotary positions (Gemma-style layers), None for none."""
        h = self.norm_attn(x)
        q = split_heads(self.q(h), self.num_heads)  # (B, nh, S, hd)
        ks, vs = (split_heads(t, self.num_kv_heads) for t in self.kv(h).chunk(2, dim=-1))  # (B, H_kv, S, hd)
        if positions is not None:  # the prefix's keys carry Gemma's rotation of their own positions
            q, ks = rotary(q, positions), rotary(ks, positions)
        k = torch.cat([prefix_k, ks], dim=2)  # (B, H_kv, T + S, hd)
        v = torch.cat([prefix_v, vs], dim=2)
        x = x + self.out(merge_heads(attention(q, k, v, key_mask)))
        x = x + self.mlp(self.norm_mlp(x))
        probs = attention_probs(q, k, key_mask) if want_probs else None  # (B, nh, S, T + S)
        return x, probs


class SpatialKeypoints(nn.Module):
    """Spatial softmax (Levine et al., 2016) over each view's patch tokens: K expected (row, column)
    positions per view in [-1, 1], projected to the expert width. Where an object sits is then a
    weighted mean the gradient reaches directly, not an attention pattern to be found first."""

    def __init__(self, views: tuple[str, ...], token_width: int, patches_per_view: int, keypoints: int, width: int):
        super().__init__()
        side = round(patches_per_view**0.5)
        if side * side != patches_per_view:
            raise ValueError(f"keypoints need a square patch grid, got {patches_per_view} patches per view")
        self.views = views
        self.logits = nn.ModuleList(nn.Linear(token_width, keypoints) for _ in views)
        axis = torch.linspace(-1.0, 1.0, side)
        grid = torch.stack(torch.meshgrid(axis, axis, indexing="ij"), dim=-1).reshape(-1, 2)  # (P, 2) row, column
        self.register_buffer("grid", grid, persistent=False)
        self.out = nn.Linear(len(views) * keypoints * 2, width)

    def positions(self, view_tokens: dict[str, Tensor]) -> Tensor:
        """view_tokens: view -> (B, P, d) -> expected keypoint positions (B, V * K * 2)."""
        positions = []
        for view, logits in zip(self.views, self.logits, strict=True):
            weights = logits(view_tokens[view]).softmax(dim=1)  # (B, P, K): a distribution over patches
            positions.append(torch.einsum("bpk,pc->bkc", weights, self.grid).flatten(1))  # (B, K * 2)
        return torch.cat(positions, dim=1)

    def forward(self, view_tokens: dict[str, Tensor]) -> Tensor:
        """view_tokens: view -> (B, P, d) -> (B, d_e)."""
        return self.out(self.positions(view_tokens))


class ActionExpert(nn.Module):
    """Maps (prefix, state, anchor tokens, noisy chunk, time) to a chunk-shaped output (B, H, A)."""

    def __init__(self, cfg: ExpertConfig, prefix: PrefixEncoder, with_lookahead: bool = False) -> None:
        """`with_lookahead`: also build the MLP of pretraining's lookahead objective (a prior's experts with
        keypoints have it; a method's policy does not: it is not used to act)."""
        super().__init__()
        self.cfg = cfg
        self.state_norm = StateNormalizer(cfg.state_dim)  # fitted by pretraining
        self.state_in = nn.Linear(cfg.state_dim, cfg.width)
        self.context_in = nn.Linear(prefix.width, cfg.width) if cfg.fuse_context else None
        self.keypoints, self.lookahead_out = None, None
        if cfg.keypoints:
            patches = {prefix.patches_per_view(v) for v in prefix.views}
            if len(patches) != 1:
                raise ValueError(f"keypoints need the same patch grid in every view, got {sorted(patches)} patches")
            self.keypoints = SpatialKeypoints(prefix.views, prefix.width, patches.pop(), cfg.keypoints, cfg.width)
            if with_lookahead:  # reads the keypoints and the state: (B, S_l * 2)
                inputs = len(prefix.views) * cfg.keypoints * 2 + cfg.state_dim
                self.lookahead_out = MLP(inputs, cfg.width, out_dim=len(cfg.lookahead_steps) * 2)
        self.action_in = nn.Linear(cfg.action_dim, cfg.width)
        self.time_in = nn.Sequential(nn.Linear(cfg.width, cfg.width), nn.SiLU(), nn.Linear(cfg.width, cfg.width))
        self.action_pos = nn.Parameter(torch.randn(cfg.horizon, cfg.width) * 0.02)
        self.layers = nn.ModuleList(
            ExpertLayer(cfg, prefix.num_kv_heads, prefix.head_dim) for _ in range(prefix.num_layers)
        )
        self.final_norm = RMSNorm(cfg.width, gemma=cfg.layer_style == "gemma")
        self.action_out = nn.Linear(cfg.width, cfg.action_dim)

    def expert_state(self, state: Tensor) -> Tensor:
        """(B, 8) raw state -> what the expert reads: standardised, the TCP's planar position zeroed if hidden."""
        state = self.state_norm(state)  # TCP xyz, TCP quaternion wxyz, gripper opening
        if self.cfg.hide_tcp_xy:  # the planar TCP position then has to come from the images
            state = torch.cat([torch.zeros_like(state[:, :2]), state[:, 2:]], dim=1)
        return state

    def lookahead(self, prefix: PrefixOutput, state: Tensor) -> Tensor:
        """The TCP's planar displacement `cfg.lookahead_steps` ahead, in units of the targets' standard
        deviation: (B, S_l, 2).

        Read from the keypoints and the state only, so this objective trains the keypoints to find what
        the gripper is heading for (the layout), on every window, not only where the actions show it.
        """
        if self.keypoints is None:
            raise ValueError("the lookahead objective needs keypoints (ExpertConfig.keypoints > 0)")
        if self.lookahead_out is None:
            raise ValueError("this expert has no lookahead MLP (only a prior's experts build one)")
        inputs = torch.cat([self.keypoints.positions(prefix.view_tokens), self.expert_state(state)], dim=1)
        return self.lookahead_out(inputs).unflatten(1, (len(self.cfg.lookahead_steps), 2))

    def forward(
        self,
        prefix: PrefixOutput,
        state: Tensor,
        anchor_tokens: Tensor | None,
        noisy_actions: Tensor,
        time: Tensor,
        return_attention: bool = False,
    ) -> tuple[Tensor, Tensor | None]:
        """state (B, 8), anchor_tokens (B, V*N, d_e) or None, noisy_actions (B, H, A), time (B,).

        Returns the output (B, H, A) and, if asked, the final layer's head-averaged attention
        of the action tokens over the prefix tokens (B, H, T).
        """
        b = state.shape[0]
        cfg = self.cfg
        time_token = self.time_in(sinusoidal_embedding(time, cfg.width))[:, None]  # (B, 1, d_e)
        state = self.expert_state(state)  # (B, 8)
        state_token = self.state_in(state)[:, None]  # (B, 1, d_e)
        if self.context_in is not None:
            state_token = state_token + self.context_in(prefix.context)[:, None]  # context (B, d)
        if self.keypoints is not None:
            state_token = state_token + self.keypoints(prefix.view_tokens)[:, None]
        parts = [state_token]
        if anchor_tokens is not None:
            parts.append(anchor_tokens)
        action_tokens = self.action_in(noisy_actions) + self.action_pos  # (B, H, d_e)
        if cfg.fuse_conditioning:
            action_tokens = action_tokens + state_token + time_token
        parts += [time_token, action_tokens]
        x = torch.cat(parts, dim=1)  # (B, S, d_e)
        suffix_mask = torch.ones(b, x.shape[1], dtype=torch.bool, device=x.device)
        key_mask = torch.cat([prefix.pad_mask, suffix_mask], dim=1)  # (B, T + S)
        positions = None
        if cfg.layer_style == "gemma":  # as pi0: the suffix's positions continue after the prefix's valid tokens
            positions = prefix.pad_mask.sum(1, keepdim=True) + torch.arange(x.shape[1], device=x.device)  # (B, S)
        probs = None
        last = len(self.layers) - 1
        for i, layer in enumerate(self.layers):
            want = return_attention and i == last
            x, probs = layer(x, prefix.keys[i], prefix.values[i], key_mask, want_probs=want, positions=positions)
        out = self.action_out(self.final_norm(x[:, -cfg.horizon :]))  # (B, H, A)
        if probs is None:
            return out, None
        num_prefix = prefix.pad_mask.shape[1]
        action_to_prefix = probs[:, :, -cfg.horizon :, :num_prefix].mean(1)  # (B, H, T)
        return out, action_to_prefix
