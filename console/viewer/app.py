"""The console's viser front end: one server, the scene, the panels, and the thread that feeds them.

The feeder thread waits for each newly painted control-step frame (CameraStream paints it, for the web
stream too), moves the scene nodes and the camera images; curves and status refresh once a second. It never
touches the simulation: everything comes from the LiveEnv snapshot.
"""

from __future__ import annotations

import threading
import time
import traceback

import viser

from console.live.camera_stream import CameraStream
from console.live.run_manager import RunManager
from console.viewer.camera_panel import CameraPanel, populate_camera_panel
from console.viewer.curves_panel import populate_curves_panel
from console.viewer.intervention_panel import InterventionPanel, populate_intervention_panel
from console.viewer.origin_guard import guard_origin
from console.viewer.scene import SceneView
from console.viewer.status_panel import populate_status_panel

SLOW_PERIOD_S = 1.0  # curves and status
FRUSTUM_IMAGE_EVERY = 2  # frames between frustum image updates (the panel images update every frame)


class ConsoleViewer:
    def __init__(
        self, manager: RunManager, host: str, port: int, dashboard_url: str, stream: CameraStream | None = None
    ) -> None:
        self.manager = manager
        self.stream = stream or CameraStream()
        self.server = viser.ViserServer(host=host, port=port, label="GRAFT console", verbose=False)
        guard_origin(self.server)
        self.server.gui.configure_theme(control_width="large", dark_mode=False)
        self.status = populate_status_panel(self.server, dashboard_url)
        self.scene = SceneView(self.server)
        self.cameras: CameraPanel | None = None
        self.curves = populate_curves_panel(self.server)
        self.panels: dict[int, InterventionPanel] = {}
        self.server.on_client_connect(self._connect)
        self.server.on_client_disconnect(self._disconnect)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._feed, name="graft-viewer", daemon=True)
        manager.listeners.append(self._on_event)

    @property
    def port(self) -> int:
        return self.server.get_port()

    def start(self) -> None:
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(5)
        self.server.stop()

    def _connect(self, client: viser.ClientHandle) -> None:
        self.panels[client.client_id] = populate_intervention_panel(client, self.manager)
        self.panels[client.client_id].refresh()

    def _disconnect(self, client: viser.ClientHandle) -> None:
        panel = self.panels.pop(client.client_id, None)
        # A driver who closes the tab must not leave the robot held: control returns to the policy.
        if panel is not None and self.manager.driver()["owner"] == panel.owner:
            try:
                self.manager.hand_back(panel.owner)
            except Exception:
                traceback.print_exc()

    def _on_event(self, event: str) -> None:
        if event in ("driver", "state"):
            for panel in list(self.panels.values()):
                panel.refresh()

    def _feed(self) -> None:
        live, last_seq, last_slow, frames = None, 0, 0.0, 0
        while not self._stop.is_set():
            try:
                if self.manager.live is not live:
                    live, last_seq = self.manager.live, 0
                overlay = None if live is None else self.stream.wait(last_seq, 0.2)
                if overlay is None and live is None:
                    time.sleep(0.1)
                if overlay is not None and overlay.frame is not None:
                    last_seq = overlay.seq
                    frames += 1
                    self._show(overlay, frames)
                if time.monotonic() - last_slow >= SLOW_PERIOD_S:
                    last_slow = time.monotonic()
                    status = self.manager.status()
                    self.status.update(status)
                    self.curves.update(status, self.manager.history())
                    for panel in list(self.panels.values()):
                        panel.refresh()
            except Exception:  # keep feeding: one bad frame must not freeze the view
                traceback.print_exc()
                time.sleep(0.5)

    def _show(self, overlay, frames: int) -> None:
        run, frame = self.manager.run, overlay.frame
        chunk = None if run is None else run.runtime.actor.last_chunk
        if self.cameras is None:
            views = tuple(overlay.images)
            size = next(iter(overlay.images.values())).shape[0]
            self.cameras = populate_camera_panel(self.server, self.stream, views, size)
        counts = {} if chunk is None else {v: a.shape[0] for v, a in chunk.attention.items()}
        self.cameras.update(overlay, counts)
        self.scene.update(frame, overlay.images if frames % FRUSTUM_IMAGE_EVERY == 0 else None)
        for panel in list(self.panels.values()):
            panel.follow(frame)
