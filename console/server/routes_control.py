"""Intervention routes: take over, drive (actions, goal pose, gripper), hand back, mark, reset.

The caller is named by the `X-Graft-Owner` header; only the owner who took over may drive or hand
back, so two people cannot drive at once (409 for the second). A take-over with `lease_s` hands
back by itself once its driver sends nothing (drive command or heartbeat) for that long.
"""

from __future__ import annotations

import numpy as np
from fastapi import APIRouter, Depends, Request

from console.server.auth import owner_of, require_token
from console.server.errors import GUARDED, WITH_BODY, responses
from console.server.routes_runs import manager
from console.server.schemas import ActionBody, GoalBody, GripperBody, MarkBody, TakeOverBody

# Every control route answers 409 when no run is live, or when someone else drives.
router = APIRouter(
    prefix="/api/control",
    tags=["control"],
    dependencies=[Depends(require_token)],
    responses={**GUARDED, **responses(409)},
)


@router.get("/driver", summary="who drives the robot (null: the policy)")
def driver(request: Request) -> dict:
    return manager(request).driver()


@router.post(
    "/take-over",
    summary="the policy stops acting; the robot holds (gripper as it was) until commanded",
    responses=WITH_BODY,
)
def take_over(request: Request, body: TakeOverBody | None = None) -> dict:
    return manager(request).take_over(owner_of(request), None if body is None else body.lease_s)


@router.post("/heartbeat", summary="the driver is still there: renews a take-over's lease (409 if not driving)")
def heartbeat(request: Request) -> dict:
    return manager(request).heartbeat(owner_of(request))


@router.post("/hand-back", summary="control returns to the policy")
def hand_back(request: Request) -> dict:
    return manager(request).hand_back(owner_of(request))


@router.post(
    "/action", summary="one normalised delta action, executed at the next control step (h = 1)", responses=WITH_BODY
)
def action(body: ActionBody, request: Request) -> dict:
    return manager(request).command(owner_of(request), np.asarray(body.action, dtype=np.float64))


@router.post(
    "/goal", summary="drive the TCP towards a goal pose, one clipped delta action per step", responses=WITH_BODY
)
def goal(body: GoalBody, request: Request) -> dict:
    wxyz = None if body.wxyz is None else np.asarray(body.wxyz)
    return manager(request).set_goal(owner_of(request), np.asarray(body.position), wxyz)


@router.post("/gripper", summary="set the gripper command (-1 closed .. +1 open)", responses=WITH_BODY)
def gripper(body: GripperBody, request: Request) -> dict:
    return manager(request).set_gripper(owner_of(request), body.value)


@router.post("/mark", summary="the person's verdict: ends the episode with this outcome", responses=WITH_BODY)
def mark(body: MarkBody, request: Request) -> dict:
    return manager(request).mark(owner_of(request), body.success)


@router.post(
    "/reset",
    summary="end the running episode now (kept, as truncated) and start the next; a paused run "
    "stays paused at the new episode's start",
)
def reset(request: Request) -> dict:
    return manager(request).reset_episode(owner_of(request))
