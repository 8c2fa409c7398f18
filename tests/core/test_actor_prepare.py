"""A chunk prepared in the loop's wait is the chunk `act` would have sampled: same actions, same generator."""

from __future__ import annotations

import numpy as np
import torch

from graft_core.model.policy import GraftPolicy
from graft_core.runtime.actor import ChunkActor
from tests.core.test_runtime import _runtime
from tests.core.toy_env import ToyReachEnv
from tests.tiny_config import tiny_run_config


def _actor(execute_steps: int = 4) -> ChunkActor:
    torch.manual_seed(0)
    return ChunkActor(GraftPolicy(tiny_run_config("graft").model), execute_steps, seed=3)


def _drive(actor: ChunkActor, prepare: bool, takeover_steps: set[int], reset_at: int) -> list[np.ndarray]:
    """Policy actions over two episodes of the toy task; a person drives `takeover_steps` of the first."""
    env = ToyReachEnv(image_size=actor.policy.cfg.prefix.image_size, max_steps=1000)
    actions = []
    for episode in range(2):
        obs, _ = env.reset(seed=episode)
        actor.reset()
        for t in range(reset_at if episode == 0 else 13):
            if episode == 0 and t in takeover_steps:
                actor.interrupt()
                obs, *_ = env.step(env.expert_action(obs))
                continue
            action = actor.act(obs)
            actions.append(action)
            obs, *_ = env.step(action)
            if prepare:
                actor.prepare(obs)
    return actions


def test_preparing_ahead_acts_exactly_as_replanning_in_act():
    # e = 4. A takeover mid-chunk (step 2: nothing prepared), one at step 7, for which a chunk was prepared after
    # step 6 (chunks start at 0, 3 and 8), and an episode reset with a chunk prepared after step 11: every dropped
    # chunk gives the generator back, so the next sample is the one the plain actor draws.
    takeovers = {2, 7}
    plain = _drive(_actor(), prepare=False, takeover_steps=takeovers, reset_at=12)
    ahead = _drive(_actor(), prepare=True, takeover_steps=takeovers, reset_at=12)
    assert len(plain) == len(ahead) == 12 - len(takeovers) + 13
    for a, b in zip(plain, ahead, strict=True):
        np.testing.assert_array_equal(a, b)


def test_a_prepared_chunk_is_used_only_for_its_own_observation():
    actor, env = _actor(execute_steps=1), ToyReachEnv(image_size=32)
    obs, _ = env.reset(seed=0)
    actor.prepare(obs)
    other, *_ = env.step(np.zeros(7, dtype=np.float32))
    twin = _actor(execute_steps=1)
    # Asked for another observation, the actor samples for it from the generator state the prepared chunk began at.
    np.testing.assert_array_equal(actor.act(other), twin.act(other))


def test_the_runtime_replans_in_the_wait_not_in_the_step(tmp_path):
    runtime = _runtime(tmp_path, with_human=False, ratio=None)
    actor, inside_act = runtime.actor, {"now": False}
    plans: list[tuple[bool, int]] = []  # (sampled inside act, steps the actor had taken)
    act, plan = actor.act, actor._plan

    def counting_act(obs):
        inside_act["now"] = True
        try:
            return act(obs)
        finally:
            inside_act["now"] = False

    def counting_plan(obs):
        plans.append((inside_act["now"], actor.steps))
        return plan(obs)

    actor.act, actor._plan = counting_act, counting_plan
    runtime.run(max_env_steps=45)
    # Only an episode's first step samples inside act; every later replan (every 5 steps) was prepared in the wait.
    in_act = [steps for inside, steps in plans if inside]
    ahead = [steps for inside, steps in plans if not inside]
    assert ahead, "no chunk was prepared ahead"
    assert set(in_act) == {0}, in_act
    assert all(steps % 5 == 0 for steps in ahead)
