"""Offscreen rendering of the side and wrist cameras: RGB images and per-pixel geom ids."""

from __future__ import annotations

import contextlib
import os
import sys
import threading
from collections.abc import Iterator

# Offscreen rendering needs a GL platform chosen before mujoco's renderer loads; EGL works headless.
os.environ.setdefault("MUJOCO_GL", "egl")

import mujoco  # noqa: E402
import numpy as np  # noqa: E402

VIEWS = ("side", "wrist")
GEOM_OBJECT = int(mujoco.mjtObj.mjOBJ_GEOM)  # a plain int: comparing an array with the enum goes element-wise

# Mesa's software rasteriser (llvmpipe behind EGL) can crash when two threads issue GL calls at once, even
# on separate contexts, and the console renders its live run in one thread while other work (an evaluation,
# a probe) may render in another. Every GL call of this module (create, render, free) holds this lock. It is
# re-entrant because the garbage collector may free a rig while its own thread holds the lock.
GL_LOCK = threading.RLock()


def _release_thread_context() -> None:
    """Unbind this thread's GL context. An EGL context still current in one thread cannot be made current
    in another (EGL_BAD_ACCESS), so a rig made in one thread could not render or be freed in the next."""
    if os.environ.get("MUJOCO_GL", "").lower() == "egl":
        from mujoco import egl

        if egl.EGL_DISPLAY is not None:
            # Desktop GL stays the thread's bound API (mujoco's contexts are desktop GL contexts).
            api = egl.EGL
            api.eglBindAPI(api.EGL_OPENGL_API)
            api.eglMakeCurrent(egl.EGL_DISPLAY, api.EGL_NO_SURFACE, api.EGL_NO_SURFACE, api.EGL_NO_CONTEXT)


@contextlib.contextmanager
def _gl_section() -> Iterator[None]:
    """Hold GL_LOCK for a block of GL calls and leave this thread with no context bound afterwards."""
    with GL_LOCK:
        try:
            yield
        finally:
            _release_thread_context()


class CameraRig:
    """Renderers for both views (same size): one for RGB, one kept in segmentation mode, because switching
    a single renderer between the two modes costs about ten times a render."""

    def __init__(self, model: mujoco.MjModel, image_size: int) -> None:
        self.model = model
        self.image_size = image_size
        self._segmentation: mujoco.Renderer | None = None
        with _gl_section():
            self._rgb: mujoco.Renderer | None = mujoco.Renderer(model, image_size, image_size)

    def rgb(self, data: mujoco.MjData) -> dict[str, np.ndarray]:
        """{"side": uint8 (H, W, 3), "wrist": uint8 (H, W, 3)}."""
        images = {}
        with _gl_section():
            self._check_open()
            for view in VIEWS:
                self._rgb.update_scene(data, camera=view)
                images[view] = self._rgb.render()  # a fresh array each call: no copy needed
        return images

    def geom_ids(self, data: mujoco.MjData) -> dict[str, np.ndarray]:
        """Per view, int32 (H, W) id of the geom seen at each pixel, -1 where no geom is seen."""
        ids = {}
        with _gl_section():
            self._check_open()
            if self._segmentation is None:
                self._segmentation = mujoco.Renderer(self.model, self.image_size, self.image_size)
                self._segmentation.enable_segmentation_rendering()
            for view in VIEWS:
                self._segmentation.update_scene(data, camera=view)
                seg = self._segmentation.render()  # (H, W, 2): object id, object type
                ids[view] = np.where(seg[..., 1] == GEOM_OBJECT, seg[..., 0], -1).astype(np.int32)
        return ids

    def close(self) -> None:
        """Free both renderers (idempotent); also run when the rig is collected, so that freeing holds the lock."""
        # The lock alone, not _gl_section: the collector may run this inside another rig's GL section on this
        # thread, and mujoco's close restores whatever context was current, where unbinding would not.
        with GL_LOCK:
            for renderer in (self._rgb, self._segmentation):
                if renderer is not None:
                    renderer.close()
            self._rgb = self._segmentation = None

    def _check_open(self) -> None:
        if self._rgb is None:
            raise RuntimeError("this camera rig was closed; its environment makes a new one when it renders next")

    def __del__(self) -> None:
        if sys.is_finalizing():  # a daemon thread killed at exit may hold the lock for good; the OS frees all
            return
        if getattr(self, "_rgb", None) is not None or getattr(self, "_segmentation", None) is not None:
            self.close()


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
