"""Every lab task: spaces, determinism, randomisation bounds, limits, scene poses (fast tier)."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest

import sim
from sim.base_task import FAILURE_MODES, WORKSPACE_HIGH
from sim.rotations import quat_from_axis_angle

TASK_NAMES = sorted(sim.TASKS)


def test_registry_holds_the_four_paper_tasks() -> None:
    assert set(TASK_NAMES) == {"petri_dish_delid", "centrifuge_tube_load", "liquid_transfer", "pipette_tip_attach"}
    with pytest.raises(KeyError):
        sim.make("no_such_task")
    with pytest.raises(TypeError):
        sim.make("liquid_transfer", no_such_option=1)


@pytest.mark.parametrize("name", TASK_NAMES)
def test_reset_and_step_shapes_and_dtypes(name: str) -> None:
    env = sim.make(name)
    obs, info = env.reset(seed=0)
    rng = np.random.default_rng(0)
    for _ in range(3):
        obs, reward, terminated, truncated, info = env.step(rng.uniform(-1, 1, 7).astype(np.float32))
    assert set(obs["images"]) == {"side", "wrist"}
    for image in obs["images"].values():
        assert image.shape == (128, 128, 3) and image.dtype == np.uint8
        assert image.std() > 1.0  # a real picture, not a blank frame
    assert obs["state"].shape == (8,) and obs["state"].dtype == np.float32
    assert np.all(np.isfinite(obs["state"]))
    assert np.isclose(np.linalg.norm(obs["state"][3:7]), 1.0, atol=1e-4)
    assert isinstance(obs["instruction"], str) and obs["instruction"]
    assert env.observation_space["state"].contains(obs["state"])
    assert reward in (0.0, 1.0) and isinstance(terminated, bool) and isinstance(truncated, bool)
    for key in ("success", "failure_mode", "clipped", "shaped", "object_positions", "recoverable"):
        assert key in info
    assert all(np.isfinite(value) for value in info["shaped"].values())
    assert all(np.all(np.isfinite(pos)) and pos.shape == (3,) for pos in info["object_positions"].values())
    assert info["failure_mode"] is None or info["failure_mode"] in FAILURE_MODES
    env.close()


def test_image_size_is_configurable() -> None:
    env = sim.make("centrifuge_tube_load", image_size=96, patch_size=16)
    obs, _ = env.reset(seed=0)
    assert obs["images"]["wrist"].shape == (96, 96, 3)
    masks, valid = env.proposal_masks()
    assert masks.shape == (2, 4, 36) and valid.shape == (2, 4)
    with pytest.raises(ValueError):
        sim.make("centrifuge_tube_load", image_size=100, patch_size=16)


def _rollout(name: str, seed: int, steps: int) -> list[np.ndarray]:
    env = sim.make(name, render=False)
    obs, _ = env.reset(seed=seed)
    expert = sim.make_expert(env, noise=0.3, seed=seed)
    states = [obs["state"]]
    for _ in range(steps):
        obs, _, terminated, truncated, _ = env.step(expert.act(obs))
        states.append(obs["state"])
        if terminated or truncated:
            break
    return states


@pytest.mark.parametrize("name", TASK_NAMES)
def test_same_seed_gives_the_same_episode(name: str) -> None:
    first, second = _rollout(name, 7, 20), _rollout(name, 7, 20)
    assert len(first) == len(second)
    np.testing.assert_array_equal(np.stack(first), np.stack(second))
    other = _rollout(name, 8, 20)
    assert not np.array_equal(np.stack(first[:5]), np.stack(other[:5])) or len(first) != len(other)


@pytest.mark.parametrize("name", TASK_NAMES)
def test_randomisation_stays_within_30_mm(name: str) -> None:
    env = sim.make(name, render=False)
    _, nominal = env.reset(seed=0)
    offsets = []
    for seed in range(12):
        _, info = env.reset(seed=seed)
        for offset in info["object_offsets"].values():
            assert np.all(np.abs(offset) <= 0.03)
            offsets.append(offset)
        # Objects sit at nominal + offset: nothing drifts more than the offset plus settling.
        env_nominal = {key: value - _group_offset(info, key) for key, value in info["object_positions"].items()}
        for key, pos in env_nominal.items():
            assert np.linalg.norm(pos[:2] - _nominal_positions(name)[key][:2]) < 0.003, key
    spread = np.ptp(np.stack(offsets), axis=0)
    assert np.all(spread > 0.02)  # the perturbation is really used


_NOMINALS: dict[str, dict[str, np.ndarray]] = {}


def _nominal_positions(name: str) -> dict[str, np.ndarray]:
    if name not in _NOMINALS:
        env = sim.make(name, render=False, randomize_range=0.0)
        _, info = env.reset(seed=0)
        _NOMINALS[name] = info["object_positions"]
    return _NOMINALS[name]


def _group_offset(info: dict, key: str) -> np.ndarray:
    """The planar offset of the group that object `key` belongs to (the arm's TCP/nozzle has none)."""
    groups = {
        "tube": "source_rack",
        "tube_top": "source_rack",
        "source_rack": "source_rack",
        "slot": "rotor",
        "lid": "dish_holder",
        "dish": "dish_holder",
        "holder": "dish_holder",
        "reservoir": "reservoir",
        "liquid_surface": "reservoir",
        "target_well": "well_plate",
        "tip0": "tip_rack",
        "tip1": "tip_rack",
        "tip2": "tip_rack",
        "tip_rack": "tip_rack",
    }
    offset = info["object_offsets"].get(groups.get(key, ""), np.zeros(2))
    return np.array([offset[0], offset[1], 0.0])


@pytest.mark.parametrize("name", TASK_NAMES)
def test_actions_outside_limits_are_clipped_and_reported(name: str) -> None:
    env = sim.make(name, render=False)
    env.reset(seed=0)
    _, _, _, _, info = env.step(np.array([5, 0, 0, 0, 0, 0, 0], np.float32))
    assert info["clipped"]
    for _ in range(30):
        obs, _, terminated, truncated, info = env.step(np.array([0, 0, 1, 0, 0, 0, 1], np.float32))
        if terminated or truncated:
            break
    assert info["clipped"]
    assert obs["state"][2] <= WORKSPACE_HIGH[2] + 0.002
    for _ in range(10):  # tilting past the limit is refused, not a crash
        obs, _, _, _, info = env.step(np.array([0, 0, 0, 1, 0, 0, 1], np.float32))
    assert info["clipped"]
    with pytest.raises(ValueError):
        env.step(np.full(7, np.nan))


@pytest.mark.parametrize("name", TASK_NAMES)
def test_scene_geoms_describe_a_moving_arm(name: str) -> None:
    env = sim.make(name, render=False)
    env.reset(seed=0)
    before = {pose.name: pose for pose in env.scene_geoms()}
    joints_before = env.joint_positions()
    for _ in range(5):
        env.step(np.array([0.5, 0.5, -0.5, 0, 0, 0.2, 1], np.float32))
    after = {pose.name: pose for pose in env.scene_geoms()}
    assert {"table", "hand_palm", "finger_left_pad", "upper_arm_link"} <= set(after)
    palm = after["hand_palm"]
    assert palm.kind == "box" and len(palm.size) == 3 and len(palm.rgba) == 4 and len(palm.quat_wxyz) == 4
    assert np.linalg.norm(np.subtract(palm.pos_world, before["hand_palm"].pos_world)) > 0.01
    moved = [n for n, q in env.joint_positions().items() if abs(q - joints_before[n]) > 1e-3]
    assert len(moved) >= 3
    assert "hand" in env.body_poses()


def _drive_tcp(env, obs: dict, point: np.ndarray, tol: float = 0.0005, max_steps: int = 80) -> tuple[dict, dict]:
    """Move the TCP straight to `point` with translation actions (gripper open); the last obs and info."""
    info: dict = {}
    for _ in range(max_steps):
        error = point - obs["state"][:3]
        if np.linalg.norm(error) < tol:
            break
        action = np.zeros(7, np.float32)
        action[:3], action[6] = np.clip(error / 0.01, -1, 1), 1.0
        obs, _, _, _, info = env.step(action)
    return obs, info


def _set_free_body(env, body: str, lift: float = 0.0, tilt: float = 0.0) -> None:
    """Raise and tilt (about world x) a free body in place, as a knock would leave it."""
    adr = env.model.jnt_qposadr[env.model.body(body).jntadr[0]]
    env.data.qpos[adr + 2] += lift
    if tilt:
        env.data.qpos[adr + 3 : adr + 7] = quat_from_axis_angle(np.array([tilt, 0.0, 0.0]))
    mujoco.mj_forward(env.model, env.data)


def _press_tip_on_reservoir_rim(env, obs: dict) -> dict:
    """The pipette tip pushed down onto the reservoir's wall for several steps."""
    from sim.tasks.liquid_transfer import RESERVOIR_HALF, RESERVOIR_HEIGHT

    rim = env.reservoir_center() + np.array([RESERVOIR_HALF + 0.0025, 0.0, RESERVOIR_HEIGHT])
    obs, info = _drive_tcp(env, obs, rim + [0.0, 0.0, 0.01])
    assert env.recoverable(), "still fine above the rim"
    for _ in range(8):
        obs, _, _, _, info = env.step(np.array([0, 0, -1, 0, 0, 0, 1], np.float32))
    assert env.wall_steps > 5
    return info


def _hover_nozzle_off_a_tip_axis(env, obs: dict) -> dict:
    """The nozzle just above a tip's collar, 4 mm off its axis: it is about to strike the rim."""
    top = env.tip_top(env.nearest_tip())
    obs, _ = _drive_tcp(env, obs, top + [0.004, 0.0, 0.021])
    assert env.recoverable(), "still fine high above the tip"
    _, info = _drive_tcp(env, obs, top + [0.004, 0.0, 0.001])
    radial, depth = env.insertion(env.nearest_tip())
    assert 0.002 < radial < 0.006 and -0.002 < depth < 0.0005, (radial, depth)
    return info


def _tip_the_tube(env, obs: dict) -> None:
    _set_free_body(env, "tube", tilt=0.5)  # leaning 0.5 rad in the source rack


def _lift_the_dish_off_its_holder(env, obs: dict) -> None:
    _set_free_body(env, "dish_base", lift=0.01)  # no longer seated


TROUBLE = {
    "liquid_transfer": _press_tip_on_reservoir_rim,
    "pipette_tip_attach": _hover_nozzle_off_a_tip_axis,
    "centrifuge_tube_load": _tip_the_tube,
    "petri_dish_delid": _lift_the_dish_off_its_holder,
}


@pytest.mark.parametrize("name", TASK_NAMES)
def test_recoverable_is_a_judgement(name: str) -> None:
    env = sim.make(name, render=False)
    obs, info = env.reset(seed=0)
    assert env.recoverable() is True and info["recoverable"] is True and env.trouble_reason() is None
    assert not env.in_trouble()
    info = TROUBLE[name](env, obs)
    # Not recoverable because of the task's own sign of trouble: nothing irreversible, and time is left.
    assert env.terminal_failure is None and not env.late()
    assert env.in_trouble() and env.trouble_reason() == "in_trouble"
    assert env.recoverable() is False
    if info is not None:  # driven there by actions: the step's info says so too
        assert info["recoverable"] is False


def _place_released_tube(env, offset_xy: float, bottom: float, tilt: float = 0.0) -> None:
    """The tube standing `offset_xy` m from the marked slot's axis with its bottom at height `bottom`, after
    the policy carried it there and let go."""
    from sim.tasks.centrifuge_tube_load import TUBE_HALF_LENGTH

    adr = env.model.jnt_qposadr[env.model.body("tube").jntadr[0]]
    centre = env.slot_center()[:2] + [offset_xy, 0.0]
    env.data.qpos[adr : adr + 3] = [*centre, bottom + TUBE_HALF_LENGTH * np.cos(tilt)]
    env.data.qpos[adr + 3 : adr + 7] = quat_from_axis_angle(np.array([tilt, 0.0, 0.0]))
    mujoco.mj_forward(env.model, env.data)
    env.was_carried = True
    assert not env.grasped()


def test_centrifuge_trouble_spares_a_tube_entering_the_slot():
    from sim.tasks.centrifuge_tube_load import ROTOR_HEIGHT

    env = sim.make("centrifuge_tube_load", render=False)
    env.reset(seed=0)
    _place_released_tube(env, 0.010, ROTOR_HEIGHT + 0.0005)  # resting on the slot's edge, overlapping it
    assert not env.in_trouble(), "a tube over the slot's opening can still slide in"
    _place_released_tube(env, 0.030, ROTOR_HEIGHT + 0.0005)  # resting on the rotor, clear of the slot
    assert env.in_trouble()
    _place_released_tube(env, 0.004, ROTOR_HEIGHT - 0.002, tilt=0.35)  # tilting as it goes in
    assert not env.in_trouble()
    _place_released_tube(env, 0.030, ROTOR_HEIGHT + 0.0005, tilt=0.35)  # tilted on the rotor
    assert env.in_trouble()


def test_centrifuge_jam_counts_consecutive_steps():
    env = sim.make("centrifuge_tube_load", render=False)
    env.reset(seed=0)
    env.jam_steps = 6  # six steps in a row pressing the grasped tube on the rotor off the slot
    assert env.in_trouble()
    env.step(np.zeros(7, np.float32))  # a step without pressing: the run is over
    assert env.jam_steps == 0 and not env.in_trouble()


@pytest.mark.parametrize("name", TASK_NAMES)
def test_late_leaves_the_expert_its_margin(name: str) -> None:
    env = sim.make(name, render=False)
    env.reset(seed=0)
    assert not env.late()
    env.steps = env.max_steps - env.takeover_margin_steps - 1
    assert not env.late()
    env.steps += 1
    assert env.late() and not env.recoverable() and env.trouble_reason() == "late"
    env.terminal_failure = "collision"
    assert env.trouble_reason() == "terminal"  # the irreversible failure names it first
    assert 0 < env.takeover_margin_steps < env.max_steps / 2  # the policy keeps most of the episode


def _hold_still(command: float) -> np.ndarray:
    return np.array([0, 0, 0, 0, 0, 0, command], dtype=np.float32)


def test_liquid_transfer_buttons_start_full_motor_strokes() -> None:
    from sim.tasks.liquid_transfer import PLUNGER_SPEED

    env = sim.make("liquid_transfer", render=False)
    env.reset(seed=0)
    assert env.plunger == 1.0  # down: ready to aspirate
    for command in (0.0, 0.45, -0.45, -1.0):  # between the buttons, or the dispense button at its stop
        env.step(_hold_still(command))
        assert env.plunger == 1.0
    env.step(_hold_still(0.6))  # one press of the aspirate button ...
    for expected in (3, 2, 1, 0, 0):  # ... runs the stroke to its stop whatever the channel says meanwhile
        assert env.plunger == pytest.approx(expected * PLUNGER_SPEED)
        env.step(_hold_still(-1.0 if expected == 2 else 0.0))
    assert env.tip_ul == 0.0  # in air: air, not liquid
    assert env.plunger == 0.0  # the dispense press during the stroke was ignored
    env.step(_hold_still(-0.6))
    assert env.plunger == pytest.approx(PLUNGER_SPEED)  # pressed now, it starts the way down


def test_state_ends_with_the_tool_reading() -> None:
    pipette = sim.make("liquid_transfer", render=False)
    obs, _ = pipette.reset(seed=0)
    assert obs["state"][7] == 0.0  # an empty tip
    pipette.tip_ul = 42.0
    obs, *_ = pipette.step(_hold_still(0.0))
    assert obs["state"][7] == pytest.approx(0.042)  # the aspirated volume in mL
    gripper = sim.make("petri_dish_delid", render=False)
    obs, _ = gripper.reset(seed=0)
    assert obs["state"][7] == pytest.approx(gripper.arm_state().gripper_opening)  # the jaw opening in m


def test_liquid_transfer_trouble_is_a_run_of_wall_contacts(monkeypatch) -> None:
    env = sim.make("liquid_transfer", render=False)
    env.reset(seed=0)
    walls = {"touching": False}
    monkeypatch.setattr(env, "touching", lambda a, b: walls["touching"] and b is env.container_geoms)
    for touching in [True] * 5 + [False] + [True] * 5:  # brushes of a rim, eleven steps in all
        walls["touching"] = touching
        env.update()
        assert not env.in_trouble()
    env.update()  # a sixth contact step in a row
    assert env.in_trouble() and env.events == ["collision"]
