"""Request bodies of the console API (FastAPI turns them into the OpenAPI schema and 422s on bad shapes).

Fields are strict: a JSON value of another type than the schema names (`true` for a number, `"3"`
for an integer) is refused, never coerced; an integer may be written 3.0, as JSON Schema allows.
Where the server checks a value itself (tasks, methods, run names, the [-1, 1] range of actions),
the schema states the same constraint.
"""

from __future__ import annotations

from typing import Annotated, Any

from fastapi import Path
from pydantic import BaseModel, BeforeValidator, ConfigDict, Field, field_validator

import sim
from console.live.run_manager import MAX_BUDGET_MIN, RUN_NAME
from console.live.teleop import GOAL_RANGE_M
from console.run.factory import DEFAULT_TASK
from console.server.episodes import KINDS
from graft_core.config import METHODS
from graft_core.recipes import DEFAULT_RECIPE, RECIPES

# Path parameters of the episode routes. An unknown kind answers 404 (the schema lists the known ones).
RunName = Annotated[str, Path(pattern=RUN_NAME.pattern, description="a run folder name (GET /api/runs)")]
EpisodeKind = Annotated[str, Path(description="episodes or demos", json_schema_extra={"enum": list(KINDS)})]

UNIT = {"minimum": -1.0, "maximum": 1.0}  # documented; the server's own check answers 422 outside it
GOAL_RANGE = {"minimum": -GOAL_RANGE_M, "maximum": GOAL_RANGE_M}  # the same for a goal's coordinates


def _json_number(value: Any) -> Any:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ValueError("Input should be a valid integer")
    return value


# A JSON Schema integer >= 0: 3 or 3.0, never 3.5, "3" or true (the bound before the validator, so the schema shows it).
Count = Annotated[int, Field(strict=False, ge=0), BeforeValidator(_json_number)]


class StartBody(BaseModel):
    model_config = ConfigDict(strict=True)

    task: str = Field(
        DEFAULT_TASK,
        description="a sim task name (GET /api/options)",
        json_schema_extra={"enum": sorted(sim.TASKS)},
    )
    method: str = Field(
        "graft", description="rl-fm, rl-cp, graft-union or graft", json_schema_extra={"enum": list(METHODS)}
    )
    recipe: str = Field(
        DEFAULT_RECIPE,
        description="the RL recipe: stable (holds the prior while the critics learn) or paper (as written)",
        json_schema_extra={"enum": sorted(RECIPES)},
    )
    budget_minutes: float = Field(45.0, gt=0, le=MAX_BUDGET_MIN, description="wall-clock budget of the run")
    simulated_human: bool = Field(False, description="let the scripted expert step in when recovery is unlikely")
    name: str | None = Field(
        None,
        description="run folder name; an existing run of the same settings resumes",
        json_schema_extra={"pattern": RUN_NAME.pattern},
    )
    seed: Count = 0

    # The run manager's own checks, with its words, so a refusal names the field in the validation shape.
    @field_validator("task")
    @classmethod
    def _known_task(cls, task: str) -> str:
        if task not in sim.TASKS:
            raise ValueError(f"unknown task {task!r}; expected one of {sorted(sim.TASKS)}")
        return task

    @field_validator("method")
    @classmethod
    def _known_method(cls, method: str) -> str:
        if method not in METHODS:
            raise ValueError(f"unknown method {method!r}; expected one of {sorted(METHODS)}")
        return method

    @field_validator("name")
    @classmethod
    def _run_name(cls, name: str | None) -> str | None:
        if name is not None and not RUN_NAME.fullmatch(name):
            raise ValueError(f"run name {name!r}: use 1-64 letters, digits, '_', '.' or '-'")
        return name


class ActionBody(BaseModel):
    model_config = ConfigDict(strict=True)

    action: list[Annotated[float, Field(json_schema_extra=UNIT)]] = Field(
        ..., min_length=7, max_length=7, description="normalised delta: translation 3, axis-angle 3, gripper 1"
    )


class TakeOverBody(BaseModel):
    model_config = ConfigDict(strict=True)

    lease_s: float | None = Field(
        None,
        gt=0,
        le=600,
        description="hand back to the policy once this tab sends nothing (drive command or heartbeat) for this long",
    )


class GoalBody(BaseModel):
    model_config = ConfigDict(strict=True)

    position: list[Annotated[float, Field(json_schema_extra=GOAL_RANGE)]] = Field(
        ..., min_length=3, max_length=3, description="TCP goal in the world frame, m"
    )
    wxyz: list[float] | None = Field(
        None, min_length=4, max_length=4, description="goal orientation quaternion (non-zero; normalised here)"
    )


class GripperBody(BaseModel):
    model_config = ConfigDict(strict=True)

    value: float = Field(..., description="-1 closed .. +1 open", json_schema_extra=UNIT)


class MarkBody(BaseModel):
    model_config = ConfigDict(strict=True)

    success: bool


class FrameMasks(BaseModel):
    model_config = ConfigDict(strict=True)

    masks: list[list[list[float]]] = Field(..., description="(V, K, P) patch coverage in [0, 1]")
    valid: list[list[bool]] = Field(..., description="(V, K) which masks are real regions")


class ProposalsBody(BaseModel):
    # Not strict as a whole: JSON object keys are strings, and `frames` reads them as frame indices.
    frames: dict[int, FrameMasks] = Field(
        ...,
        description="frame index -> masks; the saved set replaces the episode's (frames left out lose theirs)",
        json_schema_extra={"propertyNames": {"pattern": "^[0-9]{1,9}$"}},
    )
    revision: Count | None = Field(
        None,
        description="the masks' revision the edit started from (GET .../proposals); an older one than the log's is "
        "refused with 409. Left out: no check",
    )
