"""The 3D view's WebSocket answers only the 3D view's own page.

viser checks no Origin on its WebSocket, so any web site open in a browser on the lab machine could
connect to the loopback port and press the take-over and drive controls. viser 1.1 offers no handshake
hook, so the check runs first among its connection callbacks, before the connection's message loop
starts, and refuses a connection whose handshake fails the dashboard's loopback check (a loopback Host,
an Origin of that very host and port, a same-origin fetch): it closes the connection, drops the client
state viser made for it and raises, so viser's handler ends there: no client handle, no panel, and
nothing the page sent is ever read.
"""

from __future__ import annotations

import logging

import viser

from console.server.auth import loopback_origin_ok

REFUSED_CLOSE_CODE = 4403  # as the dashboard's WebSockets
REFUSED_REASON = "3D view: open it at http://127.0.0.1 or localhost, not from another site"


class RefusedOrigin(Exception):
    """Ends viser's handler for a connection from another site (its log record is dropped)."""


class _QuietRefusals(logging.Filter):
    def filter(self, record: logging.LogRecord) -> bool:
        return not (record.exc_info and isinstance(record.exc_info[1], RefusedOrigin))


def guard_origin(server: viser.ViserServer) -> None:
    """Refuse every WebSocket of `server` whose handshake does not come from a loopback page of its own."""
    infra = server._websock_server  # private: the connections (with their handshake) live only here

    async def check(connection) -> None:
        client_id = connection.client_id
        websocket = infra._live_connections.get(client_id)
        if websocket is None:  # fail closed if viser's internals change
            raise RuntimeError("viser's connection table changed: the 3D view's Origin check cannot run")
        try:
            allowed = loopback_origin_ok(websocket.request.headers)
        except Exception:  # e.g. a repeated Host header, which websockets will not pick one of
            allowed = False
        if allowed:
            return
        # viser's own teardown runs only after its message loop, which this connection never reaches; the
        # client state goes before the close frame, so no one sees the close while the state is still there.
        infra._live_connections.pop(client_id, None)
        infra._client_state_from_id.pop(client_id, None)
        await websocket.close(REFUSED_CLOSE_CODE, REFUSED_REASON)
        raise RefusedOrigin(client_id)

    logging.getLogger("websockets.server").addFilter(_QuietRefusals())
    infra._client_connect_cb.insert(0, check)
