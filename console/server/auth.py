"""Token check for every route that controls the robot or reads data, when the console serves other hosts.

The token may come as `Authorization: Bearer <token>`, an `X-Graft-Token` header, or a `token` query
parameter (downloads, WebSockets and the Rerun viewer's file URL cannot set headers).
"""

from __future__ import annotations

import re
import secrets

from fastapi import HTTPException, Request, WebSocket

OWNER = re.compile(r"^[A-Za-z0-9_.:-]{1,64}$")


def presented_token(headers, query) -> str | None:
    auth = headers.get("authorization", "")
    if auth.lower().startswith("bearer "):
        return auth[7:].strip()
    return headers.get("x-graft-token") or query.get("token")


def token_ok(expected: str | None, presented: str | None) -> bool:
    if expected is None:
        return True
    return presented is not None and secrets.compare_digest(expected.encode(), presented.encode())


def require_token(request: Request) -> None:
    expected = request.app.state.settings.token
    if not token_ok(expected, presented_token(request.headers, request.query_params)):
        raise HTTPException(401, "this console needs its access token (printed at start): send it as a Bearer token")


async def websocket_token_ok(websocket: WebSocket) -> bool:
    expected = websocket.app.state.settings.token
    return token_ok(expected, presented_token(websocket.headers, websocket.query_params))


def owner_of(request: Request) -> str:
    """Who is asking: the `X-Graft-Owner` header (one per browser tab), else "api"."""
    owner = request.headers.get("x-graft-owner", "api")
    if not OWNER.match(owner):
        raise HTTPException(422, "X-Graft-Owner: 1-64 letters, digits or _ . : -")
    return owner
