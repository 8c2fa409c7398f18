"""`graft bench handovers`: a logged episode replays exactly, and the handover is read where it happened."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

import sim
from console.bench.handover_probe import (
    DESCENT_RADIUS_MM,
    Handover,
    Offset,
    layout_gain,
    placement_errors,
    probe_run,
    summarise,
)
from graft_core.episode_log import EpisodeLogWriter

TASK = "petri_dish_delid"


def _log(
    run: Path, index: int, seed: int, actions: np.ndarray, driven_from: int | None, tamper_at: int | None = None
) -> dict:
    """Roll `actions` out from reset(seed), log them as a run's episode (its logged robot state off by 1 cm
    at step `tamper_at`), and return what the sim said at the handover, or at the end."""
    env = sim.make(TASK, render=False)
    obs, _ = env.reset(seed=seed)
    meta = {"task": TASK, "method": "graft", "seed": seed, "episode_id": f"ep{index:06d}", "is_demonstration": False}
    writer = EpisodeLogWriter(run / "episodes" / f"episode_{index:06d}.mcap", meta)
    seen = {"placed": env.object_positions()}
    for t, action in enumerate(actions):
        driven = driven_from is not None and t >= driven_from
        if t == driven_from:
            seen.update(tcp=env.arm_state().tcp_pos_world.copy(), objects=env.object_positions())
            seen["reason"] = env.trouble_reason()
        logged = {**obs, "state": np.asarray(obs["state"]) + 0.01} if t == tamper_at else obs
        writer.write_step(t, logged, action, 0.0, driven, {"policy_version": 7})
        obs, *_ = env.step(action)
    writer.write_final_observation(obs)
    writer.close(False, True)
    if driven_from is None:
        seen.update(tcp=env.arm_state().tcp_pos_world.copy(), objects=env.object_positions(), reason=None)
    return seen


def test_the_handover_is_read_at_the_first_driven_step(tmp_path: Path) -> None:
    rng = np.random.default_rng(0)
    actions = rng.uniform(-1, 1, size=(12, 7)).astype(np.float32)
    seen = _log(tmp_path, 0, seed=3, actions=actions, driven_from=8)
    plain = _log(tmp_path, 1, seed=4, actions=actions[:6], driven_from=None)

    task, handovers = probe_run(tmp_path)

    assert task == TASK and [h.handover_step for h in handovers] == [8, None]
    first, second = handovers
    assert first.seed == 3 and first.policy_version == 7 and first.reason == seen["reason"]
    for name, pos in seen["objects"].items():
        d = seen["tcp"] - pos
        assert first.at_handover[name].xy_mm == pytest.approx(np.hypot(d[0], d[1]) * 1000, abs=0.06)
        assert first.at_handover[name].z_mm == pytest.approx(d[2] * 1000, abs=0.06)
        assert first.closest[name].step < 8  # over the policy's own 8 steps only
        # The start is above the dish: every object has a descent, the lowest of the steps within the radius,
        # so no lower than the closest step's height.
        low = first.descent[name]
        assert low.step < 8 and low.xy_mm <= DESCENT_RADIUS_MM and low.z_mm <= first.closest[name].z_mm
        assert first.placed_xy_m[name] == pytest.approx(tuple(seen["placed"][name][:2]))  # where reset put it
        assert first.at_handover[name].tcp_xy_m == pytest.approx(tuple(seen["tcp"][:2]), abs=1e-5)
    for name, pos in plain["objects"].items():
        d = plain["tcp"] - pos
        assert second.at_handover[name].xy_mm == pytest.approx(np.hypot(d[0], d[1]) * 1000, abs=0.06)
    summary = summarise(handovers)
    assert summary["not taken over"]["episodes"] == 1
    assert sum(group["episodes"] for group in summary.values()) == 2


def _descending_onto(placed: list[tuple[float, float]], reached: list[tuple[float, float]]) -> list[Handover]:
    """Episodes whose lowest point near "tube" was at `reached` while the layout put it at `placed`."""
    return [
        Handover(f"ep{i}", i, 0, 10, False, None, None, {}, {}, {"tube": Offset(1.0, 0.0, 5, r)}, {"tube": p})
        for i, (p, r) in enumerate(zip(placed, reached, strict=True))
    ]


def test_the_layout_gain_is_how_far_the_descent_follows_the_object() -> None:
    rng = np.random.default_rng(0)
    placed = [tuple(p) for p in rng.uniform(-0.03, 0.03, size=(8, 2)) + [0.4, -0.1]]
    half_way = [(0.5 * x + 0.2, -0.25 * y + 0.1) for x, y in placed]  # follows x halfway, y a quarter backwards
    assert layout_gain(_descending_onto(placed, half_way), "tube") == pytest.approx([0.5, -0.25], abs=1e-3)
    assert layout_gain(_descending_onto(placed, placed), "tube") == pytest.approx([1.0, 1.0], abs=1e-3)
    same_place = [(0.41, -0.09)] * 8
    assert layout_gain(_descending_onto(placed, same_place), "tube") == pytest.approx([0.0, 0.0], abs=1e-3)
    assert layout_gain(_descending_onto(placed[:3], half_way[:3]), "tube") is None  # too few descents
    assert layout_gain(_descending_onto([placed[0]] * 8, half_way), "tube") is None  # an object that never moved
    assert layout_gain(_descending_onto(placed, half_way), "rotor") is None  # no descent onto it


def test_the_placement_error_is_the_median_miss_per_axis_and_half() -> None:
    placed = [(0.40 + 0.005 * i, -0.10) for i in range(6)]
    # The first three miss by 4 mm along x, the last three by 1 mm along x and 6 mm along y (either sign).
    misses = [(0.004, 0.0), (-0.004, 0.0), (0.004, 0.0), (0.001, 0.006), (-0.001, -0.006), (0.001, 0.006)]
    reached = [(x + dx, y + dy) for (x, y), (dx, dy) in zip(placed, misses, strict=True)]
    errors = placement_errors(_descending_onto(placed, reached))
    assert errors["tube"]["first_half"] == pytest.approx([4.0, 0.0, 3])
    assert errors["tube"]["second_half"] == pytest.approx([1.0, 6.0, 3])
    assert errors["tube"]["all"] == pytest.approx([2.5, 3.0, 6])
    assert placement_errors([]) == {}


def test_a_log_that_does_not_replay_is_refused(tmp_path: Path) -> None:
    actions = np.zeros((5, 7), dtype=np.float32)
    _log(tmp_path, 0, seed=3, actions=actions, driven_from=None, tamper_at=2)

    with pytest.raises(ValueError, match="does not replay.*at step 2"):
        probe_run(tmp_path)


def test_the_command_writes_its_figures(tmp_path: Path) -> None:
    from console.cli import main

    rng = np.random.default_rng(1)
    _log(tmp_path, 0, seed=5, actions=rng.uniform(-1, 1, size=(6, 7)).astype(np.float32), driven_from=3)
    out = tmp_path / "handovers.json"
    assert main(["bench", "handovers", str(tmp_path), "--out", str(out)]) == 0
    figures = json.loads(out.read_text())
    assert figures["task"] == TASK and figures["episodes"][0]["handover_step"] == 3
    # One episode gives no slope: every object's gain is reported, and empty.
    assert set(figures["layout_gain"]) == set(figures["episodes"][0]["placed_xy_m"])
    assert all(g is None for parts in figures["layout_gain"].values() for g in parts.values())
    # Its placement error is the one episode's own miss where it went lowest near each object.
    episode = figures["episodes"][0]
    assert any(name in episode["descent"] for name in figures["placement_error"])
    for name, parts in figures["placement_error"].items():
        if name in episode["descent"]:
            miss = np.abs(np.array(episode["descent"][name]["tcp_xy_m"]) - episode["placed_xy_m"][name]) * 1000
            assert parts["all"] == pytest.approx([*miss, 1], abs=0.06)
            assert parts["first_half"] is None  # half of one episode is none


def test_a_folder_without_episodes_is_a_clear_error(tmp_path: Path) -> None:
    from console.cli import main

    with pytest.raises(SystemExit, match="no episode logs"):
        main(["bench", "handovers", str(tmp_path)])
