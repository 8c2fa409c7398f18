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
from fastapi.exceptions import RequestValidationError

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
    """The Host names a loopback address, and the request comes from the console's own pages: an Origin,
    when a browser sends one, is this very host and port, and Sec-Fetch-Site (sent by current browsers
    even on a cross-site <img> GET, which carries no Origin) is absent, same-origin or none (typed URL)."""
    host_header = headers.get("host", "")
    host = _hostname(host_header)
    if host is None or not is_loopback(host):
        return False
    if headers.get("sec-fetch-site", "same-origin") not in ("same-origin", "none"):
        return False
    origin = headers.get("origin")
    if origin is None:
        return True
    try:
        return urlsplit(origin).netloc.lower() == host_header.lower()
    except ValueError:
        return False


LOOPBACK_REFUSAL = "this console listens on loopback: open it at http://127.0.0.1 or localhost, not from another site"


def require_token(request: Request) -> None:
    """Without a token: the loopback Host/Origin check (403); with one: the token (401)."""
    settings = request.app.state.settings
    if settings.token is None:
        if not loopback_origin_ok(request.headers):
            # Behind a proxy that rewrites Host, start the console with --token instead.
            raise HTTPException(403, LOOPBACK_REFUSAL)
    elif not token_ok(settings.token, presented_token(request.headers, request.query_params)):
        raise HTTPException(401, "this console needs its access token (printed at start): send it as a Bearer token")


async def websocket_refusal(websocket: WebSocket) -> tuple[int, str] | None:
    """(close code, reason) when this WebSocket may not open, else None; the same checks as require_token."""
    expected = websocket.app.state.settings.token
    if expected is None:
        if loopback_origin_ok(websocket.headers):
            return None
        return 4403, "loopback console: open it from 127.0.0.1 or localhost"
    if token_ok(expected, presented_token(websocket.headers, websocket.query_params)):
        return None
    return 4401, "token required"


def owner_of(request: Request) -> str:
    """Who is asking: the `X-Graft-Owner` header (one per browser tab), else "api"."""
    owner = request.headers.get("x-graft-owner", "api")
    if not OWNER.fullmatch(owner):
        # In the validation shape every 422 of the API has.
        error = {"loc": ("header", "x-graft-owner"), "msg": "X-Graft-Owner: 1-64 letters, digits or _ . : -"}
        raise RequestValidationError([{**error, "type": "value_error"}])
    return owner
