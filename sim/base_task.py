"""The gymnasium environment every lab task shares: actions, control loop, observations, info, scene poses."""

from __future__ import annotations

import string
from dataclasses import dataclass, fields

import gymnasium as gym
import mujoco
import numpy as np

from sim import rendering
from sim.robot import DOWN_QUAT_WXYZ, FINGER_TRAVEL, PIPETTE_BARREL_RADIUS, ArmController, ArmState
from sim.rotations import quat_from_axis_angle, quat_multiply, tilt_from_down
from sim.scene import scene_xml

CONTROL_HZ = 10
PHYSICS_DT = 0.002  # s; the scene's <option timestep>
SUBSTEPS = round(1.0 / (CONTROL_HZ * PHYSICS_DT))  # 50 physics steps per control step
# Action scales: a normalised action of 1 moves the TCP target this much in one control step.
TRANSLATION_SCALE = 0.01  # m per step (1 -> 10 mm, i.e. 0.1 m/s at 10 Hz)
ROTATION_SCALE = 0.1  # rad per step (axis-angle, world frame)
# The gripper channel is absolute: -1 closes the jaw fully, +1 opens it to 2 * FINGER_TRAVEL (80 mm).
WORKSPACE_LOW = np.array([0.25, -0.22, 0.0])
WORKSPACE_HIGH = np.array([0.62, 0.22, 0.35])
MAX_TILT = 0.6  # rad the tool axis may lean away from pointing down
TARGET_LEASH = 0.015  # m the TCP target may run ahead of the measured TCP (no wind-up against contacts)
SETTLE_STEPS = 100  # physics steps at reset so objects come to rest before the first observation
FAILURE_MODES = ("misalignment", "premature release", "low-height contact", "collision", "insertion error", "timeout")


@dataclass(frozen=True)
class TaskConfig:
    """Options every task accepts through `sim.make(name, **config)`."""

    image_size: int = 128  # side of both square camera images, pixels
    patch_size: int = 16  # side of a proposal-mask patch, pixels (image_size must be a multiple)
    max_steps: int | None = None  # episode length in control steps; None keeps the task's default
    render: bool = True  # False returns black images: fast state-only rollouts (expert evaluation, tests)
    randomize_range: float = 0.03  # m, half-width of the uniform planar perturbation of objects (paper: 30 mm)
    proposal_count: int = 4  # K, proposal masks per view

    def __post_init__(self) -> None:
        if self.image_size % self.patch_size:
            raise ValueError(f"image_size {self.image_size} is not a multiple of patch_size {self.patch_size}")


@dataclass(frozen=True)
class GeomPose:
    """One visible geom in the world frame, enough for a 3D viewer to draw it."""

    name: str
    body: str
    kind: str  # "box", "sphere", "capsule", "cylinder", "plane", "ellipsoid"
    size: tuple[float, float, float]  # MuJoCo size: half-extents / radius, half-length
    rgba: tuple[float, float, float, float]
    pos_world: tuple[float, float, float]
    quat_wxyz: tuple[float, float, float, float]


class LabTask(gym.Env):
    """Base of the four lab tasks. Subclasses describe objects, success, failure and masks."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": CONTROL_HZ}
    name = ""
    instruction = ""
    # Raised whenever a change alters what an episode can do or how it is judged (success, failure,
    # recoverable()), so results made under another version are not mixed with this one's.
    version = 1
    # The task's facts beside its physics, so a new task touches its own file and the registry only:
    short_name = ""  # the tables' column name (the paper's PD, CT, PL, PT)
    execute_steps = 10  # e: actions of each chunk the actor executes before it replans
    snapshot_steps = 0  # expert steps into an episode where every part is in view (`graft sim snapshot`)
    expert = ""  # "module:Class" of the task's scripted expert (imported when asked for)
    tool = "gripper"
    default_max_steps = 200
    takeover_margin_steps = 60  # see late()
    workspace_z_min = 0.012  # m, lowest TCP target (fingertips then clear the table by 2 mm)
    side_camera_pos = np.array([0.62, -0.36, 0.30])
    side_camera_target = np.array([0.45, 0.0, 0.04])

    def __init__(self, config: TaskConfig | None = None, render_mode: str | None = "rgb_array") -> None:
        self.config = config or TaskConfig()
        self.render_mode = render_mode
        self.max_steps = self.config.max_steps or self.default_max_steps
        size = max(self.config.image_size, 64)
        xml = scene_xml(
            self.objects_xml(), self.tool, self.side_camera_pos, self.side_camera_target, (size, size), self.extra_xml()
        )
        self.model = mujoco.MjModel.from_xml_string(xml)
        self.data = mujoco.MjData(self.model)
        self.robot = ArmController(self.model, self.data, self.tool)
        self._cameras: rendering.CameraRig | None = None
        self.object_offsets: dict[str, np.ndarray] = {}
        self._nominal_body_pos = self.model.body_pos.copy()
        self._nominal_qpos = self.model.qpos0.copy()
        image_space = gym.spaces.Box(0, 255, (self.config.image_size, self.config.image_size, 3), np.uint8)
        self.observation_space = gym.spaces.Dict(
            {
                "images": gym.spaces.Dict({view: image_space for view in rendering.VIEWS}),
                "instruction": gym.spaces.Text(256, charset=string.printable),
                "state": gym.spaces.Box(-np.inf, np.inf, (8,), np.float32),
            }
        )
        self.action_space = gym.spaces.Box(-1.0, 1.0, (7,), np.float32)
        self.setup()
        self._reset_bookkeeping()

    # ----- hooks a task implements -------------------------------------------------------------------------
    def objects_xml(self) -> str:
        raise NotImplementedError

    def extra_xml(self) -> str:
        """Top-level MJCF sections a task adds (equality constraints)."""
        return ""

    def setup(self) -> None:
        """Look up ids once the model exists."""

    def randomised_groups(self) -> list[list[str]]:
        """Bodies shifted together by one random planar offset each reset (a rack with its tube)."""
        return []

    def on_reset(self) -> None:
        """Task state (volumes, latches) back to the start of an episode."""

    def on_gripper_command(self, command: float) -> None:
        """Pipette tasks read the gripper channel as the plunger."""

    def tool_reading(self, arm: ArmState) -> float:
        """The state's last entry: the jaw opening in m (an electronic pipette reports its volume instead)."""
        return arm.gripper_opening

    def update(self) -> None:
        """Called after each control step's physics: record events, latch, move liquid."""

    def is_success(self) -> bool:
        raise NotImplementedError

    def shaped_terms(self) -> dict[str, float]:
        return {}

    def object_positions(self) -> dict[str, np.ndarray]:
        raise NotImplementedError

    def recoverable(self) -> bool:
        """False when autonomous recovery is unlikely: the cue for a (simulated) human to intervene.

        That is an irreversible failure, `late()`, or the task's own sign of trouble (`in_trouble()`).
        """
        return self.trouble_reason() is None

    def trouble_reason(self) -> str | None:
        """Why recovery is unlikely now, the first reason in recoverable()'s order ("terminal", "late",
        "in_trouble"), or None when it is recoverable."""
        if self.terminal_failure is not None:
            return "terminal"
        if self.late():
            return "late"
        if self.in_trouble():
            return "in_trouble"
        return None

    def in_trouble(self) -> bool:
        """The task's own sign that the policy will not recover alone (a tilted tube, a cocked lid, ...)."""
        return False

    def late(self) -> bool:
        """Only the time the expert needs to finish is left: a person stepping in now can still succeed.

        `takeover_margin_steps` is about 1.5x the expert's mean episode length; with it the expert finishes
        from a stalled start on every seed tried, with 15 % of the episode left it never did.
        """
        return self.steps >= self.max_steps - min(self.takeover_margin_steps, self.max_steps // 2)

    def diagnose_timeout(self) -> str:
        """The failure mode of an episode that ran out of time with no event recorded."""
        return "timeout"

    def mask_parts(self) -> list[tuple[str, np.ndarray]]:
        """Up to K task-relevant parts, each a name and the geom ids that make it up."""
        raise NotImplementedError

    # ----- gymnasium API -----------------------------------------------------------------------------------
    def reset(self, *, seed: int | None = None, options: dict | None = None) -> tuple[dict, dict]:
        super().reset(seed=seed)
        mujoco.mj_resetData(self.model, self.data)
        self.model.body_pos[:] = self._nominal_body_pos
        self.data.qpos[:] = self._nominal_qpos
        self.object_offsets = {}
        for group in self.randomised_groups():
            offset = self.np_random.uniform(-self.config.randomize_range, self.config.randomize_range, 2)
            for body_name in group:
                self._shift_body(body_name, offset)
            self.object_offsets[group[0]] = offset
        self.robot.reset(self.start_finger_opening())
        self._reset_bookkeeping()
        self.on_reset()
        mujoco.mj_forward(self.model, self.data)
        mujoco.mj_step(self.model, self.data, nstep=SETTLE_STEPS)
        arm = self.robot.state()
        self.target_pos, self.target_quat = arm.tcp_pos_world.copy(), arm.tcp_quat_wxyz.copy()
        self.gripper_command = 1.0
        return self._observation(arm), self._info(arm, clipped=False)

    def step(self, action: np.ndarray) -> tuple[dict, float, bool, bool, dict]:
        action = np.asarray(action, dtype=np.float64).reshape(7)
        if not np.all(np.isfinite(action)):
            raise ValueError(f"non-finite action {action}")
        clipped = bool(np.any(np.abs(action) > 1.0))
        action = np.clip(action, -1.0, 1.0)
        arm = self.robot.state()
        clipped |= self._move_target(action[:3] * TRANSLATION_SCALE, action[3:6] * ROTATION_SCALE, arm)
        self.gripper_command = float(action[6])
        self.on_gripper_command(self.gripper_command)
        self.robot.track(self.target_pos, self.target_quat, self.finger_opening(self.gripper_command), SUBSTEPS)
        self.steps += 1
        self.update()
        self.success = self.success or self.is_success()
        terminated = self.success or self.terminal_failure is not None
        truncated = not terminated and self.steps >= self.max_steps
        if (terminated or truncated) and not self.success:
            self.failure_mode = self.terminal_failure or (self.events[0] if self.events else None)
            self.failure_mode = self.failure_mode or self.diagnose_timeout()
        arm = self.robot.state()
        reward = 1.0 if self.success else 0.0
        return self._observation(arm), reward, terminated, truncated, self._info(arm, clipped)

    def render(self) -> np.ndarray:
        """Both views side by side, uint8 (H, 2W, 3)."""
        images = self.cameras.rgb(self.data)
        return np.concatenate([images[view] for view in rendering.VIEWS], axis=1)

    def close(self) -> None:
        if self._cameras is not None:
            self._cameras.close()
            self._cameras = None

    # ----- events, queried by tasks ------------------------------------------------------------------------
    def record_event(self, failure_mode: str) -> None:
        """Something went wrong but the episode goes on; the first event names a later failure."""
        assert failure_mode in FAILURE_MODES, failure_mode
        if failure_mode not in self.events:
            self.events.append(failure_mode)

    def fail(self, failure_mode: str) -> None:
        """An irreversible failure: the episode terminates with this label."""
        assert failure_mode in FAILURE_MODES, failure_mode
        if self.terminal_failure is None and not self.success:
            self.terminal_failure = failure_mode

    def touching(self, geoms_a: np.ndarray, geoms_b: np.ndarray) -> bool:
        """Whether any geom of `geoms_a` is in contact with any geom of `geoms_b` now."""
        ncon = self.data.ncon
        if ncon == 0:
            return False
        # A per-geom bit table (1: in a, 2: in b) is far cheaper than np.isin, which sorts, every step.
        table = np.zeros(self.model.ngeom, dtype=np.uint8)
        table[np.asarray(geoms_a, dtype=np.intp)] |= 1
        table[np.asarray(geoms_b, dtype=np.intp)] |= 2
        codes = table[self.data.contact.geom[:ncon]]  # (ncon, 2)
        return bool(np.any((codes[:, 0] & 1) & (codes[:, 1] >> 1) | (codes[:, 1] & 1) & (codes[:, 0] >> 1)))

    def geoms_of(self, *body_names: str) -> np.ndarray:
        body_ids = [self.model.body(name).id for name in body_names]
        return np.flatnonzero(np.isin(self.model.geom_bodyid, body_ids))

    def geoms_named(self, prefix: str) -> np.ndarray:
        return np.array([i for i in range(self.model.ngeom) if (self.model.geom(i).name or "").startswith(prefix)])

    # ----- robot queries -----------------------------------------------------------------------------------
    def arm_state(self) -> ArmState:
        return self.robot.state()

    def start_finger_opening(self) -> float:
        return 2 * FINGER_TRAVEL if self.tool == "gripper" else 2 * PIPETTE_BARREL_RADIUS

    def finger_opening(self, command: float) -> float:
        """The jaw opening the gripper channel asks for; pipette tools keep the fingers on the barrel."""
        if self.tool != "gripper":
            return 2 * PIPETTE_BARREL_RADIUS
        return (command + 1.0) / 2.0 * 2 * FINGER_TRAVEL

    # ----- scene for viewers -------------------------------------------------------------------------------
    def scene_geoms(self) -> list[GeomPose]:
        """World pose, type, size and colour of every visible geom, in geom-id order."""
        poses = []
        quat = np.zeros(4)
        for geom_id in range(self.model.ngeom):
            rgba = self.model.geom_rgba[geom_id]
            if rgba[3] <= 0:
                continue
            mujoco.mju_mat2Quat(quat, self.data.geom_xmat[geom_id])
            poses.append(
                GeomPose(
                    name=self.model.geom(geom_id).name,
                    body=self.model.body(self.model.geom_bodyid[geom_id]).name,
                    kind=mujoco.mjtGeom(self.model.geom_type[geom_id]).name.removeprefix("mjGEOM_").lower(),
                    size=tuple(float(v) for v in self.model.geom_size[geom_id]),
                    rgba=tuple(float(v) for v in rgba),
                    pos_world=tuple(float(v) for v in self.data.geom_xpos[geom_id]),
                    quat_wxyz=tuple(float(v) for v in quat),
                )
            )
        return poses

    def body_poses(self) -> dict[str, tuple[np.ndarray, np.ndarray]]:
        """Body name -> (position (3,), quaternion wxyz (4,)) in the world frame."""
        return {
            self.model.body(i).name: (self.data.xpos[i].copy(), self.data.xquat[i].copy())
            for i in range(1, self.model.nbody)
        }

    def joint_positions(self) -> dict[str, float]:
        names = ("j1", "j2", "j3", "j4", "j5", "j6", "finger_left", "finger_right")
        return {name: float(self.data.joint(name).qpos[0]) for name in names}

    # ----- proposals ---------------------------------------------------------------------------------------
    def proposal_masks(
        self, noisy: bool = False, rng: np.random.Generator | None = None
    ) -> tuple[np.ndarray, np.ndarray]:
        """(masks float32 (V, K, P), valid bool (V, K)) for the current frame; see sim.masks."""
        from sim.masks import proposal_masks

        return proposal_masks(self, noisy=noisy, rng=rng)

    def proposal_names(self) -> list[str]:
        """Names of the K proposal slots in order ("" for unused slots)."""
        names = [name for name, _ in self.mask_parts()][: self.config.proposal_count]
        return names + [""] * (self.config.proposal_count - len(names))

    @property
    def cameras(self) -> rendering.CameraRig:
        if self._cameras is None:
            self._cameras = rendering.CameraRig(self.model, self.config.image_size)
        return self._cameras

    # ----- internals ---------------------------------------------------------------------------------------
    def _reset_bookkeeping(self) -> None:
        self.steps = 0
        self.success = False
        self.events: list[str] = []
        self.terminal_failure: str | None = None
        self.failure_mode: str | None = None

    def _shift_body(self, body_name: str, offset: np.ndarray) -> None:
        body = self.model.body(body_name)
        if body.jntnum[0] > 0 and self.model.jnt_type[body.jntadr[0]] == mujoco.mjtJoint.mjJNT_FREE:
            adr = self.model.jnt_qposadr[body.jntadr[0]]
            self.data.qpos[adr : adr + 2] = self._nominal_qpos[adr : adr + 2] + offset
        else:
            self.model.body_pos[body.id, :2] = self._nominal_body_pos[body.id, :2] + offset

    def _move_target(self, delta_pos: np.ndarray, delta_rotvec: np.ndarray, arm: ArmState) -> bool:
        """Integrate the action into the TCP target; returns whether a limit clipped it."""
        low = np.array([WORKSPACE_LOW[0], WORKSPACE_LOW[1], self.workspace_z_min])
        wanted = self.target_pos + delta_pos
        target = np.clip(wanted, low, WORKSPACE_HIGH)
        clipped = not np.allclose(target, wanted)
        lead = target - arm.tcp_pos_world
        if np.linalg.norm(lead) > TARGET_LEASH:
            target = arm.tcp_pos_world + lead * (TARGET_LEASH / np.linalg.norm(lead))
        self.target_pos = target
        if np.any(delta_rotvec):
            quat = quat_multiply(quat_from_axis_angle(delta_rotvec), self.target_quat)
            if tilt_from_down(quat) <= MAX_TILT:
                self.target_quat = quat / np.linalg.norm(quat)
            else:
                clipped = True
        return clipped

    def _observation(self, arm: ArmState) -> dict:
        if self.config.render:
            images = self.cameras.rgb(self.data)
        else:
            shape = (self.config.image_size, self.config.image_size, 3)
            images = {view: np.zeros(shape, np.uint8) for view in rendering.VIEWS}
        state = np.concatenate([arm.tcp_pos_world, arm.tcp_quat_wxyz, [self.tool_reading(arm)]]).astype(np.float32)
        return {"images": images, "instruction": self.instruction, "state": state}

    def _info(self, arm: ArmState, clipped: bool) -> dict:
        terms = self.shaped_terms()
        return {
            "success": bool(self.success),
            "failure_mode": self.failure_mode,
            "clipped": bool(clipped),
            "events": list(self.events),
            "shaped": terms,
            **{f"shaped/{key}": value for key, value in terms.items()},
            "object_positions": {
                key: np.asarray(value, dtype=np.float64).copy() for key, value in self.object_positions().items()
            },
            "object_offsets": {key: value.copy() for key, value in self.object_offsets.items()},
            "tcp_target": self.target_pos.copy(),
            "steps": self.steps,
            "recoverable": self.recoverable(),
        }


def config_from_kwargs(**kwargs: object) -> TaskConfig:
    known = {field.name for field in fields(TaskConfig)}
    unknown = set(kwargs) - known
    if unknown:
        raise TypeError(f"unknown task options {sorted(unknown)}; expected some of {sorted(known)}")
    return TaskConfig(**kwargs)  # type: ignore[arg-type]


__all__ = ["DOWN_QUAT_WXYZ", "LabTask", "TaskConfig", "GeomPose", "config_from_kwargs"]
