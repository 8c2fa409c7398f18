"""Petri dish de-lidding: grip the 5 mm lid rim just above the dish holder and lift the lid off the dish."""

from __future__ import annotations

import numpy as np

from sim.base_task import LabTask
from sim.mjcf import geom, plate_with_holes, ring
from sim.rotations import matrix_from_quat

DISH_RADIUS = 0.0175
DISH_HEIGHT = 0.014
LID_RIM_INNER = 0.0178
LID_RIM_THICKNESS = 0.0016
LID_RIM_DEPTH = 0.0045  # the skirt reaches from the lid top down to 9.5 mm above the table
HOLDER_HEIGHT = 0.008
HOLDER_HOLE_HALF = 0.0205
DISH_NOMINAL = np.array([0.45, 0.0])
LIFT_CLEARANCE = 0.03  # m the lid must be lifted above the dish top


class PetriDishDelid(LabTask):
    """Lift the lid off a 35 mm Petri dish that sits in a holder, leaving the dish in place.

    Success: the lid's rim bottom is at least 30 mm above the dish top while the dish stays seated (its centre
    within 3 mm of the seated height, tilt under 0.1 rad). Tolerance: the skirt is 4.5 mm tall and ends 1.5 mm
    above the holder, so the fingertips must close in a band about 3.5 mm high (TCP height within about
    +-1.5 mm of the band's centre) and within about 5 mm of the dish axis; lower, the pads strike the
    holder or pinch the dish; higher, they slip over the rim. Failure modes: low-height contact (pads touch
    holder, table or dish; or the dish is lifted with the lid), misalignment (the jaw closes beside the rim or
    presses on the lid top), premature release (the lid is dropped after lifting), collision (the lid is
    knocked off the dish).
    """

    name = "petri_dish_delid"
    short_name = "PD"
    snapshot_steps = 20
    expert = "sim.experts.petri_dish_delid:PetriDishDelidExpert"
    instruction = "Remove the lid from the Petri dish and hold it above the dish."
    tool = "gripper"
    default_max_steps = 150
    takeover_margin_steps = 50  # about 1.5x the expert's mean length
    side_camera_pos = np.array([0.60, -0.17, 0.17])
    side_camera_target = np.array([0.45, 0.0, 0.012])

    def objects_xml(self) -> str:
        holder = plate_with_holes("holder", [0.0], HOLDER_HOLE_HALF, 0.035, 0.035, HOLDER_HEIGHT, "0.3 0.5 0.45 1")
        skirt = ring(
            "lid_rim",
            LID_RIM_INNER,
            LID_RIM_THICKNESS,
            -LID_RIM_DEPTH,
            0.0,
            16,
            "0.7 0.85 0.95 0.85",
            mass="0.0003",
            condim="4",
            friction="1.0 0.005 0.0001",
        )
        x, y = DISH_NOMINAL
        return f"""
<body name="dish_holder" pos="{x} {y} 0">{holder}</body>
<body name="dish_base" pos="{x} {y} {DISH_HEIGHT / 2 + 0.0002}">
  <freejoint name="dish_base_free"/>
  {
            geom(
                "dish_wall",
                "cylinder",
                (DISH_RADIUS, DISH_HEIGHT / 2),
                mass="0.03",
                friction="0.3 0.005 0.0001",
                rgba="0.78 0.86 0.9 1",
            )
        }
  {
            geom(
                "dish_agar",
                "cylinder",
                (DISH_RADIUS - 0.0012, 0.0003),
                (0, 0, DISH_HEIGHT / 2),
                contype="0",
                conaffinity="0",
                rgba="0.92 0.72 0.35 1",
            )
        }
</body>
<body name="dish_lid" pos="{x} {y} {DISH_HEIGHT + 0.0004}">
  <freejoint name="dish_lid_free"/>
  {
            geom(
                "lid_top",
                "cylinder",
                (LID_RIM_INNER + LID_RIM_THICKNESS, 0.001),
                (0, 0, 0.001),
                mass="0.003",
                friction="0.3 0.005 0.0001",
                rgba="0.7 0.85 0.95 0.85",
            )
        }
  {skirt}
</body>"""

    def setup(self) -> None:
        self.base_body = self.model.body("dish_base").id
        self.lid_body = self.model.body("dish_lid").id
        self.lid_geoms = self.geoms_of("dish_lid")
        self.lid_top_geom = self.geoms_named("lid_top")
        self.base_geoms = self.geoms_of("dish_base")
        self.left_pad, self.right_pad = self.geoms_named("finger_left_pad"), self.geoms_named("finger_right_pad")
        self.pad_geoms = np.concatenate([self.left_pad, self.right_pad])
        self.holder_geoms = self.geoms_named("holder_")
        self.table_geoms = self.geoms_named("table")

    def randomised_groups(self) -> list[list[str]]:
        return [["dish_holder", "dish_base", "dish_lid"]]

    def on_reset(self) -> None:
        self.lid_was_lifted = False
        self.free_steps_after_lift = 0
        self.base_start = None

    # ----- geometry ----------------------------------------------------------------------------------------
    def lid_pos(self) -> np.ndarray:
        return self.data.xpos[self.lid_body].copy()

    def base_pos(self) -> np.ndarray:
        return self.data.xpos[self.base_body].copy()

    def lid_tilt(self) -> float:
        return float(np.arccos(np.clip(matrix_from_quat(self.data.xquat[self.lid_body])[2, 2], -1, 1)))

    def base_tilt(self) -> float:
        return float(np.arccos(np.clip(matrix_from_quat(self.data.xquat[self.base_body])[2, 2], -1, 1)))

    def dish_top_z(self) -> float:
        return float(self.base_pos()[2] + DISH_HEIGHT / 2)

    def lid_lift(self) -> float:
        """Height of the rim's bottom above the dish top (negative while the lid sits on the dish)."""
        return float(self.lid_pos()[2] - LID_RIM_DEPTH - self.dish_top_z())

    def grasped(self) -> bool:
        return self.touching(self.left_pad, self.lid_geoms) and self.touching(self.right_pad, self.lid_geoms)

    def base_seated(self) -> bool:
        return abs(self.base_pos()[2] - (DISH_HEIGHT / 2 + 0.0002)) < 0.003 and self.base_tilt() < 0.1

    # ----- task logic --------------------------------------------------------------------------------------
    def update(self) -> None:
        if self.base_start is None:
            self.base_start = self.base_pos()
        grasped = self.grasped()
        if self.touching(self.pad_geoms, np.concatenate([self.holder_geoms, self.table_geoms, self.base_geoms])):
            self.record_event("low-height contact")
        if self.touching(self.pad_geoms, self.lid_top_geom) and not grasped:
            self.record_event("misalignment")
        if self.lid_lift() > 0.005 and grasped:
            self.lid_was_lifted = True
        if self.base_pos()[2] > DISH_HEIGHT / 2 + 0.006:
            self.fail("low-height contact" if "low-height contact" in self.events else "collision")
        off_axis = np.linalg.norm(self.lid_pos()[:2] - self.base_pos()[:2])
        if not grasped and self.lid_was_lifted:
            self.free_steps_after_lift += 1
            if self.free_steps_after_lift >= 3:
                self.fail("premature release")
        elif not self.lid_was_lifted and off_axis > 0.008 and not grasped:
            self.fail("collision")
        else:
            self.free_steps_after_lift = 0

    def is_success(self) -> bool:
        return self.lid_lift() >= LIFT_CLEARANCE and self.base_seated()

    def diagnose_timeout(self) -> str:
        if self.lid_tilt() > 0.2:
            return "misalignment"
        return "timeout"

    def in_trouble(self) -> bool:
        cocked = self.lid_tilt() > 0.3 and not self.grasped()
        return cocked or not self.base_seated()

    def shaped_terms(self) -> dict[str, float]:
        tcp = self.arm_state().tcp_pos_world
        grasp_point = self.lid_pos() + np.array([0, 0, LID_RIM_DEPTH / 2 - 0.0045 + 0.010])
        return {
            "reach": -float(np.linalg.norm(tcp - grasp_point)),
            "grasped": float(self.grasped()),
            "lid_lift": float(np.clip(self.lid_lift(), 0.0, 0.1)),
            "dish_seated": float(self.base_seated()),
        }

    def object_positions(self) -> dict[str, np.ndarray]:
        return {
            "lid": self.lid_pos(),
            "dish": self.base_pos(),
            "holder": self.data.xpos[self.model.body("dish_holder").id].copy(),
        }

    def mask_parts(self) -> list[tuple[str, np.ndarray]]:
        return [
            ("lid", self.lid_geoms),
            ("dish", self.base_geoms),
            ("fingers", self.pad_geoms),
        ]
