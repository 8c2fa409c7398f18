"""Camera images with the policy's attention painted on, computed once per control step for every consumer.

The viser camera panel, the frustum images and the `/ws/cameras` stream all read the same
`OverlayFrame`, so painting costs one pass per step whatever the number of browsers. The stream's own
painter thread (`start`) paints each new frame of the live run, so the web stream needs no viser view.
"""

from __future__ import annotations

import threading
import time
import traceback
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from console.live.live_env import LiveFrame
from console.live.overlay import paint_attention
from graft_core.runtime.actor import ChunkInfo


@dataclass(frozen=True)
class OverlayFrame:
    seq: int  # the LiveFrame it was painted from
    images: dict[str, np.ndarray]  # view -> uint8 (H, W, 3) with attention
    raw: dict[str, np.ndarray]  # view -> the camera image alone
    attention_kind: str | None  # "anchors", "action tokens (final layer)", or None before the first chunk
    chunk_step: int | None  # env step at which the chunk was sampled
    frame: LiveFrame | None = None  # what was painted: the 3D view moves the scene from it
    wall_time: float = field(default_factory=time.time)


class CameraStream:
    """Paints the newest frame with the newest chunk's attention; anchor toggles are shared by every viewer."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._latest: OverlayFrame | None = None
        self._cond = threading.Condition(self._lock)
        self.enabled: dict[str, np.ndarray] = {}  # view -> (N,) bool
        self.show_attention = True
        self.painted = 0

    def enabled_for(self, view: str, n: int) -> np.ndarray:
        mask = self.enabled.get(view)
        if mask is None or mask.shape != (n,):
            mask = np.ones(n, bool)
            self.enabled[view] = mask
        return mask

    def paint(self, frame: LiveFrame, chunk: ChunkInfo | None) -> OverlayFrame:
        raw = frame.obs["images"]
        images = {}
        for view, image in raw.items():
            attention = None if chunk is None or not self.show_attention else chunk.attention.get(view)
            if attention is None:
                images[view] = image
                continue
            enabled = self.enabled_for(view, attention.shape[0])
            images[view] = paint_attention(image, attention, enabled, anchors=chunk.attention_kind == "anchors")
        overlay = OverlayFrame(
            frame.seq,
            images,
            raw,
            None if chunk is None else chunk.attention_kind,
            None if chunk is None else chunk.step,
            frame,
        )
        with self._cond:
            self._latest = overlay
            self.painted += 1
            self._cond.notify_all()
        return overlay

    def start(self, manager: Any) -> None:
        """Paint every new frame of `manager`'s live run (a RunManager) in this stream's own thread."""
        self._stop = threading.Event()
        self._painter = threading.Thread(target=self._paint_live, args=(manager,), name="graft-painter", daemon=True)
        self._painter.start()

    def stop(self) -> None:
        if getattr(self, "_painter", None) is not None:
            self._stop.set()
            self._painter.join(5)

    def _paint_live(self, manager: Any) -> None:
        live, last_seq = None, 0
        while not self._stop.is_set():
            try:
                if manager.live is not live:
                    live, last_seq = manager.live, 0
                frame = None if live is None else live.wait_frame(last_seq, 0.2)
                if frame is None:
                    if live is None:
                        time.sleep(0.1)
                    continue
                last_seq = frame.seq
                run = manager.run
                self.paint(frame, None if run is None else run.runtime.actor.last_chunk)
            except Exception:  # keep painting: one bad frame must not freeze the views
                traceback.print_exc()
                time.sleep(0.5)

    @property
    def latest(self) -> OverlayFrame | None:
        return self._latest

    def wait(self, after_seq: int, timeout: float) -> OverlayFrame | None:
        with self._cond:
            self._cond.wait_for(lambda: self._latest is not None and self._latest.seq > after_seq, timeout)
            latest = self._latest
        return latest if latest is not None and latest.seq > after_seq else None
