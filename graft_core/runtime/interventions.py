"""Who drives the robot this step: the policy, a person (through the console), or the simulated human.

Every step that a person or the simulated human drives carries h = 1. The console's channel and the
headless simulated human share one interface, `Intervener.action(obs)`, returning an action to
execute instead of the policy's, or None to let the policy act.
"""

from __future__ import annotations

import threading
from collections.abc import Callable
from typing import Protocol

import numpy as np


class Intervener(Protocol):
    def action(self, obs: dict) -> np.ndarray | None:
        """The action to execute instead of the policy's (h = 1), or None."""

    def reset(self) -> None:
        """Called at each episode start."""


def check_action(action: np.ndarray) -> np.ndarray:
    """A (7,) finite action within [-1, 1], or a ValueError saying what is wrong."""
    action = np.asarray(action, dtype=np.float32)
    if action.shape != (7,):
        raise ValueError(f"an action has shape (7,), got {action.shape}")
    if not np.all(np.isfinite(action)):
        raise ValueError("an action must be finite")
    if np.any(np.abs(action) > 1.0):
        raise ValueError(f"action components must lie in [-1, 1], got max |a| = {float(np.abs(action).max()):.3f}")
    return action


def _gripper_value(gripper: float) -> float:
    gripper = float(gripper)
    if not np.isfinite(gripper):
        raise ValueError(f"the gripper command must be finite, got {gripper}")
    return float(np.clip(gripper, -1.0, 1.0))


class OverrideChannel:
    """An action source driven from outside (the console): take over, set actions, hand back.

    Only the owner that took over may drive or hand back, so two people cannot drive at once.
    While taken over and no new command has arrived, the robot holds still (zero motion, the
    gripper held where it was last commanded). `take_over` is told the gripper command the robot
    last executed, so taking over holds the gripper as the policy left it (a closed grip stays closed).
    """

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._owner: str | None = None
        self._action: np.ndarray | None = None
        self._gripper = 1.0

    @property
    def owner(self) -> str | None:
        return self._owner

    @property
    def active(self) -> bool:
        return self._owner is not None

    @property
    def pending(self) -> bool:
        """A commanded action is waiting for the next step to execute it."""
        with self._lock:
            return self._action is not None

    def take_over(self, owner: str, gripper: float | None = None) -> None:
        """`gripper`: the gripper command the robot last executed, held until the person commands another."""
        with self._lock:
            if self._owner not in (None, owner):
                raise PermissionError(f"{self._owner} is driving the robot; wait until they hand back")
            self._owner, self._action = owner, None
            if gripper is not None:
                self._gripper = _gripper_value(gripper)

    def hold_gripper(self, gripper: float) -> None:
        """The gripper command to hold while no command is pending (the robot's current one, e.g. after a reset)."""
        with self._lock:
            self._gripper = _gripper_value(gripper)

    def hand_back(self, owner: str) -> None:
        with self._lock:
            if self._owner not in (None, owner):
                raise PermissionError(f"{self._owner} is driving the robot, not {owner}")
            self._owner, self._action = None, None

    def command(self, owner: str, action: np.ndarray) -> None:
        """Queue the next step's action (validated); it is executed once, then the robot holds."""
        action = check_action(action)
        with self._lock:
            if self._owner != owner:
                raise PermissionError("take over before driving the robot")
            self._action = action
            self._gripper = float(action[6])

    def action(self, obs: dict) -> np.ndarray | None:
        with self._lock:
            if self._owner is None:
                return None
            action, self._action = self._action, None
            if action is None:
                action = np.zeros(7, dtype=np.float32)
                action[6] = self._gripper
            return action

    def reset(self) -> None:
        with self._lock:
            self._action = None


class SimulatedHuman:
    """Headless stand-in for the person: steps in only when autonomous recovery is unlikely.

    `recoverable()` is the task's judgement. Once it has said False for `takeover_after` consecutive
    steps the scripted expert drives (a person does not react to a one-step flicker either: in the
    Petri dish, the dish base lifts off its seat for one or two steps in lifts that then succeed),
    and once it says True again for `handback_after` consecutive steps, control returns to the policy.
    """

    def __init__(
        self,
        recoverable: Callable[[], bool],
        expert_act: Callable[[dict], np.ndarray],
        handback_after: int = 5,
        takeover_after: int = 3,
    ):
        if takeover_after < 1 or handback_after < 1:
            raise ValueError(f"takeover_after and handback_after must be >= 1, got {takeover_after}, {handback_after}")
        self.recoverable, self.expert_act = recoverable, expert_act
        self.handback_after, self.takeover_after = handback_after, takeover_after
        self.driving = False
        self._recovered_steps = self._trouble_steps = 0
        self.takeovers = 0

    def reset(self) -> None:
        self.driving, self._recovered_steps, self._trouble_steps = False, 0, 0

    def action(self, obs: dict) -> np.ndarray | None:
        ok = self.recoverable()
        if not self.driving:
            self._trouble_steps = 0 if ok else self._trouble_steps + 1
            if self._trouble_steps < self.takeover_after:
                return None
            self.driving, self._recovered_steps = True, 0
            self.takeovers += 1
        elif ok:
            self._recovered_steps += 1
            if self._recovered_steps >= self.handback_after:
                self.driving, self._trouble_steps = False, 0
                return None
        else:
            self._recovered_steps = 0
        return np.asarray(self.expert_act(obs), dtype=np.float32)


class FirstOf:
    """The first intervener that wants to act wins (a person before the simulated human)."""

    def __init__(self, *interveners: Intervener) -> None:
        self.interveners = interveners

    def reset(self) -> None:
        for i in self.interveners:
            i.reset()

    def action(self, obs: dict) -> np.ndarray | None:
        for i in self.interveners:
            a = i.action(obs)
            if a is not None:
                return a
        return None
