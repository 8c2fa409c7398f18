"""View-specialised visual anchors: eq. (anchor attention), eq. (reweighting) and the adapter.

Dimension legend: B batch, V views, N anchors per view, P patches per view, d prefix width, d_e expert width.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from graft_core.config import AnchorConfig


@dataclass
class AnchorOutput:
    tokens: Tensor  # (B, V * N, d_e) suffix tokens after reweighting and the adapter
    attention: dict[str, Tensor]  # view -> (B, N, P) raw attention A^v (rows sum to 1)
    weights: dict[str, Tensor]  # view -> (B, N) context weights g^v


def centered_tanh(x: Tensor, scale: float) -> Tensor:
    """tanh(scale * (x - mean)) / scale over the feature dim.

    Our reading of the paper's "centered-tanh adapter with scale beta_g": features are centred
    per token, pass unchanged near zero (slope 1) and saturate at +-1/scale, so anchors cannot
    swamp the pretrained suffix with outlier activations.
    """
    centred = x - x.mean(-1, keepdim=True)
    return torch.tanh(scale * centred) / scale


class ViewAnchors(nn.Module):
    """N_v templates per view; context and cross-attention projections shared across views."""

    def __init__(self, cfg: AnchorConfig, views: tuple[str, ...], prefix_width: int, expert_width: int) -> None:
        super().__init__()
        self.cfg, self.views = cfg, views
        d, n = prefix_width, cfg.num_anchors
        self.templates = nn.Parameter(torch.randn(len(views), n, d) * 0.02)  # e_i^v: (V, N, d)
        self.context_proj = nn.Linear(d, d, bias=False)  # W_c
        self.context_scale = nn.Parameter(torch.ones(1))  # the scale of NormScale
        self.q = nn.Linear(d, d, bias=False)  # W_q
        self.k = nn.Linear(d, d, bias=False)  # W_k
        self.v = nn.Linear(d, d, bias=False)  # W_v
        self.o = nn.Linear(d, d, bias=False)  # W_o
        self.view_bias = nn.Parameter(torch.zeros(len(views), d))  # b_view^v
        self.reweight = nn.Sequential(
            nn.Linear(2 * d, cfg.hidden), nn.SiLU(), nn.Linear(cfg.hidden, 1)
        )  # W_2 swish(W_1 .)
        self.to_suffix = nn.Linear(d, expert_width)
        self.token_embed = nn.Parameter(torch.zeros(len(views), n, expert_width))  # which view/slot a token is

    def forward(self, view_tokens: dict[str, Tensor], context: Tensor) -> AnchorOutput:
        cfg = self.cfg
        # NormScale(W_c c): unit-RMS projection of the context with a learned scale.
        ctx = self.context_proj(context)  # (B, d)
        ctx = self.context_scale * ctx * torch.rsqrt(ctx.pow(2).mean(-1, keepdim=True) + 1e-6)
        tokens, attention, weights = [], {}, {}
        for vi, view in enumerate(self.views):
            x = view_tokens[view]  # (B, P, d)
            e = self.templates[vi][None] + ctx[:, None, :]  # (B, N, d) e~_i^v
            q = F.normalize(self.q(e), dim=-1)  # (B, N, d)
            k = F.normalize(self.k(x), dim=-1)  # (B, P, d)
            attn = torch.softmax(q @ k.transpose(1, 2) / cfg.tau_a, dim=-1)  # (B, N, P) A^v
            # attn (x W_v^T) computed as (attn x) W_v^T: the same product, on N anchors instead of P patches.
            z = self.o(self.v(attn @ x)) + self.view_bias[vi]  # (B, N, d) z_i^v
            ctx_rep = context[:, None, :].expand_as(z)  # (B, N, d)
            logits = self.reweight(torch.cat([z, ctx_rep], dim=-1)).squeeze(-1)  # (B, N)
            g = torch.softmax(logits / cfg.temperature_g, dim=-1)  # (B, N) g_i^v
            z_bar = ((1 - cfg.alpha_g) + cfg.alpha_g * cfg.num_anchors * g)[..., None] * z  # (B, N, d)
            adapted = centered_tanh(z_bar, cfg.beta_g)
            tokens.append(self.to_suffix(adapted) + self.token_embed[vi])  # (B, N, d_e)
            attention[view], weights[view] = attn, g
        return AnchorOutput(tokens=torch.cat(tokens, dim=1), attention=attention, weights=weights)
