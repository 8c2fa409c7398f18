"""The frozen prefix: the interface every backbone implements, and the embedded small pi0-shaped VLM.

Dimension legend: B batch, V views, P patches per view, T prefix tokens, d width,
L layers, H_kv key/value heads, hd head dim.
"""

from __future__ import annotations

import abc

import torch
from torch import Tensor, nn

from graft_core.config import PrefixConfig
from graft_core.model.layers import MLP, RMSNorm, attention, merge_heads, split_heads
from graft_core.types import ObsBatch, PrefixOutput


class PrefixEncoder(nn.Module, abc.ABC):
    """What the trainable pathway needs from a frozen vision-language backbone.

    A real pretrained backbone (for example PaliGemma, whose cache gives per-layer keys and
    values of shape (B, H_kv, T, hd)) plugs in by subclassing this: the learner, anchors and
    action expert only read these properties and the PrefixOutput.
    """

    views: tuple[str, ...]
    width: int  # d of the view tokens and pooled context
    num_layers: int  # L: the expert has one layer per prefix layer
    num_kv_heads: int
    head_dim: int

    @property
    @abc.abstractmethod
    def view_token_slices(self) -> dict[str, slice]:
        """Where each view's patch tokens sit in the prefix sequence of length T."""

    @abc.abstractmethod
    def forward(self, obs: ObsBatch) -> PrefixOutput: ...

    def patches_per_view(self, view: str) -> int:
        token_slice = self.view_token_slices[view]
        return token_slice.stop - token_slice.start


def register_task_instructions(prefix: nn.Module, texts: list[str]) -> None:
    """Give a backbone that has its own tokenizer (a PaliGemma's) the instructions it will see, so they reach
    it as that tokenizer's ids; a prefix without one reads the observation's hashed ids as they are."""
    if getattr(prefix, "tokenizer", None) is not None:
        prefix.register_instructions(sorted(set(texts)))


class PrefixLayer(nn.Module):
    """A pre-norm transformer layer that also returns its keys and values."""

    def __init__(self, cfg: PrefixConfig) -> None:
        super().__init__()
        self.num_heads, self.num_kv_heads, hd = cfg.num_heads, cfg.num_kv_heads, cfg.head_dim
        self.norm_attn = RMSNorm(cfg.width)
        self.q = nn.Linear(cfg.width, cfg.num_heads * hd, bias=False)
        self.kv = nn.Linear(cfg.width, 2 * cfg.num_kv_heads * hd, bias=False)
        self.out = nn.Linear(cfg.num_heads * hd, cfg.width, bias=False)
        self.norm_mlp = RMSNorm(cfg.width)
        self.mlp = MLP(cfg.width, cfg.mlp_width)

    def forward(self, x: Tensor, key_mask: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        h = self.norm_attn(x)
        q = split_heads(self.q(h), self.num_heads)  # (B, nh, T, hd)
        k, v = (split_heads(t, self.num_kv_heads) for t in self.kv(h).chunk(2, dim=-1))  # (B, H_kv, T, hd)
        x = x + self.out(merge_heads(attention(q, k, v, key_mask)))
        x = x + self.mlp(self.norm_mlp(x))
        return x, k, v


class TinyVLMPrefix(PrefixEncoder):
    """Embedded default: patches of each view plus language tokens through a small transformer.

    Full (bidirectional) attention over the prefix, as pi0 attends within its image+language prefix.
    """

    def __init__(self, cfg: PrefixConfig) -> None:
        super().__init__()
        self.cfg = cfg
        self.views = cfg.views
        self.width, self.num_layers = cfg.width, cfg.depth
        self.num_kv_heads, self.head_dim = cfg.num_kv_heads, cfg.head_dim
        num_patches = cfg.patches_per_view
        self.patch_embed = nn.Conv2d(3, cfg.width, kernel_size=cfg.patch_size, stride=cfg.patch_size)
        self.patch_pos = nn.Parameter(torch.randn(len(cfg.views), num_patches, cfg.width) * 0.02)  # (V, P, d)
        self.text_embed = nn.Embedding(cfg.vocab_size, cfg.width)
        self.text_pos = nn.Parameter(torch.randn(cfg.max_text_tokens, cfg.width) * 0.02)
        self.layers = nn.ModuleList(PrefixLayer(cfg) for _ in range(cfg.depth))
        self.final_norm = RMSNorm(cfg.width)
        self._slices = {v: slice(i * num_patches, (i + 1) * num_patches) for i, v in enumerate(cfg.views)}

    @property
    def view_token_slices(self) -> dict[str, slice]:
        return self._slices

    def embed_images(self, images: Tensor, view_index: int) -> Tensor:
        """(B, H, W, 3) uint8 -> (B, P, d)."""
        size = self.cfg.image_size
        if images.shape[1:] != (size, size, 3):
            raise ValueError(f"expected images of shape (B, {size}, {size}, 3), got {tuple(images.shape)}")
        pixels = (images.permute(0, 3, 1, 2).float() / 255.0 - 0.5) / 0.25  # (B, 3, H, W)
        patches = self.patch_embed(pixels).flatten(2).transpose(1, 2)  # (B, P, d)
        return patches + self.patch_pos[view_index]

    def forward(self, obs: ObsBatch) -> PrefixOutput:
        image_tokens = [self.embed_images(obs.images[v], i) for i, v in enumerate(self.views)]
        text_tokens = self.text_embed(obs.text_tokens) + self.text_pos[: obs.text_tokens.shape[1]]
        x = torch.cat([*image_tokens, text_tokens], dim=1)  # (B, T, d)
        image_mask = torch.ones(x.shape[0], x.shape[1] - text_tokens.shape[1], dtype=torch.bool, device=x.device)
        pad_mask = torch.cat([image_mask, obs.text_mask], dim=1)  # (B, T)
        keys, values = [], []
        for layer in self.layers:
            x, k, v = layer(x, pad_mask)
            keys.append(k)
            values.append(v)
        x = self.final_norm(x)
        weights = pad_mask.float().unsqueeze(-1)  # (B, T, 1)
        context = (x * weights).sum(1) / weights.sum(1)  # (B, d)
        return PrefixOutput(
            view_tokens={v: x[:, s] for v, s in self._slices.items()},
            context=context,
            keys=keys,
            values=values,
            pad_mask=pad_mask,
        )
