"""Error bodies of the console API, as its OpenAPI schema documents them.

Every refusal is JSON. A 422 (the request is malformed or its values are out of range) always has
FastAPI's validation shape, `{"detail": [{"loc": [...], "msg": "...", "type": "..."}]}`, whether
pydantic or a handler found the fault; every other refusal (400, 401, 403, 404, 409, 413, 503) is
`{"detail": "what is wrong"}`. Routes list the refusals they can answer with `responses=`, built here.
A 405 names, in `Allow`, every method the path has.
"""

from __future__ import annotations

from fastapi import FastAPI, Request
from fastapi.exception_handlers import http_exception_handler
from fastapi.responses import JSONResponse
from pydantic import BaseModel, Field
from starlette.exceptions import HTTPException as StarletteHTTPException
from starlette.routing import compile_path

from console.live.run_manager import RunError
from console.server.episodes import NotFound
from graft_core.episode_log import EpisodeLogError


class ErrorMessage(BaseModel):
    detail: str = Field(..., description="what is wrong, in words")


class ValidationItem(BaseModel):
    loc: list[str | int] = Field(..., description="where: body, path, query or header, then the field")
    msg: str
    type: str


class ValidationErrors(BaseModel):
    detail: list[ValidationItem]


DESCRIPTIONS = {
    400: "the body could not be read (not JSON text)",
    401: "this console needs its access token",
    403: "a loopback console refuses requests that do not come from its own page",
    404: "no such run, episode kind, episode, frame, view or file",
    409: "the request conflicts with the console's state (no live run, someone else drives, a stale revision)",
    413: "the request body is over the size limit",
    422: "the request is malformed or a value is out of range",
    503: "the console cannot start a run (no pretrained prior)",
}


def responses(*codes: int) -> dict[int | str, dict]:
    """OpenAPI `responses=` for these refusal codes."""
    return {
        code: {"model": ValidationErrors if code == 422 else ErrorMessage, "description": DESCRIPTIONS[code]}
        for code in codes
    }


GUARDED = responses(401, 403, 422)  # every route behind require_token (422: a malformed X-Graft-Owner, too)
WITH_BODY = responses(400, 413)  # routes that read a JSON body


def invalid(message: str, loc: list[str | int], kind: str = "value_error") -> dict:
    """A 422 body in the validation shape."""
    return {"detail": [{"loc": loc, "msg": message, "type": kind}]}


def _loc(request: Request) -> list[str | int]:
    return ["body"] if request.method in ("POST", "PUT", "PATCH") else ["path"]


def _allowed_methods(request: Request) -> set[str]:
    """Every method the API documents for this path (empty when it documents none), HEAD with GET."""
    app = request.app
    table = getattr(app.state, "allowed_methods", None)
    if table is None:
        table = [
            (compile_path(path)[0], {method.upper() for method in ops})
            for path, ops in app.openapi().get("paths", {}).items()
        ]
        app.state.allowed_methods = table
    methods: set[str] = set()
    for regex, path_methods in table:
        if regex.match(request.url.path):
            methods |= path_methods
    return methods | ({"HEAD"} if "GET" in methods else set())


def install(app: FastAPI) -> None:
    """The exception handlers that give every refusal its documented body."""

    @app.exception_handler(RunError)
    async def _run_error(request: Request, err: RunError) -> JSONResponse:
        if err.status == 422:
            return JSONResponse(invalid(str(err), _loc(request)), status_code=422)
        return JSONResponse({"detail": str(err)}, status_code=err.status)

    @app.exception_handler(NotFound)
    async def _not_found(_: Request, err: NotFound) -> JSONResponse:
        return JSONResponse({"detail": str(err)}, status_code=404)

    @app.exception_handler(EpisodeLogError)
    async def _bad_log(_: Request, err: EpisodeLogError) -> JSONResponse:
        return JSONResponse(invalid(f"unreadable episode log: {err.reason}", ["path", "name"]), status_code=422)

    @app.exception_handler(StarletteHTTPException)
    async def _http(request: Request, err: StarletteHTTPException) -> JSONResponse:
        if err.status_code == 422 and isinstance(err.detail, str):
            return JSONResponse(invalid(err.detail, _loc(request)), status_code=422, headers=err.headers)
        if err.status_code in (404, 405):
            # A path the API routes, but not for this method: the static files' mount at "/" answers
            # for it (404 to a GET, 405 naming only its own GET and HEAD to the rest) unless told here.
            methods = _allowed_methods(request)
            if methods and request.method not in methods:
                headers = {**(err.headers or {}), "Allow": ", ".join(sorted(methods))}
                return JSONResponse({"detail": "Method Not Allowed"}, status_code=405, headers=headers)
        return await http_exception_handler(request, err)
