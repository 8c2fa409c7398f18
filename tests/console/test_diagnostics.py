"""The prior diagnostics: the state-only probe and the open-loop fit against the scripted expert."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from console.bench.state_probe import state_probe
from graft_core.synthetic import synthetic_episode
from tests.tiny_config import tiny_run_config


def _records(actions_from_state: bool, n: int = 60, length: int = 12):
    """Episodes that hold one state throughout; their actions are a function of it, or uniform noise."""
    cfg = tiny_run_config("rl-cp").model.prefix
    rng = np.random.default_rng(0)
    records = []
    for i in range(n):
        record = synthetic_episode(f"e{i}", length, cfg, rng, demonstration=True)
        state = rng.normal(0.0, 1.0, 8).astype(np.float32)
        observations = [{**o, "state": state} for o in record.observations]
        if actions_from_state:
            actions = np.repeat(np.clip(0.3 * state[None, :7], -1, 1), length, axis=0)  # (T, A)
        else:
            actions = rng.uniform(-1, 1, (length, 7))
        records.append(dataclasses.replace(record, observations=observations, actions=actions.astype(np.float32)))
    return records


@pytest.mark.slow  # trains the probe's MLP (seconds)
def test_state_probe_learns_actions_that_follow_the_state_and_not_noise():
    explained = state_probe(_records(True), steps=400).rms_error  # (A,)
    unexplained = state_probe(_records(False), steps=400).rms_error
    assert explained.shape == (7,) and unexplained.shape == (7,)
    assert explained.mean() < 0.5 * unexplained.mean()  # uniform actions: RMS at least 0.58 whatever it does


def test_state_probe_needs_episodes_to_hold_out():
    with pytest.raises(ValueError, match="too few"):
        state_probe(_records(True, n=2), steps=1)


@pytest.mark.slow
def test_open_loop_fit_compares_chunks_with_the_expert():
    from console.bench.open_loop import open_loop_fit
    from graft_core.model.policy import GraftPolicy

    policy = GraftPolicy(tiny_run_config("rl-cp").model).eval()
    fit = open_loop_fit(policy, "petri_dish_delid", episodes=1, every=10)
    assert fit.queries >= 2 and fit.rms_error.shape == (7,) and np.all(fit.rms_error > 0)
    assert fit.mean_abs_action[6] == pytest.approx(1.0)  # the expert's gripper command is always +-1
