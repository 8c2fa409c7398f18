"""The 3D scene: every visible geom of the simulation (arm links, gripper, objects), the TCP frame, camera frustums.

Nodes are created from the first frame of an episode and afterwards only moved: one position and
orientation update per geom per frame, which is what keeps the stream cheap.
"""

from __future__ import annotations

import re

import numpy as np
import viser

from console.live.live_env import LiveFrame
from console.viewer import geometry
from sim import GeomPose

FRUSTUM_COLOURS = {"side": (40, 120, 240), "wrist": (240, 120, 40)}


def _node_name(index: int, geom: GeomPose) -> str:
    label = re.sub(r"[^A-Za-z0-9_]", "_", geom.name or f"geom{index}")
    body = re.sub(r"[^A-Za-z0-9_]", "_", geom.body or "world")
    return f"/world/{body}/{index:03d}_{label}"


class SceneView:
    """Owns the scene nodes of one viser server and moves them to each new LiveFrame."""

    def __init__(self, server: viser.ViserServer) -> None:
        self.server = server
        self._geoms: list[tuple[int, viser.SceneNodeHandle]] = []  # (index in frame.geoms, node)
        self._signature: tuple | None = None
        self._frustums: dict[str, viser.CameraFrustumHandle] = {}
        self.tcp_frame = server.scene.add_frame("/tcp", axes_length=0.06, axes_radius=0.003, origin_radius=0.006)
        self.target = server.scene.add_icosphere("/tcp_target", radius=0.004, color=(255, 60, 60))
        server.scene.add_grid("/ground", width=1.5, height=1.5, cell_size=0.05, position=(0.4, 0.0, -0.001))
        server.scene.set_up_direction("+z")
        # The default image-based light washes out the pale lab colours; a dimmer one keeps their contrast.
        server.scene.configure_environment_map(environment_intensity=0.4)
        # Look at the workspace from the front-left, about where a person stands at the bench.
        server.initial_camera.position = (0.95, -0.75, 0.6)
        server.initial_camera.look_at = (0.42, 0.0, 0.08)

    def update(self, frame: LiveFrame, images: dict[str, np.ndarray] | None = None) -> None:
        signature = tuple((g.name, g.body, g.kind, g.size) for g in frame.geoms)
        if signature != self._signature:
            self._rebuild(frame.geoms)
            self._signature = signature
        with self.server.atomic():
            for i, handle in self._geoms:
                geom = frame.geoms[i]
                handle.position = geom.pos_world
                handle.wxyz = geom.quat_wxyz
            self.tcp_frame.position = frame.tcp_pos
            self.tcp_frame.wxyz = frame.tcp_quat_wxyz
            self.target.position = frame.target_pos
            for view, pose in frame.cameras.items():
                frustum = self._frustums.get(view)
                if frustum is None:
                    frustum = self.server.scene.add_camera_frustum(
                        f"/cameras/{view}",
                        fov=pose.fovy_rad,
                        aspect=1.0,
                        scale=0.05,
                        thickness=0.002,
                        color=FRUSTUM_COLOURS.get(view, (30, 30, 30)),
                    )
                    self._frustums[view] = frustum
                frustum.position = pose.pos_world
                frustum.wxyz = pose.quat_wxyz
                if images is not None and view in images:
                    frustum.image = images[view]

    def _rebuild(self, geoms: list[GeomPose]) -> None:
        for _, handle in self._geoms:
            handle.remove()
        self._geoms = []
        for i, geom in enumerate(geoms):
            if geom.kind == "plane":
                continue  # the floor: the grid stands in for it and keeps the workspace in view
            name = _node_name(i, geom)
            self._geoms.append((i, self._add(name, geom)))

    def _add(self, name: str, geom: GeomPose) -> viser.SceneNodeHandle:
        scene = self.server.scene
        colour = tuple(int(255 * c) for c in geom.rgba[:3])
        opacity = None if geom.rgba[3] >= 0.999 else float(geom.rgba[3])
        sx, sy, sz = geom.size
        if geom.kind == "box":
            return scene.add_box(name, color=colour, dimensions=(2 * sx, 2 * sy, 2 * sz), opacity=opacity)
        if geom.kind == "sphere":
            vertices, faces = geometry.ellipsoid((sx, sx, sx))
        elif geom.kind == "capsule":
            vertices, faces = geometry.capsule(sx, sy)
        elif geom.kind == "cylinder":
            vertices, faces = geometry.cylinder(sx, sy)
        elif geom.kind == "ellipsoid":
            vertices, faces = geometry.ellipsoid((sx, sy, sz))
        else:  # meshes and height fields are not part of the primitive lab scenes; show where they are
            vertices, faces = geometry.ellipsoid((0.01, 0.01, 0.01))
        return scene.add_mesh_simple(name, vertices, faces, color=colour, opacity=opacity, side="double")
