"""How much of the scene one image pixel spans where a task is decided.

At the step where the scripted expert's tool centre point comes nearest each of the task's objects, the
object's depth along each camera's view axis gives the width of one pixel there. Set beside a task's
tolerances (the pipette's 1 mm between nozzle and tip axes, a well's clearance), it says whether the
images can show the error a policy has to correct.
"""

from __future__ import annotations

import math

import mujoco
import numpy as np

import sim
from sim.rendering import VIEWS


def pixel_width_mm(model: mujoco.MjModel, data: mujoco.MjData, view: str, point: np.ndarray, image_size: int) -> float:
    """Width in mm of one pixel of square camera `view` (`image_size` px) at world `point` (3,) m."""
    camera = model.camera(view).id
    axis = -data.cam_xmat[camera].reshape(3, 3)[:, 2]  # MuJoCo cameras look along their -z
    depth = float((point - data.cam_xpos[camera]) @ axis)
    if depth <= 0:
        return math.nan  # behind the camera: it does not see the point
    half_height = depth * math.tan(math.radians(float(model.cam_fovy[camera])) / 2)
    return 2 * half_height / image_size * 1000


def measure(task: str, seeds: int = 5, image_size: int = 128) -> dict[str, dict[str, float]]:
    """Per object of `task`: the median over `seeds` noiseless expert episodes of its nearest distance to the
    tool centre point (mm) and, at that step, the width of a pixel there in each view (mm)."""
    env = sim.make(task, render=False, image_size=image_size)
    per_object: dict[str, list[list[float]]] = {}
    for seed in range(seeds):
        obs, _ = env.reset(seed=seed)
        expert = sim.make_expert(env, seed=seed)
        nearest: dict[str, list[float]] = {}  # object -> [distance mm, pixel width per view...]
        done = False
        while not done:
            tcp = env.arm_state().tcp_pos_world
            for name, position in env.object_positions().items():
                distance = float(np.linalg.norm(position - tcp)) * 1000
                if name not in nearest or distance < nearest[name][0]:
                    widths = [pixel_width_mm(env.model, env.data, view, position, image_size) for view in VIEWS]
                    nearest[name] = [distance, *widths]
            obs, _, terminated, truncated, _ = env.step(expert.act(obs))
            done = terminated or truncated
        for name, row in nearest.items():
            per_object.setdefault(name, []).append(row)
    env.close()
    keys = ["nearest_mm", *(f"{view}_mm_per_px" for view in VIEWS)]
    return {
        name: dict(zip(keys, np.median(np.array(rows), axis=0).tolist(), strict=True))
        for name, rows in per_object.items()
    }
