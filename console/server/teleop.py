"""The person's intervener: the console's OverrideChannel plus a goal pose, turned into one delta action per step.

A transform gizmo sets a goal pose for the tool; every control step the offset from the current
TCP to that goal becomes a normalised delta action clipped to [-1, 1], so a person drags the goal
and the arm follows at the action limits. Without a goal, the channel's own rule applies: a queued
command is executed once, otherwise the robot holds. Every step it returns an action for carries h = 1.
"""

from __future__ import annotations

import threading
import time

import numpy as np

from graft_core.runtime.interventions import OverrideChannel, check_action
from sim.base_task import ROTATION_SCALE, TRANSLATION_SCALE
from sim.rotations import rotation_error

GOAL_DEADBAND_M = 0.0005  # closer than this, the arm holds instead of dithering around the goal
GOAL_DEADBAND_RAD = 0.005


def goal_action(
    state: np.ndarray, goal_pos: np.ndarray, goal_quat_wxyz: np.ndarray | None, gripper: float
) -> np.ndarray:
    """Normalised delta action (7,) that moves the TCP of `state` towards the goal at most one step's limit."""
    state = np.asarray(state, dtype=np.float64)
    offset = np.asarray(goal_pos, dtype=np.float64) - state[:3]
    translation = np.zeros(3) if np.linalg.norm(offset) < GOAL_DEADBAND_M else offset / TRANSLATION_SCALE
    rotation = np.zeros(3)
    if goal_quat_wxyz is not None:
        rotvec = rotation_error(np.asarray(goal_quat_wxyz, dtype=np.float64), state[3:7])
        if np.linalg.norm(rotvec) >= GOAL_DEADBAND_RAD:
            rotation = rotvec / ROTATION_SCALE
    action = np.concatenate([np.clip(translation, -1, 1), np.clip(rotation, -1, 1), [np.clip(gripper, -1, 1)]])
    return check_action(action.astype(np.float32))


class Teleop:
    """Intervener for the runtime: None while nobody has taken over, else the person's action."""

    def __init__(self, channel: OverrideChannel) -> None:
        self.channel = channel
        self._lock = threading.Lock()
        self._goal: tuple[np.ndarray, np.ndarray | None] | None = None
        self._gripper = 1.0
        self.first_driven_at: float | None = None  # monotonic time of the first h = 1 step since take-over
        self.driven_steps = 0

    @property
    def owner(self) -> str | None:
        return self.channel.owner

    def take_over(self, owner: str, gripper: float) -> None:
        self.channel.take_over(owner)
        with self._lock:
            self._goal, self._gripper, self.first_driven_at = None, float(gripper), None

    def hand_back(self, owner: str) -> None:
        self.channel.hand_back(owner)
        with self._lock:
            self._goal = None

    def command(self, owner: str, action: np.ndarray) -> None:
        """A direct action (keys, API): executed once; it replaces any goal pose."""
        self.channel.command(owner, action)
        with self._lock:
            self._goal, self._gripper = None, float(np.asarray(action)[6])

    def set_goal(self, owner: str, pos: np.ndarray, quat_wxyz: np.ndarray | None) -> None:
        pos = np.asarray(pos, dtype=np.float64)
        if pos.shape != (3,) or not np.all(np.isfinite(pos)):
            raise ValueError(f"a goal position is 3 finite numbers, got shape {pos.shape}")
        if quat_wxyz is not None:
            quat_wxyz = np.asarray(quat_wxyz, dtype=np.float64)
            norm = np.linalg.norm(quat_wxyz) if quat_wxyz.shape == (4,) else 0.0
            if not np.isfinite(norm) or norm < 1e-6:
                raise ValueError("a goal orientation is a non-zero quaternion w, x, y, z")
            quat_wxyz = quat_wxyz / norm
        self._check_owner(owner)
        with self._lock:
            self._goal = (pos, quat_wxyz)

    def set_gripper(self, owner: str, value: float) -> None:
        if not np.isfinite(value) or abs(value) > 1.0:
            raise ValueError(f"the gripper command lies in [-1, 1], got {value}")
        self._check_owner(owner)
        with self._lock:
            self._gripper = float(value)
            goal = self._goal
        if goal is None:
            hold = np.zeros(7, dtype=np.float32)
            hold[6] = value
            self.channel.command(owner, hold)

    def _check_owner(self, owner: str) -> None:
        if self.channel.owner != owner:
            raise PermissionError("take over before driving the robot")

    # ----- Intervener --------------------------------------------------------------------------------------
    def action(self, obs: dict) -> np.ndarray | None:
        base = self.channel.action(obs)
        if base is None:
            return None
        with self._lock:
            goal, gripper = self._goal, self._gripper
            if self.first_driven_at is None:
                self.first_driven_at = time.monotonic()
            self.driven_steps += 1
        if goal is None:
            return base
        return goal_action(obs["state"], goal[0], goal[1], gripper)

    def reset(self) -> None:
        self.channel.reset()
        with self._lock:
            self._goal = None  # the arm starts elsewhere: a stale goal would yank it
