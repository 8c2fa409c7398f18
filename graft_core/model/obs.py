"""Turning observation-contract dicts (single or batched) into the model's ObsBatch."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch

from graft_core.config import PrefixConfig
from graft_core.model.tokenizer import tokenize
from graft_core.types import ObsBatch


def batch_from_frames(frames: dict, cfg: PrefixConfig, device: torch.device | str = "cpu") -> ObsBatch:
    """frames: {"images": {view: (B, H, W, 3) uint8}, "state": (B, 8), "instruction": list[str]}."""
    missing = [v for v in cfg.views if v not in frames["images"]]
    if missing:
        raise ValueError(f"observation lacks camera views {missing}; expected {list(cfg.views)}")
    state = torch.as_tensor(np.asarray(frames["state"], dtype=np.float32), device=device)
    if state.ndim != 2 or state.shape[1] != 8:
        raise ValueError(f"expected state of shape (B, 8), got {tuple(state.shape)}")
    tokens, mask = tokenize(list(frames["instruction"]), cfg.vocab_size, cfg.max_text_tokens)
    return ObsBatch(
        images={v: torch.as_tensor(np.asarray(frames["images"][v]), device=device) for v in cfg.views},
        state=state,
        text_tokens=tokens.to(device),
        text_mask=mask.to(device),
    )


def batch_from_observations(
    observations: Sequence[dict], cfg: PrefixConfig, device: torch.device | str = "cpu"
) -> ObsBatch:
    """A list of observation-contract dicts (images, instruction, state) -> ObsBatch."""
    frames = {
        "images": {v: np.stack([o["images"][v] for o in observations]) for v in cfg.views},
        "state": np.stack([np.asarray(o["state"], dtype=np.float32) for o in observations]),
        "instruction": [o["instruction"] for o in observations],
    }
    return batch_from_frames(frames, cfg, device)
