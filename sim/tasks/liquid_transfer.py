"""Precision liquid transfer: aspirate 100 uL from a reservoir with the pipette and dispense it into one well."""

from __future__ import annotations

import numpy as np

from sim.base_task import LabTask
from sim.mjcf import geom, plate_with_holes
from sim.robot import ArmState

STROKE_UL = 100.0  # a full plunger stroke moves this volume
PLUNGER_SPEED = 0.25  # fraction of the stroke per control step: a stroke takes 4 steps (the tip must stay put)
BUTTON = 0.5  # the gripper channel past -0.5 presses the dispense button, past +0.5 the aspirate button
SUCCESS_UL = 95.0
RESERVOIR_HALF = 0.008  # 16 mm square reservoir
RESERVOIR_HEIGHT = 0.035
RESERVOIR_START_UL = 4000.0
WELL_HALF = 0.0035  # 7 mm wells at 9 mm pitch (a 96-well plate); the 4 mm tip leaves 1.5 mm each side
WELL_PITCH = 0.009
PLATE_HEIGHT = 0.012
SUBMERGED = 0.001  # m below the surface before the tip draws liquid
RESERVOIR_NOMINAL = np.array([0.42, -0.08])
PLATE_NOMINAL = np.array([0.47, 0.07])
TIP_LUMEN_AREA = np.pi * 0.0015**2


def _level(volume_ul: float, area: float) -> float:
    return volume_ul * 1e-9 / area


class LiquidTransfer(LabTask):
    """Move 100 uL from the reservoir into the orange-floored well with the tipped pipette the robot holds.

    The pipette is electronic, set to 100 uL, and the gripper channel presses its buttons: below -0.5 the
    dispense button, above +0.5 the aspirate button, in between neither. A press starts the motor's full
    stroke (4 steps, 100 uL), which runs to its stop whatever the channel does meanwhile; the plunger starts
    down, ready to aspirate. The robot's state reports the pipette's aspirated volume, as such a pipette's
    display does, in place of the jaw opening (`tool_reading`: mL, so 0.1 for a full tip; the jaw holds the
    barrel and never moves on this task). The plunger coming up with the tip end at least 1 mm below the
    surface draws liquid; in air it draws air.
    Pressing expels the tip's liquid into whichever container the tip end is inside, else onto the table.
    Success: the target well holds at least 95 uL. Tolerance: the 4 mm tip only enters the 7 mm well with its
    axis within 1.5 mm of the well's (the walls stop it otherwise) and must be 2 mm below the rim to dispense;
    aspirating needs the tip end between 1 mm under the surface and the reservoir floor (about 14 mm of
    liquid). Failure modes: misalignment (dispensed into a neighbouring well or spilled next to the plate),
    premature release (dispensed in transit, or only part of the stroke reached the well), low-height contact
    (tip strikes the reservoir floor or the table), collision (tip strikes a rim or wall).
    """

    name = "liquid_transfer"
    # 2: buttons start the plunger's motor strokes where the gripper channel used to position it (any
    # command short of +1 dispensed), the state's last entry is the tip's volume (the action no longer
    # depends on unseen state), in_trouble() counts a run of wall-contact steps, not every one, and the
    # episode is longer for the expert's dwells (sim/experts/liquid_transfer.py).
    version = 2
    short_name = "PL"
    snapshot_steps = 24
    expert = "sim.experts.liquid_transfer:LiquidTransferExpert"
    instruction = "Transfer 100 uL of liquid from the reservoir into the marked well."
    tool = "pipette_tip"
    default_max_steps = 280  # version 1: 200, before the expert's dwells (its mean episode 69 -> 92 steps)
    takeover_margin_steps = 135  # about 1.5x the expert's mean length
    workspace_z_min = 0.002
    side_camera_pos = np.array([0.62, -0.20, 0.30])
    side_camera_target = np.array([0.445, -0.005, 0.0])

    def objects_xml(self) -> str:
        reservoir = plate_with_holes(
            "reservoir", [0.0], RESERVOIR_HALF, 0.013, 0.013, RESERVOIR_HEIGHT, "0.8 0.85 0.9 0.55"
        )
        plate = plate_with_holes(
            "plate", [-WELL_PITCH, 0.0, WELL_PITCH], WELL_HALF, 0.01, 0.02, PLATE_HEIGHT, "0.92 0.92 0.95 1"
        )
        rx, ry = RESERVOIR_NOMINAL
        px, py = PLATE_NOMINAL
        visual = dict(contype="0", conaffinity="0")
        # An orange frame on the plate top marks the target well (its floor alone hides behind the walls).
        edge, z = WELL_HALF + 0.0008, PLATE_HEIGHT + 0.0004
        target_rim = "\n".join(
            geom(f"target_well_rim{i}", "box", size, (*pos, z), rgba="1 0.5 0.05 1", **visual)
            for i, (size, pos) in enumerate(
                [
                    ((edge, 0.0008, 0.0004), (0, edge)),
                    ((edge, 0.0008, 0.0004), (0, -edge)),
                    ((0.0008, edge, 0.0004), (edge, 0)),
                    ((0.0008, edge, 0.0004), (-edge, 0)),
                ]
            )
        )
        return f"""
<body name="reservoir" pos="{rx} {ry} 0">
  {reservoir}
  {
            geom(
                "source_liquid",
                "box",
                (RESERVOIR_HALF - 0.0002, RESERVOIR_HALF - 0.0002, 0.005),
                (0, 0, 0.005),
                rgba="0.15 0.45 0.95 0.85",
                **visual,
            )
        }
</body>
<body name="well_plate" pos="{px} {py} 0">
  {plate}
  {geom("target_well_floor", "box", (WELL_HALF, WELL_HALF, 0.0003), (0, 0, 0.0003), rgba="1 0.5 0.05 1", **visual)}
  {target_rim}
  {
            geom(
                "target_liquid",
                "box",
                (WELL_HALF - 0.0002, WELL_HALF - 0.0002, 0.0001),
                (0, 0, 0.0007),
                rgba="0.15 0.45 0.95 0.9",
                **visual,
            )
        }
</body>"""

    def setup(self) -> None:
        self.reservoir_body = self.model.body("reservoir").id
        self.plate_body = self.model.body("well_plate").id
        self.tcp_site = self.model.site("tcp").id
        self.source_liquid = self.model.geom("source_liquid").id
        self.target_liquid = self.model.geom("target_liquid").id
        self.tip_liquid_geom = self.model.geom("held_tip_liquid").id
        self.tip_geoms = np.concatenate([self.geoms_named("held_tip"), self.geoms_named("pipette_nozzle")])
        self.table_geoms = self.geoms_named("table")
        self.container_geoms = np.concatenate([self.geoms_named("reservoir_"), self.geoms_named("plate_")])
        self.tip_liquid_z0 = float(self.model.geom_pos[self.tip_liquid_geom][2])

    def randomised_groups(self) -> list[list[str]]:
        return [["reservoir"], ["well_plate"]]

    def on_reset(self) -> None:
        self.source_ul = RESERVOIR_START_UL
        self.tip_ul = 0.0
        self.target_ul = 0.0
        self.wrong_ul = 0.0
        self.spilled_ul = 0.0
        self.plunger = 1.0  # 0 up, 1 down: an electronic pipette stands ready to aspirate
        self.settled_steps = 0  # consecutive steps the tip end has stayed submerged or inside the target well
        self.stroke = 0.0  # the motor's direction while a stroke runs: +1 down (dispense), -1 up (aspirate)
        self.wall_steps = 0
        self._update_visuals()

    # ----- geometry ----------------------------------------------------------------------------------------
    def tip_end(self) -> np.ndarray:
        return self.data.site_xpos[self.tcp_site].copy()

    def reservoir_center(self) -> np.ndarray:
        return self.data.xpos[self.reservoir_body].copy()

    def well_centers(self) -> list[np.ndarray]:
        """Floor centres of the three wells; index 1 is the target."""
        plate = self.data.xpos[self.plate_body]
        return [plate + np.array([0, dy, 0]) for dy in (-WELL_PITCH, 0.0, WELL_PITCH)]

    def target_center(self) -> np.ndarray:
        return self.well_centers()[1]

    def surface_z(self) -> float:
        return _level(self.source_ul, (2 * RESERVOIR_HALF) ** 2)

    def _inside(self, center: np.ndarray, half: float, rim: float) -> bool:
        offset = np.abs(self.tip_end()[:2] - center[:2])
        return bool(np.all(offset < half) and self.tip_end()[2] < rim - 0.002)

    def tip_in_reservoir(self) -> bool:
        return self._inside(self.reservoir_center(), RESERVOIR_HALF, RESERVOIR_HEIGHT)

    def tip_submerged(self) -> bool:
        return self.tip_in_reservoir() and self.tip_end()[2] < self.surface_z() - SUBMERGED

    def well_index(self) -> int | None:
        for index, center in enumerate(self.well_centers()):
            if self._inside(center, WELL_HALF, PLATE_HEIGHT):
                return index
        return None

    def tool_reading(self, arm: ArmState) -> float:
        """The aspirated volume in mL (the pipette's display), where the gripper tasks report the jaw opening."""
        return self.tip_ul / 1000.0

    # ----- task logic --------------------------------------------------------------------------------------
    def on_gripper_command(self, command: float) -> None:
        if self.stroke == 0.0:  # a button starts a stroke towards the stop it is not at
            if command < -BUTTON and self.plunger < 1.0:
                self.stroke = 1.0
            elif command > BUTTON and self.plunger > 0.0:
                self.stroke = -1.0
        new = float(np.clip(self.plunger + self.stroke * PLUNGER_SPEED, 0.0, 1.0))
        if new in (0.0, 1.0):
            self.stroke = 0.0  # at the stop: the motor is done
        stroke_ul = (new - self.plunger) * STROKE_UL
        self.plunger = new
        if stroke_ul < 0 and self.tip_submerged():
            drawn = min(-stroke_ul, self.source_ul)
            self.source_ul -= drawn
            self.tip_ul += drawn
        elif stroke_ul > 0 and self.tip_ul > 0:
            self._dispense(min(stroke_ul, self.tip_ul))

    def _dispense(self, volume_ul: float) -> None:
        self.tip_ul -= volume_ul
        well = self.well_index()
        if well == 1:
            self.target_ul += volume_ul
        elif well is not None:
            self.wrong_ul += volume_ul
            self.fail("misalignment")
        elif self.tip_in_reservoir():
            self.source_ul += volume_ul
        else:
            self.spilled_ul += volume_ul
            near_plate = np.linalg.norm(self.tip_end()[:2] - self.target_center()[:2]) < 0.02
            self.fail("misalignment" if near_plate else "premature release")

    def update(self) -> None:
        if self.touching(self.tip_geoms, self.table_geoms):
            self.record_event("low-height contact")
        if self.touching(self.tip_geoms, self.container_geoms):
            self.wall_steps += 1  # a run of consecutive contact steps: a brush of a rim is no trouble
            self.record_event("collision")
        else:
            self.wall_steps = 0
        settled = self.tip_submerged() or self.well_index() == 1
        self.settled_steps = self.settled_steps + 1 if settled else 0
        self._update_visuals()

    def _update_visuals(self) -> None:
        """Liquid columns follow the volumes (visual geoms only, so resizing them is safe)."""
        level = max(self.surface_z(), 1e-4)
        self.model.geom_size[self.source_liquid][2] = level / 2
        self.model.geom_pos[self.source_liquid][2] = level / 2
        target_level = max(_level(self.target_ul, (2 * WELL_HALF) ** 2), 1e-4)
        self.model.geom_size[self.target_liquid][2] = target_level / 2
        self.model.geom_pos[self.target_liquid][2] = 0.0006 + target_level / 2
        tip_level = max(min(_level(self.tip_ul, TIP_LUMEN_AREA), 0.03), 1e-4)
        self.model.geom_size[self.tip_liquid_geom][1] = tip_level / 2
        self.model.geom_pos[self.tip_liquid_geom][2] = self.tip_liquid_z0 - tip_level / 2

    def is_success(self) -> bool:
        return self.target_ul >= SUCCESS_UL

    def diagnose_timeout(self) -> str:
        if self.target_ul > 0:
            return "premature release"
        if self.tip_ul > SUCCESS_UL:
            return "misalignment"
        return "timeout"

    def in_trouble(self) -> bool:
        return self.wall_steps > 5

    def shaped_terms(self) -> dict[str, float]:
        tip = self.tip_end()
        goal = self.target_center() if self.tip_ul >= SUCCESS_UL else self.reservoir_center()
        return {
            "reach": -float(np.linalg.norm(tip[:2] - goal[:2])),
            "aspirated_ul": float(self.tip_ul),
            "dispensed_ul": float(self.target_ul),
            "spilled_ul": float(self.spilled_ul + self.wrong_ul),
        }

    def object_positions(self) -> dict[str, np.ndarray]:
        return {
            "tip_end": self.tip_end(),
            "reservoir": self.reservoir_center(),
            "liquid_surface": self.reservoir_center() + np.array([0, 0, self.surface_z()]),
            "target_well": self.target_center(),
        }

    def liquid_state(self) -> dict[str, float]:
        return {
            "source_ul": self.source_ul,
            "tip_ul": self.tip_ul,
            "target_ul": self.target_ul,
            "spilled_ul": self.spilled_ul,
            "wrong_well_ul": self.wrong_ul,
            "plunger": self.plunger,
        }

    def mask_parts(self) -> list[tuple[str, np.ndarray]]:
        return [
            ("tip", self.geoms_named("held_tip")),
            ("liquid_surface", np.array([self.source_liquid])),
            ("target_well", np.concatenate([self.geoms_named("target_well"), [self.target_liquid]])),
        ]

    def _info(self, arm, clipped):  # type: ignore[override]
        info = super()._info(arm, clipped)
        info["liquid"] = self.liquid_state()
        return info
