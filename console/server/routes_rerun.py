"""Rerun routes: an episode as .rrd, and the bundled Rerun web viewer's static files under /rerun/."""

from __future__ import annotations

import urllib.parse

from fastapi import APIRouter, Depends, HTTPException, Request
from fastapi.responses import FileResponse, RedirectResponse

from console.server import episodes as eps
from console.server.auth import presented_token, require_token
from console.server.errors import GUARDED as REFUSALS
from console.server.errors import responses
from console.server.rerun_view import VIEWER_FILES, cached_rrd, viewer_assets
from console.server.routes_runs import manager
from console.server.schemas import EpisodeKind, RunName

router = APIRouter(tags=["rerun"], responses=responses(404))
GUARDED = [Depends(require_token)]
MEDIA = {".html": "text/html", ".js": "text/javascript", ".wasm": "application/wasm", ".ico": "image/x-icon"}
# The web viewer opens a recording from a URL only when it is absolute and its path ends in `.rrd`
# (anything else is "Failed to parse URL", or fetched from a host named after the path's first segment).
RECORDING = "recording.rrd"


def _cache(request: Request):
    return manager(request).config.runs_dir / ".cache"


RECORDING_FILE = {200: {"content": {"application/octet-stream": {}}, "description": "the recording"}, **REFUSALS}


@router.get(
    f"/api/runs/{{run}}/{{kind}}/{{name}}/{RECORDING}",
    summary="the episode as a Rerun recording (.rrd)",
    dependencies=GUARDED,
    response_class=FileResponse,
    responses=RECORDING_FILE,
)
@router.get(
    "/api/runs/{run}/{kind}/{name}/rrd",
    summary="the episode as a Rerun recording, to download",
    dependencies=GUARDED,
    response_class=FileResponse,
    responses=RECORDING_FILE,
)
def rrd(run: RunName, kind: EpisodeKind, name: str, request: Request) -> FileResponse:
    path = eps.episode_path(manager(request).run_dir(run), kind, name)
    out = cached_rrd(path, _cache(request) / "rrd")
    return FileResponse(out, media_type="application/octet-stream", filename=f"{name}.rrd")


@router.get(
    "/api/runs/{run}/{kind}/{name}/rerun",
    summary="open the episode in the bundled Rerun web viewer",
    dependencies=GUARDED,
    response_class=RedirectResponse,
    status_code=307,
    responses={307: {"description": "to the viewer, with the recording's URL"}, **REFUSALS},
)
def open_in_rerun(run: RunName, kind: EpisodeKind, name: str, request: Request) -> RedirectResponse:
    eps.episode_path(manager(request).run_dir(run), kind, name)
    quote = urllib.parse.quote
    # The address the browser used (its Host), so the viewer fetches the recording from where it came.
    url = f"{str(request.base_url).rstrip('/')}/api/runs/{quote(run)}/{quote(kind)}/{quote(name)}/{RECORDING}"
    token = presented_token(request.headers, request.query_params)
    if token:
        url += "?" + urllib.parse.urlencode({"token": token})
    return RedirectResponse("/rerun/index.html?" + urllib.parse.urlencode({"url": url}))


@router.get(
    "/rerun/{filename}",
    summary="the Rerun web viewer's files (bundled with rerun-sdk; open, as the pages)",
    response_class=FileResponse,
    responses={
        200: {"content": {"text/html": {}, "text/javascript": {}, "application/wasm": {}}, "description": "a file"}
    },
)
def viewer_file(filename: str, request: Request) -> FileResponse:
    # The page loads its script and Wasm by relative URLs, which cannot carry the token; they hold no data.
    if filename not in VIEWER_FILES:
        raise HTTPException(404, f"the viewer has no file {filename!r}")
    folder = viewer_assets(_cache(request))
    return FileResponse(folder / filename, media_type=MEDIA.get("." + filename.rsplit(".", 1)[-1]))
