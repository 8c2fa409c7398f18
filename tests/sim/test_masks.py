"""Proposal masks: shapes, ranges, and that they cover the projected task objects (fast tier)."""

from __future__ import annotations

import numpy as np
import pytest

import sim
from sim.rendering import VIEWS, project_point

# Which ground-truth position each mask part must cover.
PART_ANCHORS = {
    "petri_dish_delid": {"dish": "dish", "lid": "lid"},
    "centrifuge_tube_load": {"tube": "tube_top", "slot": "slot"},
    "liquid_transfer": {"liquid_surface": "liquid_surface", "target_well": "target_well", "tip": "tip_end"},
    "pipette_tip_attach": {"tips": "tip1", "nozzle": "nozzle", "rack": "tip_rack"},
}
# Expert steps before the checked frame, so the arm is over the objects.
WARMUP = {"petri_dish_delid": 18, "centrifuge_tube_load": 12, "liquid_transfer": 22, "pipette_tip_attach": 16}


def _frame(name: str):
    env = sim.make(name)
    obs, info = env.reset(seed=3)
    expert = sim.make_expert(env)
    for _ in range(WARMUP[name]):
        obs, _, _, _, info = env.step(expert.act(obs))
    return env, info


@pytest.mark.parametrize("name", sorted(sim.TASKS))
def test_masks_cover_the_projected_objects(name: str) -> None:
    env, info = _frame(name)
    masks, valid = env.proposal_masks()
    assert masks.shape == (2, 4, 64) and masks.dtype == np.float32
    assert valid.shape == (2, 4) and valid.dtype == bool
    assert masks.min() >= 0.0 and masks.max() <= 1.0
    assert not np.any(masks[~valid])  # invalid slots are empty
    names = env.proposal_names()
    grid = env.config.image_size // env.config.patch_size
    for part, anchor in PART_ANCHORS[name].items():
        k = names.index(part)
        covered_in_some_view = False
        for v, view in enumerate(VIEWS):
            col, row, depth = project_point(
                env.model, env.data, view, info["object_positions"][anchor], env.config.image_size
            )
            if depth <= 0 or not (0 <= col < env.config.image_size and 0 <= row < env.config.image_size):
                continue
            pr, pc = int(row) // env.config.patch_size, int(col) // env.config.patch_size
            patch_grid = masks[v, k].reshape(grid, grid)
            neighbourhood = patch_grid[max(pr - 1, 0) : pr + 2, max(pc - 1, 0) : pc + 2]
            covered_in_some_view |= bool(neighbourhood.max() > 0)
        assert covered_in_some_view, f"{part} mask misses {anchor}"


def test_noisy_masks_perturb_but_keep_the_contract() -> None:
    env, _ = _frame("centrifuge_tube_load")
    clean, clean_valid = env.proposal_masks()
    rng = np.random.default_rng(0)
    noisy = [env.proposal_masks(noisy=True, rng=rng) for _ in range(8)]
    for masks, valid in noisy:
        assert masks.shape == clean.shape and valid.shape == clean_valid.shape
        assert masks.min() >= 0.0 and masks.max() <= 1.0
    assert any(not np.allclose(masks, clean) for masks, _ in noisy)
    assert "images" in env.observation_space.spaces and "masks" not in env.observation_space.spaces


def test_patch_grid_follows_the_config() -> None:
    env = sim.make("pipette_tip_attach", image_size=64, patch_size=8)
    env.reset(seed=0)
    masks, _ = env.proposal_masks()
    assert masks.shape == (2, 4, 64)
