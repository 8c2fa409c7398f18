"""Run routes: options, status, list, start, pause, resume, stop, metrics history."""

from __future__ import annotations

from fastapi import APIRouter, Depends, Request

import sim
from console.live.run_manager import RunManager, StartRequest
from console.server.auth import require_token
from console.server.errors import GUARDED, WITH_BODY, responses
from console.server.schemas import StartBody
from graft_core.config import METHODS

router = APIRouter(prefix="/api", tags=["runs"], dependencies=[Depends(require_token)], responses=GUARDED)
CONFLICT = responses(409)


def manager(request: Request) -> RunManager:
    return request.app.state.manager


@router.get("/options", summary="tasks, methods and defaults a run can be started with")
def options(request: Request) -> dict:
    return {
        "tasks": sorted(sim.TASKS),
        "methods": list(METHODS),
        "defaults": StartBody().model_dump(),
        "viser_url": request.app.state.viser_url,
    }


@router.get("/status", summary="the live run's state, metrics, learner and control figures")
def status(request: Request) -> dict:
    return manager(request).status()


@router.get("/runs", summary="every run under the runs folder")
def runs(request: Request) -> list[dict]:
    return manager(request).list_runs()


@router.post(
    "/runs",
    summary="start a run (task, method, budget); resumes a run of the same name and settings",
    responses={**WITH_BODY, **responses(409, 503)},
)
def start(body: StartBody, request: Request) -> dict:
    return manager(request).start(StartRequest(**body.model_dump()))


@router.post("/run/pause", summary="pause the control loop and the learner", responses=CONFLICT)
def pause(request: Request) -> dict:
    return manager(request).pause()


@router.post("/run/resume", summary="resume a paused run", responses=CONFLICT)
def resume(request: Request) -> dict:
    return manager(request).resume()


@router.post("/run/stop", summary="stop the live run (the running episode is discarded)", responses=CONFLICT)
def stop(request: Request) -> dict:
    return manager(request).stop()


@router.get("/metrics", summary="one row per finished episode of the live run (rolling figures, learner stats)")
def metrics(request: Request) -> list[dict]:
    return manager(request).history()
