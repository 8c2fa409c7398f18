"""Value-guided chunk selection (ActorConfig.candidates): the actor runs the sample its critics value most,
and only once the learner publishes those critics as ready; before that it acts as the paper's actor."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from console.run.factory import chunk_value
from graft_core.learner import Learner
from graft_core.model.obs import batch_from_observations
from graft_core.model.policy import GraftPolicy
from graft_core.replay.buffer import ReplayBuffers
from graft_core.runtime.actor import ChunkActor
from tests.core.toy_env import ToyReachEnv
from tests.tiny_config import tiny_run_config

CANDIDATES = 8


def _learner(**learner_settings) -> Learner:
    cfg = tiny_run_config("graft")
    cfg = dataclasses.replace(cfg, learner=dataclasses.replace(cfg.learner, **learner_settings))
    torch.manual_seed(0)
    learner = Learner(GraftPolicy(cfg.model), ReplayBuffers.from_run_config(cfg), cfg)
    with torch.no_grad():  # critics with opinions: moved away from their initial weights
        for p in learner.critic.parameters():
            p.add_(0.3 * torch.randn_like(p))
    return learner


def _actor(learner: Learner, candidates: int, seed: int = 7) -> ChunkActor:
    policy = GraftPolicy(learner.cfg.model)
    policy.load_state_dict(learner.policy.state_dict())
    value = chunk_value(learner.cfg, policy)
    return ChunkActor(policy, execute_steps=5, seed=seed, value=value, candidates=candidates)


def _obs(learner: Learner) -> dict:
    return ToyReachEnv(image_size=learner.policy.cfg.prefix.image_size).reset(seed=0)[0]


def test_the_actor_runs_the_candidate_its_ready_critics_value_most():
    learner = _learner()
    learner.iteration = 3
    assert learner.critics_ready  # no gate and no warm-up (the paper's settings)
    learner.publish()
    actor = _actor(learner, CANDIDATES)
    assert actor.load_latest(learner.publisher) and actor.value.ready
    obs = _obs(learner)
    before = actor.generator.get_state()
    actor.act(obs)

    # The same draw of candidates, valued by the learner's own critics: the actor ran the best of them.
    batch = batch_from_observations([obs], learner.policy.cfg.prefix)
    with torch.no_grad():
        prefix = learner.policy.encode(batch).repeat_interleave(CANDIDATES)
        state = batch.state.repeat_interleave(CANDIDATES, dim=0)  # (N, 8)
        generator = torch.Generator().set_state(before)
        chunks = learner.policy.act(prefix, state, generator=generator).actions  # (N, H, A)
        values = learner.q_value(prefix, state, chunks)  # (N,)
    best = int(values.argmax())
    assert best != 0, "this draw must not make the first sample the best (it would pass unselected)"
    assert float(values.max() - values.min()) > 1e-4, "the critics must tell the candidates apart"
    np.testing.assert_allclose(actor.last_chunk.actions, chunks[best].numpy(), atol=1e-5)
    assert actor.last_chunk.value == pytest.approx(float(values[best]), abs=1e-5)
    assert actor.last_chunk.candidates == CANDIDATES


@pytest.mark.parametrize("why", ["critic warm-up", "gate shut"])
def test_until_the_critics_are_ready_the_actor_takes_one_sample_as_the_papers_does(why):
    settings = {"critic_warmup": 10} if why == "critic warm-up" else {"q_gate_period": 10}
    learner = _learner(**settings)
    learner.iteration = 3
    assert not learner.critics_ready
    learner.publish()
    choosing, plain = _actor(learner, CANDIDATES), _actor(learner, 1)
    for actor in (choosing, plain):
        assert actor.load_latest(learner.publisher) and actor.value.loaded and not actor.value.ready
    obs = _obs(learner)
    for _ in range(7):  # two replans
        np.testing.assert_array_equal(choosing.act(obs), plain.act(obs))
    assert choosing.last_chunk.value is not None and choosing.last_chunk.candidates == 1  # valued, not chosen


def test_critics_become_ready_when_the_gate_opens_after_the_warm_up():
    learner = _learner(critic_warmup=5, q_gate_period=10)
    learner.iteration = 6
    assert not learner.critics_ready  # past the warm-up, the gate still shut
    learner.q_gate_open = True
    assert learner.critics_ready
    learner.iteration = 4
    assert not learner.critics_ready  # inside the warm-up, whatever the gate


def test_a_run_config_names_its_candidates_and_the_actor_refuses_none():
    from console.run.factory import RunSpec, run_config_for

    assert run_config_for(RunSpec()).actor.candidates == 1  # the paper's actor
    assert run_config_for(RunSpec(overrides={"actor": {"candidates": 4}})).actor.candidates == 4
    with pytest.raises(ValueError, match="candidates must be >= 1"):
        _actor(_learner(), 0)


@pytest.mark.parametrize("candidates", [1, 4])
def test_a_runs_frozen_evaluation_acts_as_the_run_did(tmp_path, candidates):
    import json

    from console.run.factory import LEARNER_CHECKPOINT, RunSpec, run_config_for
    from console.run.training import trained_actor
    from graft_core.checkpoint import policy_from_prior
    from tests.console.helpers import tiny_prior

    prior = tiny_prior(tmp_path / "prior")
    spec = RunSpec(prior_dir=str(prior), overrides={"actor": {"candidates": candidates}})
    (tmp_path / "run.json").write_text(json.dumps(dataclasses.asdict(spec)))
    policy = policy_from_prior(prior, spec.method)
    cfg = run_config_for(spec, policy.cfg)
    learner = Learner(policy, ReplayBuffers.from_run_config(cfg), cfg)
    learner.iteration = 3
    (tmp_path / LEARNER_CHECKPOINT).parent.mkdir(parents=True)
    torch.save(learner.state_dict(), tmp_path / LEARNER_CHECKPOINT)

    make_actor = trained_actor(tmp_path, policy, seed=11)
    if candidates == 1:
        assert make_actor is None  # the plain actor, as the paper evaluates
        return
    actor = make_actor(5)
    assert actor.candidates == candidates and actor.value.ready and actor.policy is policy
    for name, tensor in learner.critic.state_dict().items():
        assert torch.equal(actor.value.critic.state_dict()[name], tensor), name
