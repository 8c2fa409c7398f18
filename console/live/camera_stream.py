"""Camera images with the policy's attention painted on, computed once per control step for every consumer.

The viser camera panel, the frustum images and the `/ws/cameras` stream all read the same
`OverlayFrame`, so painting costs one pass per step whatever the number of browsers.
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass, field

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
        )
        with self._cond:
            self._latest = overlay
            self.painted += 1
            self._cond.notify_all()
        return overlay

    @property
    def latest(self) -> OverlayFrame | None:
        return self._latest

    def wait(self, after_seq: int, timeout: float) -> OverlayFrame | None:
        with self._cond:
            self._cond.wait_for(lambda: self._latest is not None and self._latest.seq > after_seq, timeout)
            latest = self._latest
        return latest if latest is not None and latest.seq > after_seq else None
