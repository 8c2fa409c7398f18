"""The actor values each chunk it samples with the learner's critics, loaded from the published snapshots."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from console.run.factory import chunk_value
from graft_core.learner import Learner
from graft_core.model.obs import batch_from_observations
from graft_core.model.policy import GraftPolicy
from graft_core.publisher import WeightPublisher
from graft_core.replay.buffer import ReplayBuffers
from graft_core.runtime.actor import ChunkActor
from tests.core.toy_env import ToyReachEnv
from tests.tiny_config import tiny_run_config


def _learner_and_actor(critic_input: str = "view_tokens"):
    cfg = tiny_run_config("graft")
    cfg = dataclasses.replace(cfg, learner=dataclasses.replace(cfg.learner, critic_input=critic_input))
    torch.manual_seed(0)
    learner = Learner(GraftPolicy(cfg.model), ReplayBuffers.from_run_config(cfg), cfg)
    actor_policy = GraftPolicy(cfg.model)
    actor_policy.load_state_dict(learner.policy.state_dict())
    actor = ChunkActor(actor_policy, execute_steps=5, value=chunk_value(cfg, actor_policy))
    return learner, actor


@pytest.mark.parametrize("critic_input", ["view_tokens", "context"])
def test_the_chunk_in_use_carries_the_learners_value_of_it(critic_input):
    learner, actor = _learner_and_actor(critic_input)
    with torch.no_grad():  # the learner's critics, moved away from their initial weights
        for p in learner.critic.parameters():
            p.add_(0.1 * torch.randn_like(p))
    env = ToyReachEnv(image_size=learner.policy.cfg.prefix.image_size)
    obs, _ = env.reset(seed=0)
    actor.act(obs)
    assert actor.last_chunk.value is None  # no snapshot yet: nothing to value with
    learner.iteration = 3  # as after three updates: the snapshot is version 3, newer than the actor's 0
    learner.publish()
    assert actor.load_latest(learner.publisher)
    actor.reset()
    actor.act(obs)
    batch = batch_from_observations([obs], learner.policy.cfg.prefix)
    with torch.no_grad():
        chunk = torch.as_tensor(actor.last_chunk.actions, dtype=torch.float32)[None]  # (1, H, A)
        expected = learner.q_value(learner.policy.encode(batch), batch.state, chunk)
    assert actor.last_chunk.value == pytest.approx(float(expected[0]), abs=1e-5)


def test_critic_weights_that_do_not_fit_are_refused_and_the_policy_still_loads():
    learner, actor = _learner_and_actor()
    publisher = WeightPublisher()
    critic = {k: v.clone() for k, v in learner.critic.state_dict().items()}
    first = next(iter(critic))
    critic[first] = torch.zeros(3, 3)
    publisher.publish(learner.policy.trainable_state_dict(), version=5, critic=critic)
    with pytest.warns(UserWarning, match="critic weights of version 5 refused"):
        assert actor.load_latest(publisher)
    assert actor.policy_version == 5 and not actor.value.loaded
    env = ToyReachEnv(image_size=learner.policy.cfg.prefix.image_size)
    obs, _ = env.reset(seed=0)
    actor.act(obs)
    assert actor.last_chunk.value is None and np.isfinite(actor.last_chunk.actions).all()
