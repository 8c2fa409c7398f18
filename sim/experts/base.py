"""Shared machinery of the scripted experts: proportional moves towards TCP goals, action noise."""

from __future__ import annotations

import numpy as np

from sim.base_task import ROTATION_SCALE, TRANSLATION_SCALE, LabTask
from sim.robot import DOWN_QUAT_WXYZ
from sim.rotations import rotation_error

OPEN, CLOSE = 1.0, -1.0
NOISE_FLOOR = 0.05  # normalised action units of noise that remain when the expert holds still


class ScriptedExpert:
    """A closed-loop, state-based expert. `act` reads the true simulator state, never its own history,
    so it can take over from any mid-episode state."""

    def __init__(self, env: LabTask, noise: float = 0.0, seed: int | None = None) -> None:
        self.env = env
        self.noise = noise  # relative std of the Gaussian noise on the translation/rotation actions
        self.rng = np.random.default_rng(seed)

    def act(self, obs: dict | None = None) -> np.ndarray:
        return self.act_labelled(obs)[0]

    def act_labelled(self, obs: dict | None = None) -> tuple[np.ndarray, np.ndarray]:
        """(executed, clean): the noisy action to execute and the expert's noiseless action at this state.

        Behaviour cloning on the clean action at the states the noise led to (DART) teaches the clone
        to correct deviations, which the executed actions alone never show.
        """
        clean = self.plan()
        executed = clean.copy()
        if self.noise > 0:
            # Noise scales with the commanded motion: demos vary in their paths, yet the millimetre-level
            # final approach (small actions) stays precise enough to succeed.
            executed[:6] += self.rng.normal(0.0, self.noise, 6) * (np.abs(clean[:6]) + NOISE_FLOOR)
        return np.clip(executed, -1.0, 1.0).astype(np.float32), np.clip(clean, -1.0, 1.0).astype(np.float32)

    def plan(self) -> np.ndarray:
        raise NotImplementedError

    def move(
        self, goal_pos: np.ndarray, gripper: float, speed: float = 1.0, goal_quat_wxyz: np.ndarray = DOWN_QUAT_WXYZ
    ) -> np.ndarray:
        """Action that moves the TCP target towards `goal_pos` (at most `speed` of full scale per step)."""
        delta = (np.asarray(goal_pos) - self.env.target_pos) / TRANSLATION_SCALE
        norm = np.linalg.norm(delta)
        if norm > speed:
            delta *= speed / norm
        rotation = rotation_error(goal_quat_wxyz, self.env.target_quat) / ROTATION_SCALE
        return np.concatenate([delta, np.clip(rotation, -1, 1), [gripper]])

    def tcp(self) -> np.ndarray:
        return self.env.arm_state().tcp_pos_world

    def xy_error(self, point: np.ndarray) -> float:
        return float(np.linalg.norm(self.tcp()[:2] - np.asarray(point)[:2]))
