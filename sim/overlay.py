"""Pictures of the camera views with proposal masks painted on as translucent coloured patches."""

from __future__ import annotations

import numpy as np

PART_COLOURS = np.array([(230, 60, 40), (40, 150, 240), (60, 200, 80), (240, 200, 30)], np.float32)


def overlay_masks(
    image: np.ndarray, masks: np.ndarray, valid: np.ndarray, patch_size: int, opacity: float = 0.5
) -> np.ndarray:
    """Paint masks (K, P) over one view uint8 (H, W, 3); each patch is tinted by its covered fraction."""
    height, width, _ = image.shape
    grid = (height // patch_size, width // patch_size)
    out = image.astype(np.float32)
    for index in np.flatnonzero(valid):
        coverage = masks[index].reshape(grid)  # (Gh, Gw)
        # Any covered patch is clearly tinted; fuller patches more so.
        tint = np.where(coverage > 0, 0.35 + 0.65 * coverage, 0.0) * opacity
        alpha = np.kron(tint, np.ones((patch_size, patch_size)))[..., None]  # (H, W, 1)
        out = out * (1 - alpha) + PART_COLOURS[index % len(PART_COLOURS)] * alpha
    return np.clip(out, 0, 255).astype(np.uint8)


def snapshot(
    images: dict[str, np.ndarray],
    masks: np.ndarray,
    valid: np.ndarray,
    patch_size: int,
    views: tuple[str, ...],
    scale: int = 2,
) -> np.ndarray:
    """Both views side by side, masks overlaid, upscaled by `scale` for legibility: uint8 (sH, sVW, 3)."""
    panels = [overlay_masks(images[view], masks[index], valid[index], patch_size) for index, view in enumerate(views)]
    picture = np.concatenate(panels, axis=1)
    return picture.repeat(scale, axis=0).repeat(scale, axis=1)
