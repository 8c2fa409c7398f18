"""Attention painted over a camera image: one colour per anchor, from the raw attention the policy just used.

Input is ChunkActor.last_chunk's attention for one view: (N, P) raw anchor attention A^v, or (1, P)
action-token attention for the methods without anchors. The P patches form a square grid that is
upsampled to the image by repeating each patch (nearest), so what is painted is exactly patch-aligned.
"""

from __future__ import annotations

import numpy as np

# Eight distinguishable colours (anchor n gets ANCHOR_COLOURS[n % 8]); action tokens get a heat colour.
ANCHOR_COLOURS = np.array(
    [
        (230, 25, 75),
        (60, 180, 75),
        (255, 225, 25),
        (0, 130, 200),
        (245, 130, 48),
        (145, 30, 180),
        (70, 240, 240),
        (240, 50, 230),
    ],
    np.float32,
)
ACTION_TOKEN_COLOUR = np.array((255, 140, 0), np.float32)
MAX_ALPHA = 0.7


def anchor_colour_hex(index: int) -> str:
    r, g, b = (int(c) for c in ANCHOR_COLOURS[index % len(ANCHOR_COLOURS)])
    return f"#{r:02x}{g:02x}{b:02x}"


def upsample(patch_values: np.ndarray, image_size: int) -> np.ndarray:
    """(P,) patch values -> (H, W) by repeating each patch of the square grid."""
    grid = int(round(np.sqrt(patch_values.shape[-1])))
    if grid * grid != patch_values.shape[-1] or image_size % grid:
        raise ValueError(f"{patch_values.shape[-1]} patches do not tile a {image_size} px image")
    scale = image_size // grid
    return np.repeat(np.repeat(patch_values.reshape(grid, grid), scale, 0), scale, 1)


def paint_attention(
    image: np.ndarray, attention: np.ndarray, enabled: np.ndarray | None = None, anchors: bool = True
) -> np.ndarray:
    """uint8 (H, W, 3) image with attention (N, P) painted on.

    Each anchor's attention is scaled to its own maximum; a patch takes the colour of the enabled anchor
    that attends to it most (relative to that anchor's peak), with opacity growing with that attention,
    so every anchor stays visible even when one is much sharper than the others.
    """
    attention = np.asarray(attention, dtype=np.float32)
    if attention.ndim != 2:
        raise ValueError(f"attention has shape (N, P), got {attention.shape}")
    n = attention.shape[0]
    enabled = np.ones(n, bool) if enabled is None else np.asarray(enabled, bool)
    out = image.astype(np.float32)
    if not enabled.any():
        return image.copy()
    peak = attention.max(axis=1, keepdims=True)
    relative = np.where(peak > 0, attention / np.maximum(peak, 1e-12), 0.0)  # (N, P) in [0, 1]
    relative[~enabled] = -1.0
    winner = relative.argmax(axis=0)  # (P,)
    strength = relative.max(axis=0).clip(0, 1)  # (P,)
    colours = (
        ANCHOR_COLOURS[winner % len(ANCHOR_COLOURS)] if anchors else np.tile(ACTION_TOKEN_COLOUR, (winner.size, 1))
    )
    size = image.shape[0]
    alpha = upsample(strength**1.5 * MAX_ALPHA, size)[..., None]  # (H, W, 1)
    colour_img = np.stack([upsample(colours[:, c], size) for c in range(3)], axis=-1)  # (H, W, 3)
    out = out * (1 - alpha) + colour_img * alpha
    return np.clip(out, 0, 255).astype(np.uint8)
