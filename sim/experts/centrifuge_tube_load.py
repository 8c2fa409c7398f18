"""Scripted expert for centrifuge tube loading: grasp the tube top, lift, align over the slot, insert, release."""

from __future__ import annotations

import numpy as np

from sim.experts.base import CLOSE, OPEN, ScriptedExpert
from sim.tasks.centrifuge_tube_load import RACK_HEIGHT, ROTOR_HEIGHT, TUBE_RADIUS, CentrifugeTubeLoad

GRASP_BELOW_TOP = 0.005  # m: the TCP sits this far below the tube top, so the pads hold the cap
HOVER = 0.05  # m above the grasp point before descending
ALIGN_TOLERANCE = 0.0008  # m between tube and slot axes before the tube goes down


class CentrifugeTubeLoadExpert(ScriptedExpert):
    env: CentrifugeTubeLoad

    def plan(self) -> np.ndarray:
        env = self.env
        tcp = self.tcp()
        bottom = env.tube_bottom()
        opening = env.arm_state().gripper_opening
        if env.in_slot_region() and bottom[2] < 0.004:
            # Seated: let go, then rise clear.
            if opening < 2 * TUBE_RADIUS + 0.01:
                return self.move(env.target_pos, OPEN)
            return self.move(tcp + np.array([0, 0, 0.03]), OPEN)
        if env.grasped():
            return self._carry(tcp, bottom)
        return self._grasp(tcp, opening)

    def _carry(self, tcp: np.ndarray, bottom: np.ndarray) -> np.ndarray:
        env = self.env
        slot = env.slot_center()
        error_xy = slot[:2] - bottom[:2]
        if not env.was_carried and bottom[2] < RACK_HEIGHT + 0.01:
            return self.move(tcp + np.array([0, 0, RACK_HEIGHT + 0.02 - bottom[2]]), CLOSE)
        above_rotor = bottom[2] > ROTOR_HEIGHT + 0.004
        if np.linalg.norm(error_xy) > ALIGN_TOLERANCE and above_rotor:
            carry_z = ROTOR_HEIGHT + 0.012
            return self.move(tcp + np.array([*error_xy, carry_z - bottom[2]]), CLOSE)
        if np.linalg.norm(error_xy) > 0.0025 and not above_rotor:
            # Caught on the rim: back up and align again.
            return self.move(tcp + np.array([0, 0, 0.01]), CLOSE, speed=0.5)
        return self.move(tcp + np.array([*error_xy, 0.0015 - bottom[2]]), CLOSE, speed=0.6)

    def _grasp(self, tcp: np.ndarray, opening: float) -> np.ndarray:
        env = self.env
        grasp_point = env.tube_top() - GRASP_BELOW_TOP * env.tube_axis()
        hover = grasp_point + np.array([0, 0, HOVER])
        aligned = self.xy_error(grasp_point) < 0.0015
        at_height = tcp[2] < grasp_point[2] + 0.003
        if aligned and at_height and opening > 2 * TUBE_RADIUS - 0.002:
            return self.move(grasp_point, CLOSE, speed=0.3)
        if opening < 0.05:
            # Closed on nothing, or handed over closed: open where we are (rising a little) first.
            return self.move(tcp + np.array([0, 0, 0.005 if not aligned else 0.0]), OPEN)
        if aligned:
            return self.move(grasp_point, OPEN, speed=1.0 if tcp[2] > grasp_point[2] + 0.02 else 0.4)
        if tcp[2] < grasp_point[2] + HOVER - 0.01:
            return self.move(np.array([tcp[0], tcp[1], hover[2]]) if self.xy_error(grasp_point) > 0.01 else hover, OPEN)
        return self.move(hover, OPEN)
