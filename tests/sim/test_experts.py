"""Scripted experts succeed, random actions do not, and the expert takes over mid-episode (slow tier)."""

from __future__ import annotations

import numpy as np
import pytest

import sim

TASK_NAMES = sorted(sim.TASKS)


def _episode(env, policy, seed: int) -> dict:
    obs, info = env.reset(seed=seed)
    for _ in range(env.max_steps):
        obs, reward, terminated, truncated, info = env.step(policy(obs))
        if terminated or truncated:
            assert reward == float(info["success"])
            return info
    raise AssertionError("episode neither terminated nor truncated")


@pytest.mark.slow
@pytest.mark.parametrize("name", TASK_NAMES)
def test_expert_succeeds_on_fixed_seeds(name: str) -> None:
    env = sim.make(name, render=False)
    expert = sim.make_expert(env)
    results = [_episode(env, expert.act, seed)["success"] for seed in range(1000, 1020)]
    assert sum(results) >= 19, results


@pytest.mark.slow
@pytest.mark.parametrize("name", TASK_NAMES)
def test_random_actions_never_succeed(name: str) -> None:
    env = sim.make(name, render=False)
    rng = np.random.default_rng(0)
    for seed in range(20):
        info = _episode(env, lambda obs: rng.uniform(-1, 1, 7).astype(np.float32), seed)
        assert not info["success"]
        assert info["failure_mode"] is not None


@pytest.mark.slow
@pytest.mark.parametrize("name", TASK_NAMES)
def test_expert_takes_over_mid_episode(name: str) -> None:
    env = sim.make(name, render=False)
    rng = np.random.default_rng(1)
    successes = 0
    for seed in range(5):
        obs, _ = env.reset(seed=seed)
        warmup = sim.make_expert(env, noise=1.0, seed=seed)
        for _ in range(int(rng.integers(5, 20))):  # a shaky policy runs for a while
            obs, _, terminated, truncated, _ = env.step(warmup.act(obs))
        expert = sim.make_expert(env)  # the simulated human takes over from wherever the arm is
        info = {"success": False}
        while not (terminated or truncated):
            obs, _, terminated, truncated, info = env.step(expert.act(obs))
        successes += info["success"]
    assert successes >= 4


@pytest.mark.slow
def test_noisy_expert_still_mostly_succeeds() -> None:
    env = sim.make("centrifuge_tube_load", render=False)
    expert = sim.make_expert(env, noise=0.2, seed=0)
    assert sum(_episode(env, expert.act, seed)["success"] for seed in range(5)) >= 4


def test_labelled_action_is_the_noiseless_plan() -> None:
    env = sim.make("petri_dish_delid", render=False)
    env.reset(seed=3)
    noisy = sim.make_expert(env, noise=0.4, seed=0)
    clean = sim.make_expert(env, noise=0.0, seed=0)
    executed, label = noisy.act_labelled()
    assert np.array_equal(label, clean.act())  # the label ignores the noise
    assert not np.allclose(executed, label) and np.all(np.abs(executed) <= 1.0)
    executed, label = clean.act_labelled()
    assert np.array_equal(executed, label)


def _wander_until_not_recoverable(env, expert, rng, took_over_at: list[int]):
    """Small aimless motions while the task says recoverable, then the expert (its steps go to took_over_at)."""

    def policy(obs: dict) -> np.ndarray:
        if env.recoverable():
            action = np.zeros(7, dtype=np.float32)
            action[:3] = rng.normal(0.0, 0.3, 3)
            return action
        took_over_at.append(env.steps)
        return expert.act(obs)

    return policy


@pytest.mark.slow
@pytest.mark.parametrize("name", TASK_NAMES)
def test_expert_taking_over_when_late_still_finishes(name: str) -> None:
    """A policy that wandered until `late()` leaves the simulated human enough time to complete the task."""
    env = sim.make(name, render=False)
    rng = np.random.default_rng(1)
    successes = 0
    for seed in range(3):
        expert = sim.make_expert(env, seed=seed)  # reads the live sim state, so it may exist before reset
        took_over_at: list[int] = []
        info = _episode(env, _wander_until_not_recoverable(env, expert, rng, took_over_at), seed)
        assert took_over_at and took_over_at[0] <= env.max_steps - env.takeover_margin_steps
        successes += bool(info["success"])
    assert successes >= 2, successes


def test_liquid_expert_presses_only_after_dwelling_in_place() -> None:
    """A button press, and the withdrawal after aspirating, come a chunk's length after the tip is in place."""
    from sim.experts.liquid_transfer import DWELL

    env = sim.make("liquid_transfer", render=False)
    expert = sim.make_expert(env, noise=0.3, seed=0)
    obs, _ = env.reset(seed=0)
    presses, withdrawn_after = [], None
    for _ in range(env.max_steps):
        settled, idle, submerged_full = env.settled_steps, env.stroke == 0.0, env.tip_submerged() and env.tip_ul > 0
        obs, _, terminated, truncated, info = env.step(expert.act(obs))
        if idle and env.stroke != 0.0:
            presses.append(settled)
        if submerged_full and not env.tip_submerged() and withdrawn_after is None:
            withdrawn_after = settled
        if terminated or truncated:
            break
    assert info["success"]
    assert len(presses) == 2 and min(presses) >= DWELL  # aspirate, then dispense
    assert withdrawn_after is not None and withdrawn_after >= 2 * DWELL - 1
