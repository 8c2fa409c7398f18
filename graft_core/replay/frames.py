"""Observation and proposal-mask storage for replay frames, looked up by frame key.

Windows name their frames by key; the learner fetches the frames of a sampled batch here (or the
prefix-KV cache serves their prefix states). Proposal masks live beside the observations because
a person may replace them later in the console's mask annotator: the store always hands out the
latest saved masks.
"""

from __future__ import annotations

import threading
from collections.abc import Sequence

import numpy as np

from graft_core.replay.windows import frame_key
from graft_core.types import EpisodeRecord, FrameKey, ProposalMasks


class FrameStore:
    """Thread-safe map FrameKey -> observation (images per view, state, instruction) and masks."""

    def __init__(self) -> None:
        self._frames: dict[FrameKey, dict] = {}
        self._proposals: dict[FrameKey, ProposalMasks] = {}
        self._episodes: set[str] = set()
        self._lock = threading.Lock()

    def __len__(self) -> int:
        return len(self._frames)

    def __contains__(self, key: FrameKey) -> bool:
        return key in self._frames

    def add_episode(self, episode: EpisodeRecord) -> None:
        """Store every observation s_0 .. s_T of `episode` and its proposal masks."""
        frames = {frame_key(episode.episode_id, t): _frame(obs) for t, obs in enumerate(episode.observations)}
        proposals = {frame_key(episode.episode_id, t): _copy_masks(m) for t, m in episode.proposals.items()}
        with self._lock:
            if episode.episode_id in self._episodes:
                raise ValueError(f"episode {episode.episode_id!r} is already in replay")
            self._episodes.add(episode.episode_id)
            self._frames.update(frames)
            self._proposals.update(proposals)

    def keys(self) -> list[FrameKey]:
        with self._lock:
            return list(self._frames)

    def _lookup(self, keys: Sequence[FrameKey]) -> list[dict]:
        with self._lock:
            try:
                frames = [self._frames[k] for k in keys]
            except KeyError as err:
                raise KeyError(f"frame {err.args[0]!r} is not in the frame store") from None
        if not frames:
            raise ValueError("a frame lookup needs at least one key")
        return frames

    def states(self, keys: Sequence[FrameKey]) -> np.ndarray:
        """(B, 8) float32 states of `keys`: all the learner needs when the prefix comes from the cache."""
        return np.stack([f["state"] for f in self._lookup(keys)])

    def get(self, keys: Sequence[FrameKey]) -> dict:
        """Batch the frames of `keys`: images {view: (B, H, W, 3) uint8}, state (B, 8), instruction."""
        frames = self._lookup(keys)
        return {
            "images": {v: np.stack([f["images"][v] for f in frames]) for v in frames[0]["images"]},
            "state": np.stack([f["state"] for f in frames]),
            "instruction": [f["instruction"] for f in frames],
        }

    def set_proposals(self, key: FrameKey, masks: ProposalMasks) -> None:
        """Replace the proposal masks of frame `key` (what the grounding update uses from now on)."""
        copied = _copy_masks(masks)
        with self._lock:
            if key not in self._frames:
                raise KeyError(f"frame {key!r} is not in the frame store")
            self._proposals[key] = copied

    def proposal_masks(self, key: FrameKey) -> ProposalMasks | None:
        """The saved masks of one frame, or None."""
        with self._lock:
            return self._proposals.get(key)

    def proposals(
        self, keys: Sequence[FrameKey | None], num_views: int, max_k: int, num_patches: int
    ) -> tuple[np.ndarray, np.ndarray]:
        """Masks (B, V, K, P) float32 and validity (B, V, K) bool; zeros/False where a key is None
        or has no masks. Stored masks with fewer than K proposals are padded with invalid ones."""
        masks = np.zeros((len(keys), num_views, max_k, num_patches), dtype=np.float32)
        valid = np.zeros((len(keys), num_views, max_k), dtype=bool)
        with self._lock:
            found = [(i, self._proposals.get(k)) for i, k in enumerate(keys) if k is not None]
        for i, pm in found:
            if pm is None:
                continue
            v, k, p = pm.masks.shape
            if v != num_views or p != num_patches or k > max_k:
                raise ValueError(
                    f"proposal masks of {keys[i]!r} have shape {pm.masks.shape}; expected "
                    f"({num_views}, <= {max_k}, {num_patches})"
                )
            masks[i, :, :k] = pm.masks
            valid[i, :, :k] = pm.valid
        return masks, valid


def _frame(obs: dict) -> dict:
    return {
        "images": {v: np.ascontiguousarray(img, dtype=np.uint8) for v, img in obs["images"].items()},
        "state": np.asarray(obs["state"], dtype=np.float32).reshape(-1),
        "instruction": str(obs["instruction"]),
    }


def _copy_masks(m: ProposalMasks) -> ProposalMasks:
    masks = np.array(m.masks, dtype=np.float32)
    valid = np.array(m.valid, dtype=bool)
    if masks.ndim != 3 or valid.shape != masks.shape[:2]:
        raise ValueError(f"proposal masks must be (V, K, P) with valid (V, K); got {masks.shape}, {valid.shape}")
    return ProposalMasks(masks=masks, valid=valid)
