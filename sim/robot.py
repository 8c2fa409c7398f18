"""The 6-DoF primitive arm with a parallel-jaw gripper (MJCF) and its IK tracking controller."""

from __future__ import annotations

import functools
from dataclasses import dataclass

import mink
import mujoco
import numpy as np

from sim.mjcf import geom
from sim.rotations import quat_from_matrix

ARM_JOINTS = ("j1", "j2", "j3", "j4", "j5", "j6")
FINGER_JOINTS = ("finger_left", "finger_right")
FINGER_TRAVEL = 0.04  # m per finger: the jaw opens from 0 to 80 mm
FINGER_SPEED_PER_STEP = 0.01  # m per finger per control step (0.1 m/s): a full close takes 4 steps
TCP_SITE = "tcp"
# Tool pointing straight down: a half-turn about the world y axis (about x drives j6 onto its limit).
DOWN_QUAT_WXYZ = np.array([0.0, 0.0, 1.0, 0.0])
HOME_TCP_POS = np.array([0.42, 0.0, 0.22])

# Collision bits. Arm geoms (2) touch the world and objects (1) but not each other. Racked pipette tips
# (contype 4, conaffinity 2) touch only the arm; the nozzle (contype 8) shares no bit with them, so it can
# enter a tip and the task decides what happens.
ARM_CLASS = 'contype="2" conaffinity="1"'
# Pads grip with friction 1.5, condim 4, under the elliptic cone with impratio 10 (see the scene
# options): the setting that held a 12 mm tube without slip.
PAD_ATTRS = dict(contype="2", conaffinity="1", condim="4", friction="1.5 0.005 0.0001", rgba="0.25 0.25 0.28 1")

TOOLS = ("gripper", "pipette", "pipette_tip")
# TCP height in the hand frame for each tool: between the fingertips, the nozzle end, the tip end.
TCP_Z = {"gripper": 0.072, "pipette": 0.112, "pipette_tip": 0.152}
PIPETTE_BARREL_RADIUS = 0.0075


def _pipette_xml(tool: str) -> str:
    parts = [
        '<body name="pipette" pos="0 0 0">',
        geom(
            "pipette_barrel",
            "cylinder",
            (PIPETTE_BARREL_RADIUS, 0.055),
            (0, 0, 0.035),
            contype="2",
            conaffinity="1",
            rgba="0.92 0.92 0.95 1",
            mass="0.02",
        ),
        geom(
            "pipette_plunger",
            "cylinder",
            (0.004, 0.01),
            (0, 0, -0.03),
            contype="0",
            conaffinity="0",
            rgba="0.2 0.45 0.85 1",
            mass="0.002",
        ),
        # The nozzle collides with racks and walls but never with racked tips (see the collision bits).
        geom(
            "pipette_nozzle",
            "cylinder",
            (0.0032, 0.011),
            (0, 0, 0.101),
            contype="8",
            conaffinity="1",
            rgba="0.75 0.75 0.8 1",
            mass="0.002",
        ),
    ]
    if tool == "pipette_tip":
        parts += [
            geom(
                "held_tip_collar",
                "cylinder",
                (0.0045, 0.006),
                (0, 0, 0.108),
                contype="2",
                conaffinity="1",
                rgba="0.85 0.9 1.0 0.9",
                mass="0.001",
            ),
            geom(
                "held_tip_body",
                "cylinder",
                (0.002, 0.019),
                (0, 0, 0.133),
                contype="2",
                conaffinity="1",
                rgba="0.85 0.9 1.0 0.9",
                mass="0.001",
            ),
            geom(
                "held_tip_liquid",
                "cylinder",
                (0.0015, 0.0001),
                (0, 0, 0.151),
                contype="0",
                conaffinity="0",
                rgba="0.1 0.5 0.95 1",
                mass="0.0001",
            ),
        ]
    parts.append("</body>")
    return "\n".join(parts)


def arm_xml(tool: str = "gripper") -> str:
    """The arm as a worldbody fragment: base at the origin, links of capsules, boxes for hand and fingers."""
    if tool not in TOOLS:
        raise ValueError(f"unknown tool {tool!r}; expected one of {TOOLS}")
    link = 'rgba="0.82 0.84 0.88 1"'
    joint = 'damping="1" armature="0.05"'
    tool_xml = _pipette_xml(tool) if tool != "gripper" else ""
    return f"""
<body name="arm_base" pos="0 0 0">
  <geom name="base_link" type="cylinder" size="0.07 0.04" pos="0 0 0.04" {ARM_CLASS} rgba="0.3 0.32 0.36 1"/>
  <body name="shoulder" pos="0 0 0.08" gravcomp="1">
    <joint name="j1" axis="0 0 1" range="-2.9 2.9" {joint}/>
    <geom name="shoulder_link" type="cylinder" size="0.055 0.04" pos="0 0 0.04" {ARM_CLASS} {link}/>
    <body name="upper_arm" pos="0 0 0.08" gravcomp="1">
      <joint name="j2" axis="0 1 0" range="-1.7 1.9" {joint}/>
      <geom name="upper_arm_link" type="capsule" fromto="0 0 0 0 0 0.34" size="0.035" {ARM_CLASS} {link}/>
      <body name="forearm" pos="0 0 0.34" gravcomp="1">
        <joint name="j3" axis="0 1 0" range="-0.3 2.75" {joint}/>
        <geom name="forearm_link" type="capsule" fromto="0 0 0 0 0 0.30" size="0.03" {ARM_CLASS} {link}/>
        <body name="wrist_roll" pos="0 0 0.30" gravcomp="1">
          <joint name="j4" axis="0 0 1" range="-2.9 2.9" {joint}/>
          <geom name="wrist_roll_link" type="cylinder" size="0.03 0.02" pos="0 0 0.02" {ARM_CLASS}
                rgba="0.3 0.32 0.36 1"/>
          <body name="wrist_pitch" pos="0 0 0.04" gravcomp="1">
            <joint name="j5" axis="0 1 0" range="-2.2 2.2" {joint}/>
            <geom name="wrist_pitch_link" type="capsule" fromto="0 0 0 0 0 0.035" size="0.026" {ARM_CLASS}
                  {link}/>
            <body name="hand" pos="0 0 0.05" gravcomp="1">
              <joint name="j6" axis="0 0 1" range="-2.9 2.9" {joint}/>
              <geom name="hand_palm" type="box" size="0.05 0.02 0.012" pos="0 0 0.012" {ARM_CLASS}
                    rgba="0.3 0.32 0.36 1"/>
              <site name="{TCP_SITE}" pos="0 0 {TCP_Z[tool]}" size="0.003" rgba="1 0 0 0"/>
              <camera name="wrist" pos="0 0.075 0.0" xyaxes="1 0 0 0 -0.93 -0.37" fovy="70"/>
              <body name="finger_left_body" pos="0 0 0.024" gravcomp="1">
                <joint name="finger_left" type="slide" axis="1 0 0" range="0 {FINGER_TRAVEL}" damping="2"/>
                {geom("finger_left_pad", "box", (0.004, 0.009, 0.029), (0.004, 0, 0.029), **PAD_ATTRS)}
              </body>
              <body name="finger_right_body" pos="0 0 0.024" gravcomp="1">
                <joint name="finger_right" type="slide" axis="-1 0 0" range="0 {FINGER_TRAVEL}" damping="2"/>
                {geom("finger_right_pad", "box", (0.004, 0.009, 0.029), (-0.004, 0, 0.029), **PAD_ATTRS)}
              </body>
              {tool_xml}
            </body>
          </body>
        </body>
      </body>
    </body>
  </body>
</body>"""


def actuator_xml() -> str:
    gains = (2500, 2500, 1800, 600, 600, 300)
    arm = "\n".join(
        f'<position name="act_{name}" joint="{name}" kp="{kp}" dampratio="1" inheritrange="1"/>'
        for name, kp in zip(ARM_JOINTS, gains, strict=True)
    )
    fingers = "\n".join(
        f'<position name="act_{name}" joint="{name}" kp="400" dampratio="1" ctrlrange="0 {FINGER_TRAVEL}"'
        ' forcerange="-12 12"/>'
        for name in FINGER_JOINTS
    )
    return f"<actuator>\n{arm}\n{fingers}\n</actuator>"


def _ik_model(tool: str) -> mujoco.MjModel:
    return mujoco.MjModel.from_xml_string(
        f'<mujoco><compiler angle="radian" autolimits="true"/><worldbody>{arm_xml(tool)}</worldbody></mujoco>'
    )


@functools.cache
def home_configuration(tool: str) -> tuple[float, ...]:
    """Arm joint angles that put the TCP at HOME_TCP_POS pointing down (the fixed start of every episode)."""
    solver = IkSolver(tool)
    q_seed = np.array([0.0, 0.3, 1.6, 0.0, 1.2, 0.0])
    q_arm = solver.solve(HOME_TCP_POS, DOWN_QUAT_WXYZ, q_seed, iterations=200)
    return tuple(float(q) for q in q_arm)


class IkSolver:
    """Differential IK with mink on an arm-only copy of the model (the scene's free bodies stay out of it)."""

    def __init__(self, tool: str) -> None:
        self.model = _ik_model(tool)
        self.configuration = mink.Configuration(self.model)
        self.frame_task = mink.FrameTask(TCP_SITE, "site", position_cost=1.0, orientation_cost=0.3, lm_damping=1e-6)
        self.posture_task = mink.PostureTask(self.model, cost=1e-4)
        self.limits = [mink.ConfigurationLimit(self.model)]
        self.arm_qpos_ids = np.array([self.model.joint(name).qposadr[0] for name in ARM_JOINTS])

    def solve(
        self, tcp_pos: np.ndarray, tcp_quat_wxyz: np.ndarray, q_seed: np.ndarray, iterations: int = 3
    ) -> np.ndarray:
        q_full = np.zeros(self.model.nq)
        q_full[self.arm_qpos_ids] = q_seed
        self.configuration.update(q_full)
        self.posture_task.set_target(q_full)
        target = mink.SE3(wxyz_xyz=np.concatenate([tcp_quat_wxyz, tcp_pos]))
        self.frame_task.set_target(target)
        tasks = [self.frame_task, self.posture_task]
        for _ in range(iterations):
            velocity = mink.solve_ik(self.configuration, tasks, 1.0, "daqp", damping=1e-5, limits=self.limits)
            self.configuration.integrate_inplace(velocity, 1.0)
        return self.configuration.q[self.arm_qpos_ids].copy()


@dataclass
class ArmState:
    """Measured robot state in the world frame."""

    tcp_pos_world: np.ndarray  # (3,) m
    tcp_quat_wxyz: np.ndarray  # (4,)
    gripper_opening: float  # m, distance between the pads


class ArmController:
    """Tracks TCP pose targets: IK to joint targets, interpolated into position actuators over the substeps."""

    def __init__(self, model: mujoco.MjModel, data: mujoco.MjData, tool: str) -> None:
        self.model, self.data, self.tool = model, data, tool
        self.ik = IkSolver(tool)
        self.arm_qpos_ids = np.array([model.joint(name).qposadr[0] for name in ARM_JOINTS])
        self.arm_qvel_ids = np.array([model.joint(name).dofadr[0] for name in ARM_JOINTS])
        self.finger_qpos_ids = np.array([model.joint(name).qposadr[0] for name in FINGER_JOINTS])
        self.arm_act_ids = np.array([model.actuator(f"act_{name}").id for name in ARM_JOINTS])
        self.finger_act_ids = np.array([model.actuator(f"act_{name}").id for name in FINGER_JOINTS])
        self.tcp_site_id = model.site(TCP_SITE).id
        self.q_command = np.zeros(len(ARM_JOINTS))

    def reset(self, finger_opening: float) -> None:
        q_home = np.array(home_configuration(self.tool))
        self.data.qpos[self.arm_qpos_ids] = q_home
        self.data.qvel[self.arm_qvel_ids] = 0.0
        self.data.qpos[self.finger_qpos_ids] = finger_opening / 2
        self.data.ctrl[self.arm_act_ids] = q_home
        self.data.ctrl[self.finger_act_ids] = finger_opening / 2
        self.q_command = q_home.copy()

    def state(self) -> ArmState:
        quat_wxyz = quat_from_matrix(self.data.site_xmat[self.tcp_site_id])
        # The working orientation (pointing down) has w close to 0, so "w >= 0" would flip the sign at random;
        # the hemisphere of the pointing-down quaternion keeps the observed quaternion continuous instead.
        if quat_wxyz @ DOWN_QUAT_WXYZ < 0:
            quat_wxyz = -quat_wxyz
        return ArmState(
            tcp_pos_world=self.data.site_xpos[self.tcp_site_id].copy(),
            tcp_quat_wxyz=quat_wxyz,
            gripper_opening=float(self.data.qpos[self.finger_qpos_ids].sum()),
        )

    def track(
        self, tcp_pos: np.ndarray, tcp_quat_wxyz: np.ndarray, finger_opening: float, substeps: int, chunks: int = 5
    ) -> None:
        """Solve IK for the target, then run `substeps` physics steps ramping the joint targets towards it."""
        q_start = self.q_command
        q_goal = self.ik.solve(tcp_pos, tcp_quat_wxyz, q_start)
        low, high = self.model.jnt_range[[self.model.joint(n).id for n in ARM_JOINTS]].T
        q_goal = np.clip(q_goal, low, high)
        finger_start = self.data.ctrl[self.finger_act_ids].copy()
        finger_goal = np.clip(finger_opening / 2, 0.0, FINGER_TRAVEL)
        finger_goal = finger_start + np.clip(finger_goal - finger_start, -FINGER_SPEED_PER_STEP, FINGER_SPEED_PER_STEP)
        per_chunk = substeps // chunks
        for index in range(chunks):
            # A ramp rather than a jump: smooth joint motion, so contacts stay gentle and tracking lag small;
            # a fast-closing jaw would also tunnel through thin parts such as a lid rim.
            fraction = (index + 1) / chunks
            self.data.ctrl[self.arm_act_ids] = q_start + (q_goal - q_start) * fraction
            self.data.ctrl[self.finger_act_ids] = finger_start + (finger_goal - finger_start) * fraction
            steps = per_chunk if index < chunks - 1 else substeps - per_chunk * (chunks - 1)
            mujoco.mj_step(self.model, self.data, nstep=steps)
        self.q_command = q_goal
