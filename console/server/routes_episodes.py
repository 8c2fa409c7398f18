"""Episode log routes: list a run's episodes or demonstrations, download an MCAP, browse frames as PNG."""

from __future__ import annotations

import io

import numpy as np
from fastapi import APIRouter, Depends, HTTPException, Request
from fastapi.responses import FileResponse, Response
from PIL import Image

from console.server import episodes as eps
from console.server.auth import require_token
from console.server.errors import GUARDED, responses
from console.server.routes_runs import manager
from console.server.schemas import EpisodeKind, RunName

router = APIRouter(
    prefix="/api/runs/{run}",
    tags=["episodes"],
    dependencies=[Depends(require_token)],
    responses={**GUARDED, **responses(404)},
)
BINARY = {"content": {"application/octet-stream": {}}, "description": "the file"}


def png_bytes(image: np.ndarray) -> bytes:
    buf = io.BytesIO()
    Image.fromarray(image).save(buf, format="PNG", compress_level=1)
    return buf.getvalue()


def loaded(request: Request, run: str, kind: str, name: str):
    path = eps.episode_path(manager(request).run_dir(run), kind, name)
    return path, request.app.state.episode_cache.get(path)


@router.get("/{kind}", summary="episodes (kind=episodes) or demonstrations (kind=demos) with outcome and interventions")
def list_episodes(run: RunName, kind: EpisodeKind, request: Request) -> dict:
    rows, errors = eps.summaries(manager(request).run_dir(run), kind)
    return {"run": run, "kind": kind, "episodes": rows, "unreadable": errors}


@router.get(
    "/{kind}/{name}/mcap",
    summary="download the episode's MCAP log (opens in Foxglove)",
    response_class=FileResponse,
    responses={200: BINARY},
)
def download(run: RunName, kind: EpisodeKind, name: str, request: Request) -> FileResponse:
    path = eps.episode_path(manager(request).run_dir(run), kind, name)
    return FileResponse(path, media_type="application/octet-stream", filename=path.name)


@router.get("/{kind}/{name}", summary="one episode: length, views, per-step actions, interventions and rewards")
def episode(run: RunName, kind: EpisodeKind, name: str, request: Request) -> dict:
    path, ep = loaded(request, run, kind, name)
    record = ep.record
    shape = eps.mask_shape(manager(request).run_dir(run), list(ep.meta["views"]))
    return {
        "name": name,
        "episode_id": record.episode_id,
        "length": int(record.actions.shape[0]),
        "frames": len(record.observations),
        "views": list(ep.meta["views"]),
        "image_size": int(record.observations[0]["images"][ep.meta["views"][0]].shape[0]),
        "patch_size": shape.patch_size,
        "grid": shape.grid,
        "max_proposals": shape.proposals,
        "success": record.success,
        "interventions": record.interventions.astype(int).tolist(),
        "actions": record.actions.round(4).tolist(),
        "rewards": record.rewards.tolist(),
        "proposal_frames": sorted(record.proposals),
        "meta": {k: v for k, v in ep.meta.items() if isinstance(v, (str, int, float, bool, type(None)))},
    }


@router.get(
    "/{kind}/{name}/frames/{t}/{view}.png",
    summary="camera image of observation s_t",
    response_class=Response,
    responses={200: {"content": {"image/png": {}}, "description": "the image"}},
)
def frame(run: RunName, kind: EpisodeKind, name: str, t: int, view: str, request: Request) -> Response:
    _, ep = loaded(request, run, kind, name)
    observations = ep.record.observations
    if not 0 <= t < len(observations):
        raise HTTPException(404, f"frame {t} is outside 0..{len(observations) - 1}")
    if view not in observations[t]["images"]:
        raise HTTPException(404, f"unknown view {view!r}; expected one of {sorted(observations[t]['images'])}")
    return Response(
        png_bytes(observations[t]["images"][view]), media_type="image/png", headers={"Cache-Control": "max-age=3600"}
    )
