"""The web camera stream paints and serves the live run's frames by itself, with no viser view running."""

from __future__ import annotations

import base64
import io
import json

from PIL import Image

from tests.console.helpers import LOOPBACK


def test_the_camera_stream_serves_painted_frames_without_the_3d_view(live):
    client, manager = live  # the app was made with_viewer=False
    assert client.app.state.viewer is None
    with client.websocket_connect(LOOPBACK.replace("http", "ws") + "/ws/cameras", headers={"Origin": LOOPBACK}) as ws:
        message = {"type": "idle"}
        for _ in range(20):
            message = json.loads(ws.receive_text())
            if message["type"] == "frame":
                break
    assert message["type"] == "frame", "no frame reached the web stream"
    assert sorted(message["views"]) == sorted(manager.run.config.model.prefix.views)
    size = manager.run.config.model.prefix.image_size
    for encoded in message["views"].values():
        image = Image.open(io.BytesIO(base64.b64decode(encoded)))
        assert image.size == (size, size)
    assert client.app.state.camera_stream.painted > 0
