"""Episodes and weights in a form that crosses a process boundary through shared memory, not pickled bytes.

A finished episode's frames are stacked into one uint8 tensor per view ((T + 1, H, W, 3)) and its states
into one float32 tensor; torch.multiprocessing queues hand tensors over as shared-memory segments, so
shipping an episode costs a few segment handles however many frames it holds. Weight snapshots are
tensors already and travel the same way.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import torch
from torch import Tensor

from graft_core.types import EpisodeRecord, ProposalMasks


def pack_episode(record: EpisodeRecord) -> dict:
    """An EpisodeRecord as tensors (shared memory once queued) plus its small fields."""
    observations = record.observations
    images = {v: _shared_stack([o["images"][v] for o in observations]) for v in observations[0]["images"]}
    states = _shared_stack([np.asarray(o["state"], np.float32).reshape(-1) for o in observations])  # (T+1, 8)
    instructions = [str(o["instruction"]) for o in observations]
    small = {
        f.name: getattr(record, f.name)
        for f in dataclasses.fields(record)
        if f.name not in ("observations", "proposals")
    }
    return {
        "images": images,  # view -> (T+1, H, W, 3) uint8
        "states": states,
        "instructions": instructions,
        "proposals": {t: (m.masks, m.valid) for t, m in record.proposals.items()},
        **small,
    }


def _shared_stack(rows: list[np.ndarray]) -> Tensor:
    """rows stacked into one tensor allocated in shared memory (one copy)."""
    first = np.asarray(rows[0])
    out = torch.empty((len(rows), *first.shape), dtype=torch.from_numpy(first[:0].copy()).dtype).share_memory_()
    view = out.numpy()
    for i, row in enumerate(rows):
        view[i] = row
    return out


def unpack_episode(packed: dict) -> EpisodeRecord:
    """The EpisodeRecord `pack_episode` made; its frames are views of the shared tensors (no copy)."""
    packed = dict(packed)
    images = {v: t.numpy() for v, t in packed.pop("images").items()}
    states = packed.pop("states").numpy()
    instructions = packed.pop("instructions")
    observations = [
        {"images": {v: frames[t] for v, frames in images.items()}, "state": states[t], "instruction": instructions[t]}
        for t in range(len(instructions))
    ]
    proposals = {int(t): ProposalMasks(masks=m, valid=v) for t, (m, v) in packed.pop("proposals").items()}
    return EpisodeRecord(observations=observations, proposals=proposals, **packed)


def shared_state(state: dict[str, Tensor]) -> dict[str, Tensor]:
    """Detached CPU copies of a weight state in shared memory, so a queue hands them over without pickling
    (the actor copies them onto its own device when it loads them)."""
    return {k: v.detach().to("cpu", copy=True).share_memory_() for k, v in state.items()}
