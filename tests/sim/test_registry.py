"""gymnasium's registry: every task of sim.TASKS is `graft/<name>-v<version>`, built as sim.make builds it."""

from __future__ import annotations

import gymnasium
import numpy as np
import pytest

import sim

TASK_NAMES = sorted(sim.TASKS)


def test_every_task_is_registered_under_its_version() -> None:
    registered = {name for name in gymnasium.registry if name.startswith("graft/")}
    expected = {f"graft/{name}-v{task.version}" for name, task in sim.TASKS.items()}
    assert registered == expected
    assert sim.GYM_IDS["petri_dish_delid"] == "graft/petri_dish_delid-v1"
    assert sim.GYM_IDS["centrifuge_tube_load"] == "graft/centrifuge_tube_load-v2"


@pytest.mark.parametrize("name", TASK_NAMES)
def test_gymnasium_make_reset_step_close(name: str) -> None:
    task = sim.TASKS[name]
    # Keyword options pass through to TaskConfig, as with sim.make (the env checker wraps the first make).
    env = gymnasium.make(sim.env_id(task), image_size=64, patch_size=16, max_steps=3, randomize_range=0.01)
    assert isinstance(env.unwrapped, task)
    config = env.unwrapped.config
    assert (config.image_size, config.patch_size, config.max_steps, config.randomize_range) == (64, 16, 3, 0.01)
    assert env.spec is not None and env.spec.id == sim.GYM_IDS[name]
    obs, info = env.reset(seed=0)
    assert env.observation_space.contains(obs)
    assert obs["images"]["side"].shape == (64, 64, 3)
    reference = sim.make(name, image_size=64, patch_size=16, max_steps=3, randomize_range=0.01)
    ref_obs, _ = reference.reset(seed=0)
    np.testing.assert_array_equal(obs["state"], ref_obs["state"])
    reference.close()
    truncated = False
    for step in range(3):
        obs, reward, terminated, truncated, info = env.step(np.zeros(7, np.float32))
        assert env.observation_space.contains(obs)
        if terminated:
            break
        assert truncated == (step == 2)  # the task's own max_steps ends the episode
    frame = env.render()  # the two views side by side
    assert frame.shape[0] == 64 and frame.dtype == np.uint8
    env.close()


def test_unknown_options_are_refused_as_by_sim_make() -> None:
    with pytest.raises(TypeError, match="unknown task options"):
        gymnasium.make(sim.GYM_IDS["liquid_transfer"], no_such_option=1)
