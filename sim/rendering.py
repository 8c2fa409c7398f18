"""Offscreen rendering of the side and wrist cameras: RGB images and per-pixel geom ids."""

from __future__ import annotations

import os

# Offscreen rendering needs a GL platform chosen before mujoco's renderer loads; EGL works headless.
os.environ.setdefault("MUJOCO_GL", "egl")

import mujoco  # noqa: E402
import numpy as np  # noqa: E402

VIEWS = ("side", "wrist")


class CameraRig:
    """One renderer shared by both views (they have the same size)."""

    def __init__(self, model: mujoco.MjModel, image_size: int) -> None:
        self.model = model
        self.image_size = image_size
        self._renderer = mujoco.Renderer(model, image_size, image_size)
        self._segmenting = False

    def _set_segmentation(self, enabled: bool) -> None:
        if enabled and not self._segmenting:
            self._renderer.enable_segmentation_rendering()
        elif not enabled and self._segmenting:
            self._renderer.disable_segmentation_rendering()
        self._segmenting = enabled

    def rgb(self, data: mujoco.MjData) -> dict[str, np.ndarray]:
        """{"side": uint8 (H, W, 3), "wrist": uint8 (H, W, 3)}."""
        self._set_segmentation(False)
        images = {}
        for view in VIEWS:
            self._renderer.update_scene(data, camera=view)
            images[view] = self._renderer.render().copy()
        return images

    def geom_ids(self, data: mujoco.MjData) -> dict[str, np.ndarray]:
        """Per view, int32 (H, W) id of the geom seen at each pixel, -1 where no geom is seen."""
        self._set_segmentation(True)
        ids = {}
        for view in VIEWS:
            self._renderer.update_scene(data, camera=view)
            seg = self._renderer.render()  # (H, W, 2): object id, object type
            ids[view] = np.where(seg[..., 1] == mujoco.mjtObj.mjOBJ_GEOM, seg[..., 0], -1).astype(np.int32)
        return ids

    def close(self) -> None:
        self._renderer.close()
