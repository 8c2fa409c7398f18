"""Named PaliGemma architectures, for a backbone of random weights at a known shape (throughput, tests).

Throughput does not depend on the weights' values, so `graft bench learner --backbone paligemma --config
NAME` builds the backbone from one of these instead of loading a checkpoint. Each preset also names the
action expert that goes with it (pi0's is a Gemma of width 1024 with a 4096-wide MLP and 8 query heads).

- `pi0`: the PaliGemma 3B inside pi0: SigLIP So400m/14 at 224 px (27 layers of width 1152) and Gemma 2B
  (18 layers of width 2048, 8 query heads and one key/value head of 256, MLP 16384, 257,152 ids). About
  2.9 B parameters: a GPU's.
- `pi0-slim`: pi0's widths, heads and expert, every depth divided by 9 (SigLIP 3 layers, Gemma 2, so the
  expert too has 2 layers: the prefix's and the expert's cost per layer, and their ratio, stay pi0's) and
  112 px images (64 patches a view instead of 256); 2,048 ids (an embedding lookup costs nothing, the full
  table 2 GB). About 0.27 B parameters: what a CPU can time in minutes.
- `tiny`: a few thousand parameters at the tiny run config's grid (32 px in 8 px patches), for tests.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import torch

from graft_core.config import ModelConfig


@dataclass(frozen=True)
class PaliGemmaShape:
    image_size: int
    patch_size: int
    vision_width: int
    vision_layers: int
    vision_heads: int
    vision_mlp: int
    text_width: int
    text_layers: int
    text_heads: int
    text_kv_heads: int
    text_head_dim: int
    text_mlp: int
    vocab_size: int
    expert_width: int
    expert_heads: int
    expert_mlp: int

    @property
    def image_token_id(self) -> int:
        return self.vocab_size - 1  # as pi0's checkpoints are read: the vocabulary's last id


_PI0 = PaliGemmaShape(
    image_size=224,
    patch_size=14,
    vision_width=1152,
    vision_layers=27,
    vision_heads=16,
    vision_mlp=4304,
    text_width=2048,
    text_layers=18,
    text_heads=8,
    text_kv_heads=1,
    text_head_dim=256,
    text_mlp=16384,
    vocab_size=257_152,
    expert_width=1024,
    expert_heads=8,
    expert_mlp=4096,
)

PRESETS: dict[str, PaliGemmaShape] = {
    "pi0": _PI0,
    "pi0-slim": dataclasses.replace(_PI0, image_size=112, vision_layers=3, text_layers=2, vocab_size=2048),
    "tiny": PaliGemmaShape(
        image_size=32,
        patch_size=8,
        vision_width=32,
        vision_layers=2,
        vision_heads=2,
        vision_mlp=64,
        text_width=48,
        text_layers=2,
        text_heads=4,
        text_kv_heads=1,
        text_head_dim=16,
        text_mlp=96,
        vocab_size=300,
        expert_width=32,
        expert_heads=2,
        expert_mlp=64,
    ),
}


def preset(name: str) -> PaliGemmaShape:
    if name not in PRESETS:
        raise ValueError(f"unknown PaliGemma config {name!r}; choose one of {', '.join(PRESETS)}")
    return PRESETS[name]


def paligemma_config(shape: PaliGemmaShape):
    """The transformers PaliGemmaConfig of `shape`."""
    from graft_core.model.paligemma_prefix import require_transformers

    transformers = require_transformers()
    vision = transformers.SiglipVisionConfig(
        hidden_size=shape.vision_width,
        intermediate_size=shape.vision_mlp,
        num_hidden_layers=shape.vision_layers,
        num_attention_heads=shape.vision_heads,
        image_size=shape.image_size,
        patch_size=shape.patch_size,
        projection_dim=shape.text_width,
        vision_use_head=False,
    )
    text = transformers.GemmaConfig(
        vocab_size=shape.vocab_size,
        hidden_size=shape.text_width,
        intermediate_size=shape.text_mlp,
        num_hidden_layers=shape.text_layers,
        num_attention_heads=shape.text_heads,
        num_key_value_heads=shape.text_kv_heads,
        head_dim=shape.text_head_dim,
    )
    return transformers.PaliGemmaConfig(
        vision_config=vision.to_dict(),
        text_config=text.to_dict(),
        image_token_id=shape.image_token_id,
        image_token_index=shape.image_token_id,  # its name in transformers < 4.48
        projection_dim=shape.text_width,
    )


def sized_model_config(cfg: ModelConfig, shape: PaliGemmaShape) -> ModelConfig:
    """`cfg` with the prefix's grid the vision tower's and the action expert the preset's (pi0's expert
    widths); the prefix's own widths come from the backbone itself."""
    prefix = dataclasses.replace(
        cfg.prefix, backbone="paligemma", image_size=shape.image_size, patch_size=shape.patch_size
    )
    expert = dataclasses.replace(
        cfg.expert, width=shape.expert_width, num_heads=shape.expert_heads, mlp_width=shape.expert_mlp
    )
    return dataclasses.replace(cfg, prefix=prefix, expert=expert)


def random_backbone(name: str, cfg: ModelConfig, seed: int = 0, dtype: torch.dtype | None = None):
    """(a PaliGemmaPrefix of preset `name` with random weights, `cfg` sized for it)."""
    from graft_core.model.paligemma_prefix import PaliGemmaPrefix

    shape = preset(name)
    sized = sized_model_config(cfg, shape)
    torch.manual_seed(seed)
    prefix = PaliGemmaPrefix.from_config(paligemma_config(shape), sized.prefix)
    if dtype is not None:
        prefix.model.to(dtype)
    return prefix, sized
