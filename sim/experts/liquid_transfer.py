"""Scripted expert for liquid transfer: aspirate in the reservoir, dispense in the well, each after a dwell."""

from __future__ import annotations

import numpy as np

from sim.experts.base import CLOSE, OPEN, ScriptedExpert
from sim.tasks.liquid_transfer import (
    PLATE_HEIGHT,
    RESERVOIR_HEIGHT,
    STROKE_UL,
    SUCCESS_UL,
    LiquidTransfer,
)

CLEARANCE = 0.015  # m the tip end travels above the rims
ALIGN = 0.0006  # m of axis error allowed before going down into a container
# Steps the tip end stays put, submerged or in the well, before a button is pressed: at least a chunk's
# length, so that no chunk that starts before the tip is in place holds a press a clone could fire early.
DWELL = 10


class LiquidTransferExpert(ScriptedExpert):
    env: LiquidTransfer

    def plan(self) -> np.ndarray:
        env = self.env
        hold = 0.0  # neither button: the plunger stays where it is
        reservoir = env.reservoir_center()
        depth_goal = max(env.surface_z() - 0.005, 0.003)
        if env.tip_ul > 0 and env.tip_ul + env.target_ul >= SUCCESS_UL:
            if env.tip_submerged() and env.settled_steps < 2 * DWELL:  # the stroke done, wait before withdrawing
                return self.move(np.array([*reservoir[:2], depth_goal]), hold, speed=0.3)
            target = env.target_center()
            if env.well_index() == 1 and env.tip_end()[2] < PLATE_HEIGHT - 0.004:
                return self.move(env.target_pos, CLOSE if env.settled_steps >= DWELL else hold)
            return self._enter(target, PLATE_HEIGHT, target[2] + 0.006, hold)
        if env.tip_submerged():
            # Release only when a full stroke can still come in; otherwise press first (expels into the reservoir).
            refill = env.tip_ul + env.plunger * STROKE_UL >= SUCCESS_UL
            press = (OPEN if refill else CLOSE) if env.settled_steps >= DWELL else hold
            return self.move(np.array([*reservoir[:2], depth_goal]), press, speed=0.3)
        return self._enter(reservoir, RESERVOIR_HEIGHT, depth_goal, hold)

    def _enter(self, center: np.ndarray, rim: float, depth_goal: float, hold: float) -> np.ndarray:
        """Travel above the rim, align over `center`, then descend to `depth_goal` (tip end height)."""
        tip = self.env.tip_end()
        offset = self.env.target_pos - tip  # follow the tip end, not the commanded TCP target
        error = float(np.linalg.norm(tip[:2] - center[:2]))
        travel_z = RESERVOIR_HEIGHT + CLEARANCE  # above every rim on the table
        if error > ALIGN:
            if tip[2] < travel_z - 0.005 and error > 0.002:
                return self.move(np.array([tip[0], tip[1], travel_z]) + offset, hold)
            goal_z = travel_z if error > 0.003 else max(tip[2], rim + 0.003)
            return self.move(np.array([*center[:2], goal_z]) + offset, hold)
        speed = 1.0 if tip[2] > rim + 0.005 else 0.35
        return self.move(np.array([*center[:2], depth_goal]) + offset, hold, speed=speed)
