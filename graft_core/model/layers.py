"""Transformer building blocks shared by the prefix and the action expert."""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import Tensor, nn


class RMSNorm(nn.Module):
    """RMS normalisation scaled by `weight`; `gemma`: scaled by (1 + weight) in float32, as Gemma's, whose
    weights then load as they are."""

    def __init__(self, width: int, eps: float = 1e-6, gemma: bool = False) -> None:
        super().__init__()
        self.eps, self.gemma = eps, gemma
        self.weight = nn.Parameter(torch.zeros(width) if gemma else torch.ones(width))

    def forward(self, x: Tensor) -> Tensor:
        if self.gemma:
            y = x.float() * torch.rsqrt(x.float().pow(2).mean(-1, keepdim=True) + self.eps)
            return (y * (1.0 + self.weight.float())).type_as(x)
        return x * torch.rsqrt(x.pow(2).mean(-1, keepdim=True) + self.eps) * self.weight


class MLP(nn.Module):
    def __init__(self, width: int, hidden: int, out_dim: int | None = None) -> None:
        super().__init__()
        self.up = nn.Linear(width, hidden)
        self.down = nn.Linear(hidden, width if out_dim is None else out_dim)

    def forward(self, x: Tensor) -> Tensor:
        return self.down(F.gelu(self.up(x), approximate="tanh"))


class GatedMLP(nn.Module):
    """Gemma's MLP: down(gelu_tanh(gate(x)) * up(x)), no biases."""

    def __init__(self, width: int, hidden: int) -> None:
        super().__init__()
        self.gate = nn.Linear(width, hidden, bias=False)
        self.up = nn.Linear(width, hidden, bias=False)
        self.down = nn.Linear(hidden, width, bias=False)

    def forward(self, x: Tensor) -> Tensor:
        return self.down(F.gelu(self.gate(x), approximate="tanh") * self.up(x))


def rotary(x: Tensor, positions: Tensor, base: float = 10_000.0) -> Tensor:
    """Rotary position embedding of x (B, heads, S, hd) at positions (B, S), in Gemma's (and Llama's)
    half-split convention, so keys rotated here meet keys Gemma rotated for its own positions."""
    half = x.shape[-1] // 2
    inv_freq = 1.0 / base ** (torch.arange(half, device=x.device, dtype=torch.float32) / half)  # (hd/2,)
    angles = positions.float()[:, None, :, None] * inv_freq  # (B, 1, S, hd/2)
    cos, sin = torch.cat([angles, angles], -1).cos(), torch.cat([angles, angles], -1).sin()  # (B, 1, S, hd)
    rotated = torch.cat([-x[..., half:], x[..., :half]], dim=-1)
    return (x.float() * cos + rotated.float() * sin).type_as(x)


def split_heads(x: Tensor, num_heads: int) -> Tensor:
    """(B, T, heads * hd) -> (B, heads, T, hd)."""
    b, t, _ = x.shape
    return x.view(b, t, num_heads, -1).transpose(1, 2)


def merge_heads(x: Tensor) -> Tensor:
    """(B, heads, T, hd) -> (B, T, heads * hd)."""
    b, h, t, hd = x.shape
    return x.transpose(1, 2).reshape(b, t, h * hd)


def attention(q: Tensor, k: Tensor, v: Tensor, key_mask: Tensor | None) -> Tensor:
    """Scaled dot-product attention with fewer key/value heads than query heads allowed.

    q (B, nh, S, hd); k, v (B, H_kv, T, hd); key_mask (B, T) bool of attendable keys.
    """
    mask = None if key_mask is None else key_mask[:, None, None, :]  # (B, 1, 1, T)
    return F.scaled_dot_product_attention(q, k, v, attn_mask=mask, enable_gqa=q.shape[1] != k.shape[1])


def attention_probs(q: Tensor, k: Tensor, key_mask: Tensor | None) -> Tensor:
    """The explicit softmax weights (B, nh, S, T) of `attention`, for diagnostics."""
    if q.shape[1] != k.shape[1]:
        k = k.repeat_interleave(q.shape[1] // k.shape[1], dim=1)  # (B, nh, T, hd)
    logits = q @ k.transpose(-1, -2) / math.sqrt(q.shape[-1])  # (B, nh, S, T)
    if key_mask is not None:
        logits = logits.masked_fill(~key_mask[:, None, None, :], float("-inf"))
    return logits.softmax(-1)


def sinusoidal_embedding(values: Tensor, width: int, min_period: float = 4e-3, max_period: float = 4.0) -> Tensor:
    """(B,) scalars of order one (flow time, or the consistency head's c_noise) -> (B, width) features.

    Periods spread geometrically between min_period and max_period, as pi0 embeds flow time.
    """
    fraction = torch.linspace(0.0, 1.0, width // 2, device=values.device)
    period = min_period * (max_period / min_period) ** fraction  # (width/2,)
    angles = 2 * math.pi * values.float()[:, None] / period[None, :]  # (B, width/2)
    return torch.cat([angles.sin(), angles.cos()], dim=-1)
