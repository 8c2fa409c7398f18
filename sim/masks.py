"""Patch-aligned proposal masks of task-relevant parts from segmentation renders (training-only supervision)."""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from sim.rendering import VIEWS

if TYPE_CHECKING:
    from sim.base_task import LabTask

# How the noisy mode imitates an offline proposal generator (probabilities per mask, sizes in pixels).
DILATE_PROB, MAX_DILATE = 0.5, 3
SHIFT_PROB, MAX_SHIFT = 0.5, 6
DROP_PROB = 0.1
FALSE_REGION_PROB = 0.2
FALSE_REGION_SIZE = (6, 20)


def patchify(pixel_mask: np.ndarray, patch_size: int) -> np.ndarray:
    """Fraction of each patch covered: bool (H, W) -> float32 (P,), patches in row-major order."""
    height, width = pixel_mask.shape
    grid = pixel_mask.reshape(height // patch_size, patch_size, width // patch_size, patch_size)
    return grid.mean(axis=(1, 3), dtype=np.float32).reshape(-1)  # (P,)


def _dilate(mask: np.ndarray, radius: int) -> np.ndarray:
    out = mask.copy()
    for dy in range(-radius, radius + 1):
        for dx in range(-radius, radius + 1):
            out |= _shift(mask, dy, dx)
    return out


def _shift(mask: np.ndarray, dy: int, dx: int) -> np.ndarray:
    out = np.zeros_like(mask)
    height, width = mask.shape
    out[max(dy, 0) : height + min(dy, 0), max(dx, 0) : width + min(dx, 0)] = mask[
        max(-dy, 0) : height + min(-dy, 0), max(-dx, 0) : width + min(-dx, 0)
    ]
    return out


def perturb(mask: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Dilate, shift, drop or add a false region, the errors an offline proposal generator makes."""
    if rng.random() < DROP_PROB:
        return np.zeros_like(mask)
    if mask.any() and rng.random() < DILATE_PROB:
        mask = _dilate(mask, int(rng.integers(1, MAX_DILATE + 1)))
    if rng.random() < SHIFT_PROB:
        mask = _shift(mask, *(int(v) for v in rng.integers(-MAX_SHIFT, MAX_SHIFT + 1, 2)))
    if rng.random() < FALSE_REGION_PROB:
        height, width = mask.shape
        h, w = (int(v) for v in rng.integers(*FALSE_REGION_SIZE, 2))
        top, left = int(rng.integers(0, height - h)), int(rng.integers(0, width - w))
        mask = mask.copy()
        mask[top : top + h, left : left + w] = True
    return mask


def proposal_masks(
    env: LabTask, noisy: bool = False, rng: np.random.Generator | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """(masks float32 (V, K, P), valid bool (V, K)) for the current frame, views in VIEWS order.

    Mask k of a view is the fraction of each patch covered by the task's k-th part (env.mask_parts());
    it is valid when the part is visible at all. Slots past the task's parts stay invalid and zero.
    """
    config = env.config
    count = config.proposal_count
    patches = (config.image_size // config.patch_size) ** 2
    masks = np.zeros((len(VIEWS), count, patches), np.float32)  # (V, K, P)
    valid = np.zeros((len(VIEWS), count), bool)  # (V, K)
    if noisy and rng is None:
        rng = np.random.default_rng()
    geom_ids = env.cameras.geom_ids(env.data)
    for view_index, view in enumerate(VIEWS):
        for part_index, (_, geoms) in enumerate(env.mask_parts()[:count]):
            pixels = np.isin(geom_ids[view], geoms)  # (H, W)
            if noisy:
                pixels = perturb(pixels, rng)
            masks[view_index, part_index] = patchify(pixels, config.patch_size)
            valid[view_index, part_index] = bool(pixels.any())
    return masks, valid
