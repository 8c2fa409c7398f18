"""Request bodies of the console API (FastAPI turns them into the OpenAPI schema and 422s on bad shapes)."""

from __future__ import annotations

from pydantic import BaseModel, Field


class StartBody(BaseModel):
    task: str = Field("centrifuge_tube_load", description="a sim task name (GET /api/options)")
    method: str = Field("graft", description="rl-fm, rl-cp, graft-union or graft")
    budget_minutes: float = Field(45.0, gt=0, description="wall-clock budget of the run")
    simulated_human: bool = Field(False, description="let the scripted expert step in when recovery is unlikely")
    name: str | None = Field(None, description="run folder name; an existing run of the same settings resumes")
    seed: int = Field(0, ge=0)


class ActionBody(BaseModel):
    action: list[float] = Field(
        ..., min_length=7, max_length=7, description="normalised delta: translation 3, axis-angle 3, gripper 1"
    )


class TakeOverBody(BaseModel):
    lease_s: float | None = Field(
        None,
        gt=0,
        le=600,
        description="hand back to the policy once this tab sends nothing (drive command or heartbeat) for this long",
    )


class GoalBody(BaseModel):
    position: list[float] = Field(..., min_length=3, max_length=3, description="TCP goal in the world frame, m")
    wxyz: list[float] | None = Field(None, min_length=4, max_length=4, description="goal orientation quaternion")


class GripperBody(BaseModel):
    value: float = Field(..., description="-1 closed .. +1 open")


class MarkBody(BaseModel):
    success: bool


class FrameMasks(BaseModel):
    masks: list[list[list[float]]] = Field(..., description="(V, K, P) patch coverage in [0, 1]")
    valid: list[list[bool]] = Field(..., description="(V, K) which masks are real regions")


class ProposalsBody(BaseModel):
    frames: dict[int, FrameMasks] = Field(
        ..., description="frame index -> masks; the saved set replaces the episode's (frames left out lose theirs)"
    )
    revision: int | None = Field(
        None,
        ge=0,
        description="the masks' revision the edit started from (GET .../proposals); an older one than the log's is "
        "refused with 409. Left out: no check",
    )
