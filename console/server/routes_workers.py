"""Worker routes: every worker of the live run, its episodes and camera, and taking over any one of them.

A local run has one worker (0, this console's robot); a Ray run (`graft console --backend ray --workers N`)
has N, workers 1..N-1 in Ray actors. Driving a worker follows the control routes' rules: the caller is named
by `X-Graft-Owner`, one driver per worker, and a take-over with `lease_s` hands back by itself.
"""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Depends, Path, Request
from fastapi.responses import Response

from console.server.auth import owner_of, require_token
from console.server.errors import GUARDED, WITH_BODY, responses
from console.server.routes_episodes import png_bytes
from console.server.routes_runs import manager
from console.server.schemas import ActionBody, TakeOverBody

router = APIRouter(
    prefix="/api/workers",
    tags=["workers"],
    dependencies=[Depends(require_token)],
    responses={**GUARDED, **responses(404, 409)},
)
Worker = Annotated[int, Path(ge=0, le=1023, description="worker index (GET /api/workers)")]


@router.get("", summary="every worker of the live run: episodes, rolling success, policy version, driver")
def workers(request: Request) -> list[dict]:
    return manager(request).workers()


@router.get("/{worker}/metrics", summary="one row per finished episode of this worker")
def worker_metrics(worker: Worker, request: Request) -> list[dict]:
    return manager(request).worker_history(worker)


@router.get(
    "/{worker}/cameras/{view}.png",
    summary="this worker's latest camera image",
    response_class=Response,
    responses={200: {"content": {"image/png": {}}, "description": "the image"}},
)
def camera(worker: Worker, view: str, request: Request) -> Response:
    image = manager(request).worker_camera(worker, view)
    return Response(png_bytes(image), media_type="image/png", headers={"Cache-Control": "no-store"})


@router.post("/{worker}/take-over", summary="the person drives this worker's robot", responses=WITH_BODY)
def take_over(worker: Worker, request: Request, body: TakeOverBody | None = None) -> dict:
    lease = None if body is None else body.lease_s
    return manager(request).worker_control(worker, "take_over", owner_of(request), lease)


@router.post("/{worker}/heartbeat", summary="renew a take-over's lease on this worker")
def heartbeat(worker: Worker, request: Request) -> dict:
    return manager(request).worker_control(worker, "heartbeat", owner_of(request))


@router.post("/{worker}/hand-back", summary="control of this worker returns to the policy")
def hand_back(worker: Worker, request: Request) -> dict:
    return manager(request).worker_control(worker, "hand_back", owner_of(request))


@router.post("/{worker}/action", summary="one normalised delta action for this worker's next step", responses=WITH_BODY)
def action(worker: Worker, body: ActionBody, request: Request) -> dict:
    return manager(request).worker_control(worker, "command", owner_of(request), list(body.action))
