"""The person's intervener: the console's OverrideChannel plus a goal pose, turned into one delta action per step.

A transform gizmo sets a goal pose for the tool; every control step the offset from the current
TCP to that goal becomes a normalised delta action clipped to [-1, 1], so a person drags the goal
and the arm follows at the action limits. Without a goal, the channel's own rule applies: a queued
command is executed once, otherwise the robot holds. Every step it returns an action for carries h = 1.

Taking over holds the gripper at the command the robot last executed (so a grip the policy closed
stays closed), and so does each new episode start while a person drives (the reset gripper).

A take-over may ask for a lease (`lease_s`): the driver then has to show up (any drive command, or
`heartbeat`) at least that often, or control returns to the policy. The web dashboard takes over
with one and sends a heartbeat every few seconds, so a closed or crashed tab, or a lost network,
never leaves the robot held; API scripts that take over without a lease keep control until they
hand back.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable

import numpy as np

from graft_core.runtime.interventions import OverrideChannel, check_action
from sim.base_task import ROTATION_SCALE, TRANSLATION_SCALE
from sim.rotations import rotation_error

GOAL_DEADBAND_M = 0.0005  # closer than this, the arm holds instead of dithering around the goal
GOAL_DEADBAND_RAD = 0.005
GOAL_RANGE_M = 10.0  # a goal position's coordinates lie within this of the world origin (the arm reaches about 1 m)
MAX_LEASE_S = 600.0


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
    """Intervener for the runtime: None while nobody has taken over, else the person's action.

    `gripper_now` reads the gripper command the robot last executed (the console's LiveEnv);
    `on_expired(owner)` is told when a driver's lease ran out and control went back to the policy.
    """

    def __init__(
        self,
        channel: OverrideChannel,
        gripper_now: Callable[[], float] | None = None,
        on_expired: Callable[[str], None] | None = None,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.channel, self.gripper_now, self.on_expired, self.clock = channel, gripper_now, on_expired, clock
        self._lock = threading.RLock()
        self._goal: tuple[np.ndarray, np.ndarray | None] | None = None
        self._gripper = 1.0
        self._reseat_gripper = False  # a new episode began: hold its (reset) gripper until commanded
        self._lease_s: float | None = None
        self._lease_until: float | None = None
        self.first_driven_at: float | None = None  # monotonic time of the first h = 1 step since take-over
        self.driven_steps = 0

    @property
    def owner(self) -> str | None:
        return self.channel.owner

    def take_over(self, owner: str, gripper: float | None = None, lease_s: float | None = None) -> None:
        """`gripper`: the command the robot last executed (None: ask `gripper_now`); `lease_s`: see the module."""
        if lease_s is not None and not (np.isfinite(lease_s) and 0 < lease_s <= MAX_LEASE_S):
            raise ValueError(f"lease_s lies in (0, {MAX_LEASE_S:g}] seconds, got {lease_s}")
        if gripper is None and self.gripper_now is not None:
            gripper = self.gripper_now()
        with self._lock:
            self.channel.take_over(owner, gripper)
            self._goal, self.first_driven_at = None, None
            if gripper is not None:
                self._gripper = float(np.clip(gripper, -1.0, 1.0))
            self._reseat_gripper = False
            self._lease_s = None if lease_s is None else float(lease_s)
            self._renew()

    def hand_back(self, owner: str) -> None:
        with self._lock:
            self.channel.hand_back(owner)
            self._goal, self._lease_s, self._lease_until = None, None, None

    def heartbeat(self, owner: str) -> None:
        """The driver is still there: renew the lease (409 for anyone else)."""
        with self._lock:
            self._check_owner(owner)
            self._renew()

    @property
    def gripper(self) -> float:
        """The gripper command a person's steps use now."""
        with self._lock:
            return self._gripper

    def command(self, owner: str, action: np.ndarray) -> None:
        """A direct action (keys, API): executed once; it replaces any goal pose."""
        with self._lock:
            self.channel.command(owner, action)
            self._goal, self._gripper = None, float(np.asarray(action)[6])
            self._reseat_gripper = False
            self._renew()

    def set_goal(self, owner: str, pos: np.ndarray, quat_wxyz: np.ndarray | None) -> None:
        pos = np.asarray(pos, dtype=np.float64)
        if pos.shape != (3,) or not np.all(np.isfinite(pos)):
            raise ValueError(f"a goal position is 3 finite numbers, got shape {pos.shape}")
        if np.max(np.abs(pos)) > GOAL_RANGE_M:
            raise ValueError(f"a goal position's coordinates lie within +-{GOAL_RANGE_M:g} m, got {pos.tolist()}")
        if quat_wxyz is not None:
            quat_wxyz = np.asarray(quat_wxyz, dtype=np.float64)
            # The norm taken after scaling by the largest component, so a huge finite quaternion cannot overflow it.
            largest = np.max(np.abs(quat_wxyz)) if quat_wxyz.shape == (4,) else 0.0
            usable = np.isfinite(largest) and largest > 0.0
            scaled = quat_wxyz / largest if usable else quat_wxyz
            norm = np.linalg.norm(scaled) if usable else 0.0
            if not usable or largest * norm < 1e-6:
                raise ValueError("a goal orientation is a non-zero quaternion w, x, y, z")
            quat_wxyz = scaled / norm
        with self._lock:
            self._check_owner(owner)
            self._goal = (pos, quat_wxyz)
            self._renew()

    def set_gripper(self, owner: str, value: float) -> None:
        if not np.isfinite(value) or abs(value) > 1.0:
            raise ValueError(f"the gripper command lies in [-1, 1], got {value}")
        with self._lock:
            self._check_owner(owner)
            self._gripper = float(value)
            self._reseat_gripper = False
            self._renew()
            if self._goal is None:
                hold = np.zeros(7, dtype=np.float32)
                hold[6] = value
                self.channel.command(owner, hold)

    def _check_owner(self, owner: str) -> None:
        if self.channel.owner != owner:
            raise PermissionError("take over before driving the robot")

    def _renew(self) -> None:
        self._lease_until = None if self._lease_s is None else self.clock() + self._lease_s

    def expire_lease(self) -> str | None:
        """Hand back for a driver whose lease ran out; returns that driver, else None."""
        with self._lock:
            owner = self.channel.owner
            if owner is None or self._lease_until is None or self.clock() <= self._lease_until:
                return None
            self.channel.hand_back(owner)
            self._goal, self._lease_s, self._lease_until = None, None, None
        if self.on_expired is not None:
            self.on_expired(owner)
        return owner

    # ----- Intervener --------------------------------------------------------------------------------------
    def action(self, obs: dict) -> np.ndarray | None:
        self.expire_lease()
        with self._lock:
            if self._reseat_gripper and self.channel.active and self.gripper_now is not None:
                self._gripper = float(np.clip(self.gripper_now(), -1.0, 1.0))
                self.channel.hold_gripper(self._gripper)
            self._reseat_gripper = False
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
            self._reseat_gripper = True  # and its gripper starts as the reset left it
