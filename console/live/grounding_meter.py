"""How much of the policy's attention falls on the task's objects, chunk by chunk, while a run goes on.

At every chunk the actor samples, the share of each view's attention inside the union of the task's
proposal regions (noise-free masks of the frame the chunk was made from), beside the share of the view
those regions cover (what attention spread evenly would give). The console shows the recent mean in its
status; `graft bench grounding` follows it over a run's first minutes.
"""

from __future__ import annotations

import collections
import threading
import time
from dataclasses import dataclass
from typing import Any

import numpy as np

from console.run.evaluation import attention_share
from graft_core.runtime.actor import ChunkInfo

RECENT_CHUNKS = 20  # the status's mean runs over this many chunks


@dataclass(frozen=True)
class ChunkGrounding:
    wall_time: float
    share: dict[str, float]  # view -> share of the chunk's attention inside the task's regions
    chance: dict[str, float]  # view -> share of the view's patches inside them


class GroundingMeter:
    """Give `observe` to `ChunkActor.chunk_listeners`; it runs in the control loop's thread, where the task's
    MuJoCo state is the chunk's observation (the masks need it); `figures` may be read from any thread."""

    def __init__(self, env: Any, views: list[str], kept: int = 5000) -> None:
        self.env, self.views = env, list(views)
        self.chunks: collections.deque[ChunkGrounding] = collections.deque(maxlen=kept)
        self._lock = threading.Lock()

    def observe(self, info: ChunkInfo) -> None:
        masks, valid = self.env.proposal_masks(noisy=False)  # (V, K, P), (V, K)
        share, chance = {}, {}
        for vi, view in enumerate(self.views):
            if view in info.attention and valid[vi].any():
                union = masks[vi][valid[vi]].max(0)  # (P,)
                share[view] = attention_share(info.attention[view], union)
                chance[view] = float(union.mean())
        if share:
            with self._lock:
                self.chunks.append(ChunkGrounding(time.time(), share, chance))

    def figures(self, last: int = RECENT_CHUNKS) -> dict:
        """The mean over the last `last` chunks, per view: {"chunks": n, view: {"share", "chance"}}."""
        with self._lock:
            recent = list(self.chunks)[-last:]
        return {"chunks": len(recent), **mean_by_view(recent, self.views)}


def mean_by_view(chunks: list[ChunkGrounding], views: list[str]) -> dict[str, dict[str, float]]:
    """Per view measured in any of `chunks`: the mean share of attention inside the regions, and of chance."""
    means = {}
    for view in views:
        shares = [c.share[view] for c in chunks if view in c.share]
        if shares:
            chance = [c.chance[view] for c in chunks if view in c.chance]
            means[view] = {"share": float(np.mean(shares)), "chance": float(np.mean(chance))}
    return means
