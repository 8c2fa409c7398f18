"""Scripted expert for pipette tip attachment: centre the nozzle over the middle tip, press in, lift."""

from __future__ import annotations

import numpy as np

from sim.experts.base import OPEN, ScriptedExpert
from sim.tasks.pipette_tip_attach import ALIGN_TOLERANCE, SEAT_DEPTH, TIP_COUNT, PipetteTipAttach

HOVER = 0.02  # m above the tip top while aligning
ALIGN = 0.0003  # m of axis error allowed before pressing down


class PipetteTipAttachExpert(ScriptedExpert):
    env: PipetteTipAttach

    def plan(self) -> np.ndarray:
        env = self.env
        nozzle = env.nozzle_end()
        offset = env.target_pos - nozzle
        if env.seated is not None:
            return self.move(nozzle + np.array([0, 0, 0.03]) + offset, OPEN, speed=0.6)
        top = env.tip_top(TIP_COUNT // 2)
        radial, depth = env.insertion(TIP_COUNT // 2)
        if radial > ALIGN:
            if depth > -0.002 and radial > 0.5 * ALIGN_TOLERANCE:
                # Too low to slide sideways: rise first.
                return self.move(np.array([*nozzle[:2], top[2] + HOVER]) + offset, OPEN, speed=0.5)
            goal_z = top[2] + HOVER if radial > 0.004 else nozzle[2]
            return self.move(np.array([*top[:2], goal_z]) + offset, OPEN)
        goal = np.array([*top[:2], top[2] - SEAT_DEPTH - 0.0015])
        speed = 1.0 if depth < -0.012 else 0.2
        return self.move(goal + offset, OPEN, speed=speed)
