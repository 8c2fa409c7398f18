"""Guards for every route that controls the robot or reads data.

When the console serves other hosts it needs its token, which may come as `Authorization: Bearer <token>`,
an `X-Graft-Token` header, or a `token` query parameter (downloads, WebSockets and the Rerun viewer's file
URL cannot set headers). When it listens on loopback without a token, a request must also name a loopback
host and come from a loopback page: otherwise any web site open in the same browser could drive the robot
(a cross-site form post, or a DNS-rebound name that resolves to 127.0.0.1).
"""

from __future__ import annotations

import re
import secrets
from urllib.parse import urlsplit

from fastapi import HTTPException, Request, WebSocket

from console.server.settings import is_loopback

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


def _hostname(value: str) -> str | None:
    try:
        return urlsplit(value if "//" in value else f"//{value}").hostname
    except ValueError:
        return None


def loopback_origin_ok(headers) -> bool:
    """The Host names a loopback address, and the Origin (sent by browsers on cross-origin and unsafe
    requests) is absent or a loopback page."""
    host = _hostname(headers.get("host", ""))
    if host is None or not is_loopback(host):
        return False
    origin = headers.get("origin")
    if origin is None:
        return True
    origin_host = _hostname(origin)
    return origin_host is not None and is_loopback(origin_host)


def request_allowed(expected: str | None, headers, query) -> bool:
    if expected is None:
        return loopback_origin_ok(headers)
    return token_ok(expected, presented_token(headers, query))


def require_token(request: Request) -> None:
    settings = request.app.state.settings
    if settings.token is None and not loopback_origin_ok(request.headers):
        raise HTTPException(
            403, "this console listens on loopback: open it at http://127.0.0.1 or localhost, not from another site"
        )
    if not request_allowed(settings.token, request.headers, request.query_params):
        raise HTTPException(401, "this console needs its access token (printed at start): send it as a Bearer token")


async def websocket_token_ok(websocket: WebSocket) -> bool:
    expected = websocket.app.state.settings.token
    return request_allowed(expected, websocket.headers, websocket.query_params)


def owner_of(request: Request) -> str:
    """Who is asking: the `X-Graft-Owner` header (one per browser tab), else "api"."""
    owner = request.headers.get("x-graft-owner", "api")
    if not OWNER.match(owner):
        raise HTTPException(422, "X-Graft-Owner: 1-64 letters, digits or _ . : -")
    return owner
