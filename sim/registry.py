"""The lab tasks in gymnasium's registry: `import sim` registers each task as `graft/<name>-v<version>`.

`gymnasium.make("graft/petri_dish_delid-v1", image_size=96)` builds the same environment as
`sim.make("petri_dish_delid", image_size=96)`: the keyword options are TaskConfig fields, plus the
`render_mode` gymnasium passes ("rgb_array", the only mode). The task ends its own episodes (its
`max_steps`), so no TimeLimit wrapper is registered.
"""

from __future__ import annotations

import gymnasium

from sim.base_task import LabTask, config_from_kwargs

NAMESPACE = "graft"


def env_id(task: type[LabTask]) -> str:
    """The gymnasium id of a task class: `graft/<name>-v<version>`."""
    return f"{NAMESPACE}/{task.name}-v{task.version}"


class TaskFactory:
    """Entry point of one registered task (a picklable callable, so vector environments can build it)."""

    def __init__(self, task: type[LabTask]) -> None:
        self.task = task
        self.metadata = task.metadata  # gymnasium reads the render modes here

    def __call__(self, render_mode: str | None = "rgb_array", **config: object) -> LabTask:
        return self.task(config_from_kwargs(**config), render_mode=render_mode)

    def __repr__(self) -> str:
        return f"TaskFactory({self.task.__name__})"


def register_tasks(tasks: dict[str, type[LabTask]]) -> list[str]:
    """Register every task not yet registered; the ids of all of them."""
    ids = []
    for task in tasks.values():
        name = env_id(task)
        if name not in gymnasium.registry:
            gymnasium.register(id=name, entry_point=TaskFactory(task))
        ids.append(name)
    return ids


__all__ = ["NAMESPACE", "TaskFactory", "env_id", "register_tasks"]
