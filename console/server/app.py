"""The console's FastAPI application: REST and WebSocket routes, token auth, static pages, viser in its lifespan."""

from __future__ import annotations

from contextlib import asynccontextmanager

from fastapi import FastAPI
from fastapi.responses import RedirectResponse
from fastapi.staticfiles import StaticFiles

from console.live.camera_stream import CameraStream
from console.live.run_manager import RunManager
from console.server import (
    errors,
    routes_control,
    routes_episodes,
    routes_masks,
    routes_rerun,
    routes_runs,
    routes_workers,
    streams,
)
from console.server.episodes import EpisodeCache
from console.server.limits import BodySizeLimit
from console.server.settings import ServerSettings


def create_app(manager: RunManager, settings: ServerSettings, with_viewer: bool = True) -> FastAPI:
    """The app; with `with_viewer` its lifespan starts the viser server (always bound to 127.0.0.1)."""
    stream = CameraStream()
    viser_url = f"http://127.0.0.1:{settings.viser_port}/"

    @asynccontextmanager
    async def lifespan(app: FastAPI):
        viewer = None
        stream.start(manager)
        if with_viewer:
            from console.viewer.app import ConsoleViewer

            dashboard = f"http://{settings.host}:{settings.port}/"
            viewer = ConsoleViewer(manager, "127.0.0.1", settings.viser_port, dashboard, stream)
            viewer.start()
            app.state.viewer = viewer
        try:
            yield
        finally:
            if manager.state in ("starting", "running", "paused"):
                manager.stop(wait=30)
            if viewer is not None:
                viewer.stop()
            stream.stop()

    app = FastAPI(
        title="GRAFT lab console",
        description="Supervise online adaptation of a VLA policy: runs, interventions, masks and episode logs.",
        version="1",
        lifespan=lifespan,
    )
    app.state.manager, app.state.settings = manager, settings
    app.state.camera_stream, app.state.episode_cache = stream, EpisodeCache()
    app.state.viser_url, app.state.viewer = viser_url, None
    app.add_middleware(BodySizeLimit, max_bytes=settings.max_upload_bytes)

    errors.install(app)  # every refusal with the body its route documents

    for module in (routes_runs, routes_control, routes_workers, routes_episodes, routes_masks, routes_rerun, streams):
        app.include_router(module.router)

    @app.get("/", include_in_schema=False)
    def index() -> RedirectResponse:
        return RedirectResponse("/index.html")

    @app.get("/api/health", tags=["runs"], summary="liveness; needs no token")
    def health() -> dict:
        return {"ok": True, "token_required": settings.token is not None}

    app.mount("/", StaticFiles(directory=settings.web_dir, html=True), name="web")
    return app
