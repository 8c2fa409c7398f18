"""Camera panel: both live camera images with the attention overlay, and a toggle per anchor per view."""

from __future__ import annotations

import numpy as np
import viser

from console.live.camera_stream import CameraStream, OverlayFrame
from console.live.overlay import anchor_colour_hex

DISPLAY_SIZE = 256  # px: small camera images are enlarged (nearest) so patches stay crisp in the panel


class CameraPanel:
    def __init__(self, server: viser.ViserServer, stream: CameraStream, views: tuple[str, ...], image_size: int):
        self.server, self.stream, self.views = server, stream, views
        self.scale = max(1, DISPLAY_SIZE // image_size)
        blank = np.zeros((image_size * self.scale, image_size * self.scale, 3), np.uint8)
        self.images: dict[str, viser.GuiImageHandle] = {}
        self._toggles: dict[str, list[viser.GuiCheckboxHandle]] = {}
        with server.gui.add_folder("Cameras and attention", order=10):
            self.kind = server.gui.add_markdown("Attention: *waiting for the first chunk*")
            show = server.gui.add_checkbox("Paint attention", True, hint="overlay the attention the policy just used")

            @show.on_update
            def _(_: viser.GuiEvent) -> None:
                stream.show_attention = show.value

            for view in views:
                self.images[view] = server.gui.add_image(blank, label=f"{view} camera", format="jpeg", jpeg_quality=85)
            self._toggle_folder = server.gui.add_folder("Anchors shown", expand_by_default=False)
        self._anchor_count: int | None = None

    def _ensure_toggles(self, count: int, anchors: bool) -> None:
        if self._anchor_count == count:
            return
        self._anchor_count = count
        for toggles in self._toggles.values():
            for t in toggles:
                t.remove()
        self._toggles = {}
        with self._toggle_folder:
            for view in self.views:
                toggles = []
                for n in range(count):
                    label = f"{view} anchor {n}" if anchors else f"{view} action tokens"
                    hint = f"colour {anchor_colour_hex(n)}" if anchors else "final-layer attention of the action tokens"
                    box = self.server.gui.add_checkbox(label, True, hint=hint)
                    box.on_update(self._toggled(view, n, box))
                    toggles.append(box)
                self._toggles[view] = toggles

    def _toggled(self, view: str, n: int, box: viser.GuiCheckboxHandle):
        def handler(_: viser.GuiEvent) -> None:
            self.stream.enabled_for(view, self._anchor_count or 1)[n] = box.value

        return handler

    def update(self, overlay: OverlayFrame, counts: dict[str, int]) -> None:
        if overlay.attention_kind is not None and counts:
            anchors = overlay.attention_kind == "anchors"
            self._ensure_toggles(max(counts.values()), anchors)
            swatches = (
                " ".join(
                    f"<span style='color:{anchor_colour_hex(n)}'>&#9632;{n}</span>" for n in range(max(counts.values()))
                )
                if anchors
                else ""
            )
            text = f"Attention: **{overlay.attention_kind}** (chunk from step {overlay.chunk_step}) {swatches}"
            if self.kind.content != text:
                self.kind.content = text
        for view, handle in self.images.items():
            if view in overlay.images:
                image = overlay.images[view]
                handle.image = image.repeat(self.scale, 0).repeat(self.scale, 1) if self.scale > 1 else image


def populate_camera_panel(
    server: viser.ViserServer, stream: CameraStream, views: tuple[str, ...], image_size: int
) -> CameraPanel:
    return CameraPanel(server, stream, views, image_size)
