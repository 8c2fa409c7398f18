"""The 3D view's WebSocket answers only the 3D view's own page.

viser checks no Origin on its WebSocket, so any web site open in a browser on the lab machine could
connect to the loopback port and press the take-over and drive controls. viser 1.1 offers no handshake
hook, so the check runs first among its connection callbacks, before any of the connection's messages
is read (viser builds a client's handle and its panels only on the client's first message), and closes
a connection whose handshake fails the dashboard's loopback check: a loopback Host, an Origin of that
very host and port, a same-origin fetch.
"""

from __future__ import annotations

import viser

from console.server.auth import loopback_origin_ok

REFUSED_CLOSE_CODE = 4403  # as the dashboard's WebSockets
REFUSED_REASON = "3D view: open it at http://127.0.0.1 or localhost, not from another site"


def guard_origin(server: viser.ViserServer) -> None:
    """Close every WebSocket of `server` whose handshake does not come from a loopback page of its own."""
    infra = server._websock_server  # private: the connections (with their handshake) live only here

    async def check(connection) -> None:
        websocket = infra._live_connections.get(connection.client_id)
        if websocket is None:  # fail closed if viser's internals change
            raise RuntimeError("viser's connection table changed: the 3D view's Origin check cannot run")
        try:
            allowed = loopback_origin_ok(websocket.request.headers)
        except Exception:  # e.g. a repeated Host header, which websockets will not pick one of
            allowed = False
        if not allowed:
            await websocket.close(REFUSED_CLOSE_CODE, REFUSED_REASON)

    infra._client_connect_cb.insert(0, check)
