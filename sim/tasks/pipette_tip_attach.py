"""Pipette tip attachment: press the pipette nozzle straight down into a racked tip until it seats, then lift."""

from __future__ import annotations

import mujoco
import numpy as np

from sim.base_task import LabTask
from sim.mjcf import geom, plate_with_holes

TIP_SPACING = 0.014
RACK_HEIGHT = 0.03
RACK_HOLE_HALF = 0.0035
COLLAR_RADIUS = 0.0048
COLLAR_HALF = 0.004
BODY_RADIUS = 0.0025
BODY_HALF = 0.0125
NOZZLE_RADIUS = 0.0032
ALIGN_TOLERANCE = 0.001  # m between nozzle and tip axes for the tip to seat
SEAT_DEPTH = 0.005  # m the nozzle must enter the collar to seat the tip
CRUSH_DEPTH = 0.008  # m beyond which pressing crushes the tip into the rack
LIFT_CLEARANCE = 0.02  # m the tip's end must clear the rack top
RACK_NOMINAL = np.array([0.45, 0.0])
TIP_COUNT = 3


class PipetteTipAttach(LabTask):
    """Seat a tip from the rack on the pipette nozzle the robot holds, then lift it out of the rack.

    The nozzle passes into a tip's collar; the tip seats (a weld latches it to the nozzle) when the nozzle is
    inserted 5 to 8 mm with its axis within 1.0 mm of the tip's. Success: a seated tip lifted with its end
    20 mm above the rack. Tolerance: 1.0 mm radial, 5-8 mm insertion depth. Failure modes: insertion error
    (the nozzle enters a collar more than 1 mm off axis and presses the rim), collision (pressed deeper than
    8 mm, crushing the tip), low-height contact (the nozzle strikes the rack top between tips), misalignment
    (the time ran out with the nozzle hovering off a tip's axis). The gripper channel has no effect: the
    fingers keep holding the pipette.
    """

    name = "pipette_tip_attach"
    short_name = "PT"
    execute_steps = 3  # the paper replans the pipette task every three actions
    snapshot_steps = 18
    expert = "sim.experts.pipette_tip_attach:PipetteTipAttachExpert"
    instruction = "Attach a pipette tip from the rack onto the pipette."
    tool = "pipette"
    default_max_steps = 150
    takeover_margin_steps = 50  # about 1.5x the expert's mean length
    workspace_z_min = 0.02
    side_camera_pos = np.array([0.60, -0.16, 0.16])
    side_camera_target = np.array([0.45, 0.0, 0.03])

    def objects_xml(self) -> str:
        offsets = [(index - (TIP_COUNT - 1) / 2) * TIP_SPACING for index in range(TIP_COUNT)]
        rack = plate_with_holes("tip_rack", offsets, RACK_HOLE_HALF, 0.012, 0.03, RACK_HEIGHT, "0.25 0.3 0.7 1")
        x, y = RACK_NOMINAL
        # Tips are opaque: translucent geoms cost the renderer a separate sorted pass (about 1 ms per step here).
        tips = []
        for index, dy in enumerate(offsets):
            tips.append(f"""
<body name="tip{index}" pos="{x} {y + dy} {RACK_HEIGHT + COLLAR_HALF + 0.0003}">
  <freejoint name="tip{index}_free"/>
  {
                geom(
                    f"tip{index}_collar",
                    "cylinder",
                    (COLLAR_RADIUS, COLLAR_HALF),
                    mass="0.0003",
                    contype="4",
                    conaffinity="2",
                    rgba="0.85 0.9 1.0 1",
                )
            }
  {
                geom(
                    f"tip{index}_body",
                    "cylinder",
                    (BODY_RADIUS, BODY_HALF),
                    (0, 0, -COLLAR_HALF - BODY_HALF),
                    mass="0.0002",
                    contype="4",
                    conaffinity="2",
                    rgba="0.85 0.9 1.0 1",
                )
            }
</body>""")
        return f'<body name="tip_rack" pos="{x} {y} 0">{rack}</body>' + "".join(tips)

    def extra_xml(self) -> str:
        welds = "\n".join(
            f'<weld name="seat{index}" body1="pipette" body2="tip{index}" active="false"/>'
            f'<weld name="rack_hold{index}" body1="tip_rack" body2="tip{index}"/>'
            for index in range(TIP_COUNT)
        )
        return f"<equality>{welds}</equality>"

    def setup(self) -> None:
        self.tip_bodies = [self.model.body(f"tip{index}").id for index in range(TIP_COUNT)]
        self.seat_ids = [self.model.equality(f"seat{index}").id for index in range(TIP_COUNT)]
        # Racked tips are held by welds rather than contacts: 48 resting contacts tripled the physics cost.
        self.hold_ids = [self.model.equality(f"rack_hold{index}").id for index in range(TIP_COUNT)]
        self.pipette_body = self.model.body("pipette").id
        self.tcp_site = self.model.site("tcp").id
        self.nozzle_geom = self.geoms_named("pipette_nozzle")
        self.rack_geoms = self.geoms_named("tip_rack_")
        self.rack_body = self.model.body("tip_rack").id

    def randomised_groups(self) -> list[list[str]]:
        return [["tip_rack", *[f"tip{index}" for index in range(TIP_COUNT)]]]

    def on_reset(self) -> None:
        self.seated: int | None = None
        self.data.eq_active[self.seat_ids] = 0
        self.data.eq_active[self.hold_ids] = 1

    # ----- geometry ----------------------------------------------------------------------------------------
    def nozzle_end(self) -> np.ndarray:
        return self.data.site_xpos[self.tcp_site].copy()

    def tip_top(self, index: int) -> np.ndarray:
        body = self.tip_bodies[index]
        return self.data.xpos[body] + self.data.xmat[body].reshape(3, 3)[:, 2] * COLLAR_HALF

    def tip_end_z(self, index: int) -> float:
        body = self.tip_bodies[index]
        axis = self.data.xmat[body].reshape(3, 3)[:, 2]
        return float((self.data.xpos[body] - axis * (COLLAR_HALF + 2 * BODY_HALF))[2])

    def nearest_tip(self) -> int:
        nozzle = self.nozzle_end()
        return int(np.argmin([np.linalg.norm(self.tip_top(i)[:2] - nozzle[:2]) for i in range(TIP_COUNT)]))

    def insertion(self, index: int) -> tuple[float, float]:
        """(radial offset, depth) of the nozzle end relative to tip `index`'s top centre."""
        nozzle, top = self.nozzle_end(), self.tip_top(index)
        return float(np.linalg.norm(nozzle[:2] - top[:2])), float(top[2] - nozzle[2])

    # ----- task logic --------------------------------------------------------------------------------------
    def update(self) -> None:
        if self.touching(self.nozzle_geom, self.rack_geoms):
            self.record_event("low-height contact")
        if self.seated is not None:
            return
        for index in range(TIP_COUNT):
            radial, depth = self.insertion(index)
            if radial > COLLAR_RADIUS + NOZZLE_RADIUS or depth <= 0.0005:
                continue
            if radial > ALIGN_TOLERANCE:
                self.fail("insertion error")
            elif depth > CRUSH_DEPTH:
                self.fail("collision")
            elif depth >= SEAT_DEPTH:
                self._seat(index)
            return

    def _seat(self, index: int) -> None:
        """Latch tip `index` to the pipette where it is now (the weld holds the current relative pose)."""
        pipette, tip = self.pipette_body, self.tip_bodies[index]
        rot_pipette = self.data.xmat[pipette].reshape(3, 3)
        rel_pos = rot_pipette.T @ (self.data.xpos[tip] - self.data.xpos[pipette])
        inverse = np.zeros(4)
        mujoco.mju_negQuat(inverse, self.data.xquat[pipette])
        rel_quat = np.zeros(4)
        mujoco.mju_mulQuat(rel_quat, inverse, self.data.xquat[tip])
        eq = self.seat_ids[index]
        self.model.eq_data[eq, 0:3] = 0.0
        self.model.eq_data[eq, 3:6] = rel_pos
        self.model.eq_data[eq, 6:10] = rel_quat
        self.model.eq_data[eq, 10] = 1.0
        self.data.eq_active[eq] = 1
        self.data.eq_active[self.hold_ids[index]] = 0
        self.seated = index

    def is_success(self) -> bool:
        return self.seated is not None and self.tip_end_z(self.seated) > RACK_HEIGHT + LIFT_CLEARANCE

    def diagnose_timeout(self) -> str:
        if self.seated is None:
            radial, depth = self.insertion(self.nearest_tip())
            if radial > ALIGN_TOLERANCE and radial < 0.005 and depth > -0.01:
                return "misalignment"
        return "timeout"

    def in_trouble(self) -> bool:
        radial, depth = self.insertion(self.nearest_tip())
        return self.seated is None and depth > -0.002 and ALIGN_TOLERANCE < radial < 0.008  # about to strike

    def shaped_terms(self) -> dict[str, float]:
        radial, depth = self.insertion(self.nearest_tip())
        return {
            "radial_offset": -radial,
            "insertion_depth": float(np.clip(depth, 0.0, CRUSH_DEPTH)),
            "seated": float(self.seated is not None),
            "lift": float(self.tip_end_z(self.seated) - RACK_HEIGHT) if self.seated is not None else 0.0,
        }

    def object_positions(self) -> dict[str, np.ndarray]:
        positions = {f"tip{index}": self.tip_top(index) for index in range(TIP_COUNT)}
        positions["nozzle"] = self.nozzle_end()
        positions["tip_rack"] = self.data.xpos[self.rack_body].copy()
        return positions

    def mask_parts(self) -> list[tuple[str, np.ndarray]]:
        return [
            ("tips", self.geoms_named("tip")[~np.isin(self.geoms_named("tip"), self.rack_geoms)]),
            ("nozzle", np.concatenate([self.nozzle_geom, self.geoms_named("pipette_barrel")])),
            ("rack", self.rack_geoms),
        ]
