"""Balanced (half online, half demonstration) and proposal-valid batch sampling.

Empty demonstration buffer: `sample_balanced` raises a ValueError rather than falling back to an
all-online batch. The paper's learner always mixes both sources (the BC term and Q-learning both
see demonstrations), and silently training on online data alone would be a different method; a
run must load its demonstrations (or collect a correction) before learning starts.
"""

from __future__ import annotations

import numpy as np
import torch

from graft_core.replay.buffer import Generator, ReplayBuffers
from graft_core.types import Window, WindowBatch


def sample_balanced(buffers: ReplayBuffers, batch_size: int, generator: Generator) -> WindowBatch:
    """A batch of `batch_size` windows: the first ceil(B/2) rows online, the rest from demo."""
    if batch_size < 1:
        raise ValueError(f"batch_size must be >= 1, got {batch_size}")
    n_demo = batch_size // 2
    n_online = batch_size - n_demo  # an odd batch gives online the extra window
    if len(buffers.online) == 0:
        raise ValueError("online replay is empty: wait for ReplayBuffers.ready() before sampling")
    if n_demo > 0 and len(buffers.demo) == 0:
        raise ValueError(
            "demonstration buffer is empty: balanced sampling needs demonstrations "
            "(ReplayBuffers.add_demonstration) or intervention windows before learning"
        )
    online = buffers.online.sample(n_online, generator)
    n_recorded = round(buffers.config.recorded_demo_share * n_demo) if buffers.demo.recorded_count else 0
    demo = buffers.demo.sample(n_recorded, generator, recorded_only=True) if n_recorded > 0 else []
    demo += buffers.demo.sample(n_demo - n_recorded, generator) if n_demo > n_recorded else []
    return make_batch(buffers, online + demo, [False] * n_online + [True] * n_demo)


def sample_proposal_demo(buffers: ReplayBuffers, batch_size: int, generator: Generator) -> WindowBatch | None:
    """`batch_size` demo windows whose first frame has valid proposals; None if there are none."""
    if batch_size < 1:
        raise ValueError(f"batch_size must be >= 1, got {batch_size}")
    if buffers.demo.proposal_valid_count == 0:
        return None
    windows = buffers.demo.sample(batch_size, generator, proposal_only=True)
    return make_batch(buffers, windows, [True] * batch_size)


def make_batch(buffers: ReplayBuffers, windows: list[Window], from_demo: list[bool]) -> WindowBatch:
    """Stack windows into the learner's tensors; masks come from the store's latest saved ones."""
    masks, valid = buffers.frames.proposals(
        [w.proposal_key for w in windows], buffers.num_views, buffers.max_proposals, buffers.num_patches
    )
    return WindowBatch(
        obs_keys=[w.obs_key for w in windows],
        next_obs_keys=[w.next_obs_key for w in windows],
        actions=torch.from_numpy(np.stack([w.actions for w in windows]).astype(np.float32, copy=False)),
        returns=torch.tensor([w.ret for w in windows], dtype=torch.float32),
        bootstrap=torch.tensor([w.bootstrap for w in windows], dtype=torch.float32),
        mc_returns=torch.tensor([w.mc_return for w in windows], dtype=torch.float32),
        from_demo=torch.tensor(from_demo, dtype=torch.bool),
        masks=torch.from_numpy(masks),  # (B, V, K, P)
        mask_valid=torch.from_numpy(valid),  # (B, V, K)
    )
