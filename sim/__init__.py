"""MuJoCo lab tasks behind the gymnasium API: the task registry, `make`, and the scripted experts.

Importing the package registers every task with gymnasium as `graft/<name>-v<version>` (sim.registry).
"""

from __future__ import annotations

import os

# Offscreen rendering needs its GL platform chosen before mujoco is first imported.
os.environ.setdefault("MUJOCO_GL", "egl")

from sim.base_task import GeomPose, LabTask, TaskConfig, config_from_kwargs  # noqa: E402
from sim.experts import make_expert  # noqa: E402
from sim.registry import env_id, register_tasks  # noqa: E402
from sim.tasks.centrifuge_tube_load import CentrifugeTubeLoad  # noqa: E402
from sim.tasks.liquid_transfer import LiquidTransfer  # noqa: E402
from sim.tasks.petri_dish_delid import PetriDishDelid  # noqa: E402
from sim.tasks.pipette_tip_attach import PipetteTipAttach  # noqa: E402

TASKS: dict[str, type[LabTask]] = {
    task.name: task for task in (PetriDishDelid, CentrifugeTubeLoad, LiquidTransfer, PipetteTipAttach)
}
GYM_IDS: dict[str, str] = dict(zip(TASKS, register_tasks(TASKS), strict=True))  # task name -> gymnasium id


def make(name: str, **config: object) -> LabTask:
    """Build task `name` (a key of TASKS); keyword options are TaskConfig fields."""
    if name not in TASKS:
        raise KeyError(f"unknown task {name!r}; expected one of {sorted(TASKS)}")
    return TASKS[name](config_from_kwargs(**config))


__all__ = ["GYM_IDS", "TASKS", "GeomPose", "LabTask", "TaskConfig", "env_id", "make", "make_expert"]
