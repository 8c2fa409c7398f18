"""Centrifuge tube loading: pick a 12 mm tube from its rack and insert it upright into the marked rotor slot."""

from __future__ import annotations

import numpy as np

from sim.base_task import LabTask
from sim.mjcf import geom, plate_with_holes
from sim.rotations import matrix_from_quat

TUBE_RADIUS = 0.006
TUBE_HALF_LENGTH = 0.03
SLOT_HALF = 0.0075  # square slot, 15 mm wide: 1.5 mm clearance around the tube
ROTOR_HEIGHT = 0.04
RACK_HEIGHT = 0.03
SLOT_SPACING = 0.025
SOURCE_NOMINAL = np.array([0.40, -0.10])
ROTOR_NOMINAL = np.array([0.46, 0.07])
SEATED_TILT = 0.15  # rad: upright enough to count as loaded
FALLEN_TILT = 0.6  # rad: the tube has toppled


class CentrifugeTubeLoad(LabTask):
    """Pick the tube from the source rack and load it into the orange-marked slot of the rotor.

    Success: the tube stands in the marked slot (axis within 3 mm of the slot centre, which the 1.5 mm
    clearance of the 15 mm slot enforces), its bottom within 5 mm of the slot floor, tilt under 0.15 rad,
    released (no pad contact, jaw open by more than 4 mm around it). Getting the tube in requires placing its
    axis within the 1.5 mm clearance before descending; the rotor top is 40 mm high, so a misaligned tube
    lands on it. Failure modes: premature release (dropped away from the rotor), misalignment (released on
    the rotor top or toppled there), insertion error (in the slot but jammed high or tilted), low-height
    contact (pads touch the rotor top, rack or table), collision (tube knocked over before it was carried).
    """

    name = "centrifuge_tube_load"
    short_name = "CT"
    snapshot_steps = 50
    expert = "sim.experts.centrifuge_tube_load:CentrifugeTubeLoadExpert"
    version = 2  # 2: in_trouble() spares a tube entering or resting over the slot; the jam count is a run
    instruction = "Pick up the centrifuge tube and load it into the marked slot of the rotor."
    tool = "gripper"
    default_max_steps = 220
    takeover_margin_steps = 90  # about 1.5x the expert's mean length
    side_camera_pos = np.array([0.64, -0.26, 0.24])
    side_camera_target = np.array([0.43, -0.015, 0.02])

    def objects_xml(self) -> str:
        rack = plate_with_holes("source_rack", [0.0], 0.0085, 0.02, 0.02, RACK_HEIGHT, "0.35 0.55 0.8 1")
        rotor = plate_with_holes(
            "rotor", [-SLOT_SPACING, 0.0, SLOT_SPACING], SLOT_HALF, 0.024, 0.05, ROTOR_HEIGHT, "0.55 0.57 0.6 1"
        )
        marker = "\n".join(
            geom(
                f"slot_marker{i}",
                "box",
                size,
                (*pos, ROTOR_HEIGHT + 0.0005),
                contype="0",
                conaffinity="0",
                rgba="1 0.5 0.05 1",
            )
            for i, (size, pos) in enumerate(
                [
                    ((0.0115, 0.002, 0.0005), (0, SLOT_HALF + 0.002)),
                    ((0.0115, 0.002, 0.0005), (0, -SLOT_HALF - 0.002)),
                    ((0.002, 0.0075, 0.0005), (SLOT_HALF + 0.002, 0)),
                    ((0.002, 0.0075, 0.0005), (-SLOT_HALF - 0.002, 0)),
                ]
            )
        )
        return f"""
<body name="source_rack" pos="{SOURCE_NOMINAL[0]} {SOURCE_NOMINAL[1]} 0">{rack}</body>
<body name="rotor" pos="{ROTOR_NOMINAL[0]} {ROTOR_NOMINAL[1]} 0">
  {rotor}
  {marker}
  {
            geom(
                "slot_floor",
                "box",
                (SLOT_HALF, SLOT_HALF, 0.0003),
                (0, 0, 0.0003),
                contype="0",
                conaffinity="0",
                rgba="0.15 0.15 0.18 1",
            )
        }
</body>
<body name="tube" pos="{SOURCE_NOMINAL[0]} {SOURCE_NOMINAL[1]} {TUBE_HALF_LENGTH + 0.0005}">
  <freejoint name="tube_free"/>
  {
            geom(
                "tube_body",
                "cylinder",
                (TUBE_RADIUS, TUBE_HALF_LENGTH),
                mass="0.01",
                condim="4",
                friction="1.0 0.005 0.0001",
                rgba="0.95 0.9 0.55 1",
            )
        }
  {
            geom(
                "tube_cap",
                "cylinder",
                (TUBE_RADIUS + 0.0006, 0.004),
                (0, 0, TUBE_HALF_LENGTH - 0.0035),
                mass="0.001",
                condim="4",
                friction="1.0 0.005 0.0001",
                rgba="0.85 0.2 0.2 1",
            )
        }
</body>"""

    def setup(self) -> None:
        self.tube_body = self.model.body("tube").id
        self.rotor_body = self.model.body("rotor").id
        self.rack_body = self.model.body("source_rack").id
        self.tube_geoms = self.geoms_of("tube")
        self.left_pad, self.right_pad = self.geoms_named("finger_left_pad"), self.geoms_named("finger_right_pad")
        self.pad_geoms = np.concatenate([self.left_pad, self.right_pad])
        self.rotor_geoms = self.geoms_named("rotor_")
        self.rack_geoms = self.geoms_named("source_rack_")
        self.table_geoms = self.geoms_named("table")
        self.arm_geoms = np.flatnonzero(self.model.geom_contype == 2)

    def randomised_groups(self) -> list[list[str]]:
        return [["source_rack", "tube"], ["rotor"]]

    def on_reset(self) -> None:
        self.was_carried = False  # the tube has been lifted clear of the source rack
        self.jam_steps = 0  # consecutive steps the grasped tube has pressed on the rotor off the slot

    # ----- geometry ----------------------------------------------------------------------------------------
    def slot_center(self) -> np.ndarray:
        """World position of the marked slot's floor centre."""
        return self.data.xpos[self.rotor_body].copy()

    def tube_axis(self) -> np.ndarray:
        return matrix_from_quat(self.data.xquat[self.tube_body])[:, 2]

    def tube_tilt(self) -> float:
        return float(np.arccos(np.clip(abs(self.tube_axis()[2]), -1, 1)))

    def tube_bottom(self) -> np.ndarray:
        return self.data.xpos[self.tube_body] - TUBE_HALF_LENGTH * self.tube_axis()

    def tube_top(self) -> np.ndarray:
        return self.data.xpos[self.tube_body] + TUBE_HALF_LENGTH * self.tube_axis()

    def grasped(self) -> bool:
        return self.touching(self.left_pad, self.tube_geoms) and self.touching(self.right_pad, self.tube_geoms)

    def slot_error_xy(self) -> float:
        return float(np.linalg.norm(self.data.xpos[self.tube_body, :2] - self.slot_center()[:2]))

    def over_slot(self) -> bool:
        """The tube's axis is close enough to the slot's centre that the tube overlaps the slot's opening."""
        return self.slot_error_xy() < SLOT_HALF + TUBE_RADIUS

    def in_slot_region(self) -> bool:
        return self.slot_error_xy() < SLOT_HALF + 0.002 and self.tube_bottom()[2] < ROTOR_HEIGHT - 0.005

    # ----- task logic --------------------------------------------------------------------------------------
    def update(self) -> None:
        grasped = self.grasped()
        if grasped and self.tube_bottom()[2] > RACK_HEIGHT + 0.005:
            self.was_carried = True
        if self.touching(self.pad_geoms, np.concatenate([self.rotor_geoms, self.rack_geoms, self.table_geoms])):
            self.record_event("low-height contact")
        jammed = grasped and self.touching(self.tube_geoms, self.rotor_geoms) and not self.in_slot_region()
        self.jam_steps = self.jam_steps + 1 if jammed else 0
        if self.tube_tilt() > FALLEN_TILT and not grasped:
            near_rotor = np.linalg.norm(self.data.xpos[self.tube_body, :2] - self.slot_center()[:2]) < 0.04
            if not self.was_carried:
                self.fail("collision")
            elif near_rotor:
                self.fail("misalignment")
            else:
                self.fail("premature release")
        elif self.was_carried and not grasped and self.tube_bottom()[2] < 0.004 and not self.in_slot_region():
            self.fail("premature release")

    def is_success(self) -> bool:
        released = not self.touching(self.pad_geoms, self.tube_geoms)
        jaw_clear = self.arm_state().gripper_opening > 2 * TUBE_RADIUS + 0.004
        return (
            self.slot_error_xy() < 0.003
            and self.tube_bottom()[2] < 0.005
            and self.tube_tilt() < SEATED_TILT
            and released
            and jaw_clear
        )

    def diagnose_timeout(self) -> str:
        if self.in_slot_region():
            return "insertion error"
        on_rotor = self.tube_bottom()[2] > ROTOR_HEIGHT - 0.003 and self.slot_error_xy() < 0.04
        if on_rotor and not self.grasped():
            return "misalignment"
        return "timeout"

    def in_trouble(self) -> bool:
        """A released tube resting on the rotor off the slot, a tube tilted other than while it enters the
        slot, or the grasped tube pressed on the rotor off the slot for more than 5 steps in a row. A tube
        released over the slot's opening can still slide in, and tilts as it does: on the evaluation seeds
        the shipped prior succeeds 3 times in 50, each time after 27-67 such steps (3 of the 6 episodes that
        released it there succeeded), and the tube it leaves off the slot never went in (0 of 5)."""
        bottom = self.tube_bottom()[2]
        resting_on_rotor = not self.grasped() and self.was_carried and bottom > ROTOR_HEIGHT - 0.003
        entering = self.over_slot() and bottom < ROTOR_HEIGHT
        tilted = self.tube_tilt() > 0.3 and not entering
        return (resting_on_rotor and not self.over_slot()) or tilted or self.jam_steps > 5

    def shaped_terms(self) -> dict[str, float]:
        tcp = self.arm_state().tcp_pos_world
        grasp_point = self.tube_top() - 0.004 * self.tube_axis()
        return {
            "reach": -float(np.linalg.norm(tcp - grasp_point)),
            "grasped": float(self.grasped()),
            "lift": float(np.clip(self.tube_bottom()[2], 0.0, 0.1)),
            "slot_alignment": -self.slot_error_xy(),
            "insertion_depth": float(np.clip(ROTOR_HEIGHT - self.tube_bottom()[2], 0.0, ROTOR_HEIGHT)),
            "upright": -self.tube_tilt(),
        }

    def object_positions(self) -> dict[str, np.ndarray]:
        return {
            "tube": self.data.xpos[self.tube_body].copy(),
            "tube_top": self.tube_top(),
            "slot": self.slot_center() + np.array([0, 0, ROTOR_HEIGHT]),
            "source_rack": self.data.xpos[self.rack_body].copy(),
        }

    def mask_parts(self) -> list[tuple[str, np.ndarray]]:
        return [
            ("tube", self.tube_geoms),
            ("slot", self.geoms_named("slot_")),
            ("fingers", self.pad_geoms),
        ]
