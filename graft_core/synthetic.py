"""Synthetic episodes of the right shapes, for benchmarks and tests that need no simulator."""

from __future__ import annotations

import numpy as np

from graft_core.config import PrefixConfig
from graft_core.types import EpisodeRecord, ProposalMasks


def synthetic_episode(
    episode_id: str,
    length: int,
    cfg: PrefixConfig,
    rng: np.random.Generator,
    success: bool = True,
    demonstration: bool = False,
    intervention_steps: tuple[int, int] | None = None,
    proposal_every: int = 0,
    max_proposals: int = 4,
) -> EpisodeRecord:
    """Random images and in-range actions; reward 1 at the last step when `success`.

    intervention_steps (start, stop) marks h = 1 on those steps; proposal_every > 0 attaches random
    patch masks (two valid regions per view) to every proposal_every-th frame.
    """
    size, views = cfg.image_size, cfg.views
    observations = [
        {
            "images": {v: rng.integers(0, 256, (size, size, 3), dtype=np.uint8) for v in views},
            "instruction": "load the centrifuge tube into the rack",
            "state": rng.uniform(-1, 1, 8).astype(np.float32),
        }
        for _ in range(length + 1)
    ]
    rewards = np.zeros(length, dtype=np.float32)
    if success:
        rewards[-1] = 1.0
    interventions = np.zeros(length, dtype=bool)
    if intervention_steps is not None:
        interventions[intervention_steps[0] : intervention_steps[1]] = True
    proposals = {}
    if proposal_every > 0:
        num_patches = cfg.patches_per_view
        for t in range(0, length, proposal_every):
            masks = np.zeros((len(views), max_proposals, num_patches), dtype=np.float32)
            valid = np.zeros((len(views), max_proposals), dtype=bool)
            for vi in range(len(views)):
                for k in range(2):
                    patches = rng.choice(num_patches, size=4, replace=False)
                    masks[vi, k, patches] = 1.0
                    valid[vi, k] = True
            proposals[t] = ProposalMasks(masks=masks, valid=valid)
    return EpisodeRecord(
        episode_id=episode_id,
        observations=observations,
        actions=rng.uniform(-1, 1, (length, 7)).astype(np.float32),
        rewards=rewards,
        interventions=interventions,
        terminated=success,
        truncated=not success,
        is_demonstration=demonstration,
        proposals=proposals,
        success=success,
    )
