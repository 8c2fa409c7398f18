"""A tiny stand-in environment with the observation contract, for runtime tests without MuJoCo."""

from __future__ import annotations

import numpy as np


class ToyReachEnv:
    """The end effector moves by the action's translation; success when it is within 5 cm of the goal.

    `recoverable()` says False on steps [3, 6) of every episode, so a simulated human steps in there.
    """

    instruction = "reach the goal"

    def __init__(self, image_size: int = 32, max_steps: int = 15) -> None:
        self.image_size, self.max_steps = image_size, max_steps
        self.rng = np.random.default_rng(0)
        self.pos = np.zeros(3)
        self.goal = np.zeros(3)
        self.steps = 0

    def _obs(self) -> dict:
        size = self.image_size
        images = {v: self.rng.integers(0, 256, (size, size, 3), dtype=np.uint8) for v in ("side", "wrist")}
        state = np.concatenate([self.pos, [1.0, 0.0, 0.0, 0.0], [0.04]]).astype(np.float32)
        return {"images": images, "instruction": self.instruction, "state": state}

    def reset(self, seed: int | None = None) -> tuple[dict, dict]:
        self.rng = np.random.default_rng(seed)
        self.pos = np.zeros(3)
        self.goal = self.rng.uniform(-0.1, 0.1, 3)
        self.steps = 0
        return self._obs(), {"success": False, "failure_mode": None}

    def recoverable(self) -> bool:
        return not 3 <= self.steps < 6

    def expert_action(self, obs: dict) -> np.ndarray:
        action = np.zeros(7, dtype=np.float32)
        action[:3] = np.clip((self.goal - self.pos) / 0.02, -1, 1)
        return action

    def step(self, action: np.ndarray) -> tuple[dict, float, bool, bool, dict]:
        self.pos = self.pos + 0.02 * np.clip(np.asarray(action[:3], dtype=np.float64), -1, 1)
        self.steps += 1
        success = bool(np.linalg.norm(self.pos - self.goal) < 0.05)
        truncated = not success and self.steps >= self.max_steps
        info = {"success": success, "failure_mode": "timeout" if truncated else None}
        return self._obs(), float(success), success, truncated, info
