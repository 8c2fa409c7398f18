"""Assembles a task scene: options, table, lights, the side camera, the arm and the task's objects."""

from __future__ import annotations

import numpy as np

from sim.mjcf import vec
from sim.robot import actuator_xml, arm_xml

TABLE_TOP_Z = 0.0


def look_at_xyaxes(camera_pos: np.ndarray, target: np.ndarray) -> str:
    """MJCF `xyaxes` for a camera at `camera_pos` looking at `target` with the world z axis up."""
    forward = np.asarray(target, dtype=float) - np.asarray(camera_pos, dtype=float)
    forward /= np.linalg.norm(forward)
    right = np.cross(forward, [0.0, 0.0, 1.0])
    right /= np.linalg.norm(right)
    up = np.cross(right, forward)
    return vec(np.concatenate([right, up]))


def scene_xml(
    objects_xml: str,
    tool: str,
    side_camera_pos: np.ndarray,
    side_camera_target: np.ndarray,
    framebuffer_size: tuple[int, int],
    extra_xml: str = "",
) -> str:
    width, height = framebuffer_size
    return f"""
<mujoco model="graft_lab">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="0.002" integrator="implicitfast" cone="elliptic" impratio="10"/>
  <visual>
    <global offwidth="{width}" offheight="{height}"/>
    <!-- Offscreen rendering is software (llvmpipe) and vertex-bound: coarser built-in meshes (20 slices,
         8 stacks instead of 28 and 16; box faces as one quad instead of 4 x 4) cut a render by about half
         and look the same at 128 px. -->
    <quality shadowsize="0" offsamples="0" numslices="20" numstacks="8" numquads="1"/>
    <headlight ambient="0.45 0.45 0.45" diffuse="0.55 0.55 0.55" specular="0.05 0.05 0.05"/>
    <map znear="0.01"/>
  </visual>
  <asset>
    <texture name="sky" type="skybox" builtin="gradient" rgb1="0.78 0.8 0.84" rgb2="0.42 0.44 0.48" width="32"
             height="32"/>
  </asset>
  <default>
    <geom contype="1" conaffinity="3" solref="0.004 1"/>
  </default>
  <worldbody>
    <light name="top" pos="0.4 0 1.2" dir="0 0 -1" directional="true" castshadow="false"
           diffuse="0.35 0.35 0.35"/>
    <!-- The third size is the plane's render grid spacing: 1 m draws 16 quads instead of 6400. -->
    <geom name="floor" type="plane" size="2 2 1" pos="0 0 -0.75" rgba="0.5 0.5 0.52 1"/>
    <geom name="table" type="box" size="0.45 0.5 0.02" pos="0.4 0 {TABLE_TOP_Z - 0.02}"
          rgba="0.86 0.87 0.88 1" friction="0.6 0.005 0.0001"/>
    <camera name="side" pos="{vec(side_camera_pos)}" xyaxes="{look_at_xyaxes(side_camera_pos, side_camera_target)}"
            fovy="42"/>
    {arm_xml(tool)}
    {objects_xml}
  </worldbody>
  <contact>
    <exclude body1="finger_left_body" body2="finger_right_body"/>
  </contact>
  {actuator_xml()}
  {extra_xml}
</mujoco>"""
