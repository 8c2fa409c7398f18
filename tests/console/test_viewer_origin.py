"""The 3D view's WebSocket refuses pages from other sites (viser itself checks no Origin)."""

from __future__ import annotations

import socket

import pytest
import viser
from websockets.exceptions import ConnectionClosed
from websockets.sync.client import connect

from console.viewer.origin_guard import REFUSED_CLOSE_CODE, guard_origin


@pytest.fixture
def guarded():
    server = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
    server.scene.add_frame("/marker")  # something for the scene to send a connected page
    guard_origin(server)
    yield server
    server.stop()


@pytest.fixture
def port(guarded):
    return guarded.get_port()


def _messages_until_closed(port: int, host: str = "127.0.0.1", **headers) -> tuple[int, int]:
    """(messages received, close code) of one connection to the server on 127.0.0.1 that names `host` in
    its URL (so in its Host header); the code is 0 if it was still open after 3 s."""
    received = 0
    sock = socket.create_connection(("127.0.0.1", port), timeout=10)
    url = f"ws://{host}:{port}"
    with connect(url, sock=sock, subprotocols=[f"viser-v{viser.__version__}"], open_timeout=10, **headers) as ws:
        try:
            while True:
                ws.recv(timeout=3)
                received += 1
        except TimeoutError:
            return received, 0
        except ConnectionClosed as closed:
            return received, closed.rcvd.code


@pytest.mark.slow  # a live run (seconds)
def test_the_own_page_connects_and_gets_the_scene(port):
    received, code = _messages_until_closed(port, origin=f"http://127.0.0.1:{port}")
    assert code == 0 and received > 0
    via_ssh_forward = _messages_until_closed(port, "localhost", origin=f"http://localhost:{port}")
    assert via_ssh_forward[1] == 0 and via_ssh_forward[0] > 0


@pytest.mark.parametrize(
    "headers",
    [
        {"origin": "http://evil.example"},
        {"origin": "http://127.0.0.1:8000"},  # another local port is another site
        {"origin": "null"},
        {"additional_headers": {"Sec-Fetch-Site": "cross-site"}},
        {"host": "rebound.example"},  # a DNS-rebound name: the Host is not a loopback address
        {"additional_headers": {"Host": "127.0.0.1"}},  # two Host headers
    ],
    ids=["other-site", "other-port", "null-origin", "cross-site-fetch", "rebound-host", "two-hosts"],
)
def test_a_page_from_another_site_is_closed_before_any_message(port, headers):
    assert _messages_until_closed(port, **headers) == (0, REFUSED_CLOSE_CODE)


def test_a_refused_page_leaves_no_client_behind_even_if_it_sends_at_once(guarded):
    port = guarded.get_port()
    sock = socket.create_connection(("127.0.0.1", port), timeout=10)
    with connect(
        f"ws://127.0.0.1:{port}", sock=sock, subprotocols=[f"viser-v{viser.__version__}"], origin="http://evil.example"
    ) as ws:
        try:
            ws.send(b"\x00" * 16)  # sent before the close arrives: never read
        except ConnectionClosed:
            pass
        with pytest.raises(ConnectionClosed) as closed:
            while True:
                ws.recv(timeout=10)
    assert closed.value.rcvd.code == REFUSED_CLOSE_CODE
    infra = guarded._websock_server
    assert not infra._live_connections and not infra._client_state_from_id
    assert guarded.get_clients() == {}, "no client handle was made for it"
