"""Rerun routes: an episode as .rrd, and the bundled Rerun web viewer's static files under /rerun/."""

from __future__ import annotations

import urllib.parse

from fastapi import APIRouter, Depends, HTTPException, Request
from fastapi.responses import FileResponse, RedirectResponse

from console.server import episodes as eps
from console.server.auth import presented_token, require_token
from console.server.rerun_view import VIEWER_FILES, cached_rrd, viewer_assets
from console.server.routes_runs import manager

router = APIRouter(tags=["rerun"], dependencies=[Depends(require_token)])
MEDIA = {".html": "text/html", ".js": "text/javascript", ".wasm": "application/wasm", ".ico": "image/x-icon"}


def _cache(request: Request):
    return manager(request).config.runs_dir / ".cache"


@router.get("/api/runs/{run}/{kind}/{name}/rrd", summary="the episode as a Rerun recording (.rrd)")
def rrd(run: str, kind: str, name: str, request: Request) -> FileResponse:
    path = eps.episode_path(manager(request).run_dir(run), kind, name)
    out = cached_rrd(path, _cache(request) / "rrd")
    return FileResponse(out, media_type="application/octet-stream", filename=f"{name}.rrd")


@router.get("/api/runs/{run}/{kind}/{name}/rerun", summary="open the episode in the bundled Rerun web viewer")
def open_in_rerun(run: str, kind: str, name: str, request: Request) -> RedirectResponse:
    eps.episode_path(manager(request).run_dir(run), kind, name)
    url = f"/api/runs/{run}/{kind}/{name}/rrd"
    token = presented_token(request.headers, request.query_params)
    query = {"url": url + (f"?token={urllib.parse.quote(token)}" if token else "")}
    if token:
        query["token"] = token
    return RedirectResponse("/rerun/index.html?" + urllib.parse.urlencode(query))


@router.get("/rerun/{filename}", summary="the Rerun web viewer's files (bundled with rerun-sdk)")
def viewer_file(filename: str, request: Request) -> FileResponse:
    if filename not in VIEWER_FILES:
        raise HTTPException(404, f"the viewer has no file {filename!r}")
    folder = viewer_assets(_cache(request))
    return FileResponse(folder / filename, media_type=MEDIA.get("." + filename.rsplit(".", 1)[-1]))
