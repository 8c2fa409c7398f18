"""Offscreen rendering of the side and wrist cameras: RGB images and per-pixel geom ids."""

from __future__ import annotations

import os

# Offscreen rendering needs a GL platform chosen before mujoco's renderer loads; EGL works headless.
os.environ.setdefault("MUJOCO_GL", "egl")

import mujoco  # noqa: E402
import numpy as np  # noqa: E402

VIEWS = ("side", "wrist")
GEOM_OBJECT = int(mujoco.mjtObj.mjOBJ_GEOM)  # a plain int: comparing an array with the enum goes element-wise


class CameraRig:
    """Renderers for both views (same size): one for RGB, one kept in segmentation mode, because switching
    a single renderer between the two modes costs about ten times a render."""

    def __init__(self, model: mujoco.MjModel, image_size: int) -> None:
        self.model = model
        self.image_size = image_size
        self._rgb = mujoco.Renderer(model, image_size, image_size)
        self._segmentation: mujoco.Renderer | None = None

    def rgb(self, data: mujoco.MjData) -> dict[str, np.ndarray]:
        """{"side": uint8 (H, W, 3), "wrist": uint8 (H, W, 3)}."""
        images = {}
        for view in VIEWS:
            self._rgb.update_scene(data, camera=view)
            images[view] = self._rgb.render()  # a fresh array each call: no copy needed
        return images

    def geom_ids(self, data: mujoco.MjData) -> dict[str, np.ndarray]:
        """Per view, int32 (H, W) id of the geom seen at each pixel, -1 where no geom is seen."""
        if self._segmentation is None:
            self._segmentation = mujoco.Renderer(self.model, self.image_size, self.image_size)
            self._segmentation.enable_segmentation_rendering()
        ids = {}
        for view in VIEWS:
            self._segmentation.update_scene(data, camera=view)
            seg = self._segmentation.render()  # (H, W, 2): object id, object type
            ids[view] = np.where(seg[..., 1] == GEOM_OBJECT, seg[..., 0], -1).astype(np.int32)
        return ids

    def close(self) -> None:
        self._rgb.close()
        if self._segmentation is not None:
            self._segmentation.close()


def project_point(
    model: mujoco.MjModel, data: mujoco.MjData, camera: str, point_world: np.ndarray, image_size: int
) -> tuple[float, float, float]:
    """(column, row, depth) of a world point in `camera`'s square image; depth <= 0 means behind it."""
    cam = model.camera(camera).id
    rot_cam = data.cam_xmat[cam].reshape(3, 3)
    p_cam = rot_cam.T @ (np.asarray(point_world) - data.cam_xpos[cam])  # camera looks along its -z
    depth = -p_cam[2]
    focal = image_size / 2 / np.tan(np.radians(model.cam_fovy[cam]) / 2)
    if depth <= 0:
        return float("nan"), float("nan"), float(depth)
    return image_size / 2 + focal * p_cam[0] / depth, image_size / 2 - focal * p_cam[1] / depth, float(depth)
