"""WebSockets: `/ws` pushes the console state to every browser; `/ws/cameras` pushes the overlaid camera frames.

Both are read-only views of shared state, so a second browser sees exactly what the first does.
"""

from __future__ import annotations

import asyncio
import base64
import io
import json

import numpy as np
from fastapi import APIRouter, WebSocket, WebSocketDisconnect
from PIL import Image

from console.server.auth import websocket_refusal

router = APIRouter()
STATUS_PERIOD_S = 0.5


def jpeg_b64(image: np.ndarray, quality: int = 85) -> str:
    buf = io.BytesIO()
    Image.fromarray(image).save(buf, format="JPEG", quality=quality)
    return base64.b64encode(buf.getvalue()).decode()


def _json_default(value):
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.tolist()
    return str(value)


@router.websocket("/ws")
async def status_stream(websocket: WebSocket) -> None:
    if refusal := await websocket_refusal(websocket):
        await websocket.close(code=refusal[0], reason=refusal[1])
        return
    await websocket.accept()
    manager = websocket.app.state.manager
    try:
        while True:
            status = await asyncio.to_thread(manager.status)
            await websocket.send_text(json.dumps({"type": "status", "status": status}, default=_json_default))
            await asyncio.sleep(STATUS_PERIOD_S)
    except (WebSocketDisconnect, RuntimeError):
        return


@router.websocket("/ws/cameras")
async def camera_stream(websocket: WebSocket) -> None:
    """One JSON message per new frame: {seq, wall_time, attention_kind, views: {view: base64 JPEG}}."""
    if refusal := await websocket_refusal(websocket):
        await websocket.close(code=refusal[0], reason=refusal[1])
        return
    await websocket.accept()
    stream = websocket.app.state.camera_stream
    last = 0
    try:
        while True:
            overlay = await asyncio.to_thread(stream.wait, last, 1.0)
            if overlay is None:
                await websocket.send_text(json.dumps({"type": "idle"}))
                continue
            last = overlay.seq
            views = {v: jpeg_b64(img) for v, img in overlay.images.items()}
            message = {
                "type": "frame",
                "seq": overlay.seq,
                "wall_time": overlay.wall_time,
                "attention_kind": overlay.attention_kind,
                "views": views,
            }
            await websocket.send_text(json.dumps(message))
    except (WebSocketDisconnect, RuntimeError):
        return
