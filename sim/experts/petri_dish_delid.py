"""Scripted expert for Petri dish de-lidding: centre over the dish, close on the rim above the holder, lift."""

from __future__ import annotations

import numpy as np

from sim.experts.base import CLOSE, OPEN, ScriptedExpert
from sim.tasks.petri_dish_delid import LID_RIM_DEPTH, LIFT_CLEARANCE, PetriDishDelid

FINGERTIP_BELOW_TCP = 0.010
# Close with the fingertips 2.5 mm above the rim's bottom edge: inside the 3.5 mm band over the holder.
TIP_ABOVE_RIM_BOTTOM = 0.0025
HOVER = 0.05


class PetriDishDelidExpert(ScriptedExpert):
    env: PetriDishDelid

    def plan(self) -> np.ndarray:
        env = self.env
        tcp = self.tcp()
        lid = env.lid_pos()
        opening = env.arm_state().gripper_opening
        grasp_point = lid + np.array([0, 0, -LID_RIM_DEPTH + TIP_ABOVE_RIM_BOTTOM + FINGERTIP_BELOW_TCP])
        if env.grasped():
            lift_goal = np.array([lid[0], lid[1], env.dish_top_z() + LID_RIM_DEPTH + LIFT_CLEARANCE + 0.02])
            return self.move(tcp + (lift_goal - lid), CLOSE, speed=0.6)
        aligned = self.xy_error(grasp_point) < 0.0015
        at_height = abs(tcp[2] - grasp_point[2]) < 0.0015
        if aligned and at_height and opening > 0.03:
            return self.move(grasp_point, CLOSE, speed=0.2)
        if opening < 0.06:
            return self.move(tcp + np.array([0, 0, 0.0 if aligned and at_height else 0.006]), OPEN)
        if aligned:
            return self.move(grasp_point, OPEN, speed=1.0 if tcp[2] > grasp_point[2] + 0.02 else 0.3)
        hover = grasp_point + np.array([0, 0, HOVER])
        if tcp[2] < hover[2] - 0.01 and self.xy_error(grasp_point) > 0.01:
            return self.move(np.array([tcp[0], tcp[1], hover[2]]), OPEN)
        return self.move(hover, OPEN)
