"""The critic probe (`graft bench critic`): its figures on a critic whose answer is known, and a short run."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from torch import nn

from console.bench.critic_probe import measure, probe_set, run_critic_probe
from graft_core.learner import Learner
from graft_core.model.policy import GraftPolicy
from graft_core.replay.buffer import ReplayBuffers
from graft_core.synthetic import synthetic_episode
from tests.tiny_config import tiny_run_config


def _learner() -> Learner:
    cfg = tiny_run_config("rl-cp")
    rng = np.random.default_rng(0)
    buffers = ReplayBuffers.from_run_config(cfg)
    for i in range(2):
        buffers.add_demonstration(synthetic_episode(f"d{i}", 12, cfg.model.prefix, rng, demonstration=True))
    for i in range(2):
        buffers.add_online_episode(synthetic_episode(f"o{i}", 12, cfg.model.prefix, rng, success=i == 0))
    torch.manual_seed(0)
    return Learner(GraftPolicy(cfg.model), buffers, cfg)


class LinearCritic(nn.Module):
    """Q(s, a) = w . a for every state: one action direction everywhere."""

    def __init__(self, w: torch.Tensor) -> None:
        super().__init__()
        self.w = nn.Parameter(w)

    def forward(self, context, state, actions):
        q = actions.flatten(1) @ self.w  # (B,)
        return torch.stack([q, q])  # (C, B)


def test_a_state_independent_critic_is_fully_coherent_and_its_alignment_is_the_cosine_to_bc():
    learner = _learner()
    horizon, action_dim = learner.cfg.model.expert.horizon, learner.cfg.model.expert.action_dim
    w = torch.randn(horizon * action_dim, generator=torch.Generator().manual_seed(1))
    learner.critic = LinearCritic(w)
    probe = probe_set(learner, per_buffer=16)
    figures = measure(learner, probe)
    assert figures["coherence"] == pytest.approx(1.0, abs=1e-5)
    # Recompute the BC alignment by hand: cos(w, a - pi(s)) on the demonstration rows.
    batch = probe.batch
    prefix = learner.prefix_source.get(batch.obs_keys)
    state = learner._states(batch.obs_keys)
    with torch.no_grad():
        chunk = learner.policy.act(prefix, state, generator=torch.Generator().manual_seed(0)).actions
    direction = (batch.actions - chunk).flatten(1)[probe.demo_rows]
    expected = torch.nn.functional.cosine_similarity(direction, w[None].expand_as(direction), dim=1).mean()
    assert figures["bc_alignment"] == pytest.approx(float(expected), abs=1e-5)
    # dQ/da = w on every row; the paper's weights (lambda_q 1, lambda_bc 0.5) make the pull ||w|| itself.
    assert figures["q_pull"] == pytest.approx(float(w.norm()), rel=1e-5)
    recorded = (batch.actions - chunk).flatten(1)[probe.recorded_rows]
    assert figures["bc_distance"] == pytest.approx(float(recorded.norm(dim=1).mean()), rel=1e-5)
    hover = chunk.clone()
    hover[..., :-1] = 0.0
    online = probe.online_rows
    assert figures["q_hover"] == pytest.approx(float((hover.flatten(1) @ w)[online].mean()), abs=1e-4)


def test_probe_trains_only_the_critics_and_measures_on_schedule():
    learner = _learner()
    policy_before = learner.policy.trainable_state_dict()
    critic_before = [p.clone() for p in learner.critic.parameters()]
    rows = run_critic_probe(learner, iterations=5, every=2, per_buffer=8)
    assert [r["iteration"] for r in rows] == [0, 2, 4, 5]
    for row in rows:
        assert 0.0 <= row["coherence"] <= 1.0 + 1e-6 and -1.0 <= row["bc_alignment"] <= 1.0
        assert np.isfinite(row["q_policy"]) and np.isfinite(row["q_hover"])
    assert all(torch.equal(v, policy_before[k]) for k, v in learner.policy.trainable_state_dict().items())
    assert any(not torch.equal(a, b) for a, b in zip(critic_before, learner.critic.parameters(), strict=True))
    assert learner.iteration == 0  # critic iterations are not learner iterations: nothing is published


def test_without_recorded_demonstrations_the_pull_figures_are_nan():
    cfg = tiny_run_config("rl-cp")
    rng = np.random.default_rng(0)
    buffers = ReplayBuffers.from_run_config(cfg)
    for i in range(2):  # a person's corrections fill the demo buffer; nothing was recorded beforehand
        buffers.add_online_episode(synthetic_episode(f"o{i}", 12, cfg.model.prefix, rng, intervention_steps=(2, 8)))
    assert buffers.num_demo > 0 and buffers.demo.recorded_count == 0
    learner = Learner(GraftPolicy(cfg.model), buffers, cfg)
    figures = measure(learner, probe_set(learner, per_buffer=8))
    assert np.isnan(figures["q_pull"]) and np.isnan(figures["bc_distance"])
    assert np.isfinite(figures["coherence"])


def test_probe_refuses_a_bad_schedule():
    with pytest.raises(ValueError, match="must be >= 1"):
        run_critic_probe(_learner(), iterations=0, every=1)


def test_reranking_actor_runs_the_chunk_the_critics_value_most():
    from console.bench.critic_rerank import RerankingActor
    from graft_core.runtime.actor import ChunkActor
    from tests.core.toy_env import ToyReachEnv

    learner = _learner()
    obs, _ = ToyReachEnv(image_size=learner.cfg.model.prefix.image_size).reset(seed=3)
    # One candidate is the plain actor: the same seed gives the same chunk.
    plain, single = ChunkActor(learner.policy, 4, seed=7), RerankingActor(learner, 4, candidates=1, seed=7)
    plain.act(obs), single.act(obs)
    np.testing.assert_allclose(single.last_chunk.actions, plain.last_chunk.actions, atol=1e-6)
    # With several, the executed chunk is the candidate of highest value (here: largest first x action).
    scored = []

    def q_value(prefix, state, actions):
        scored.append(actions.detach().clone())
        return actions[:, 0, 0]

    learner.q_value = q_value
    picky = RerankingActor(learner, 4, candidates=6, seed=7)
    first = picky.act(obs)
    assert len(picky.queue) == 3 and first[0] == pytest.approx(picky.last_chunk.actions[0, 0])
    # The critics valued all six candidates once, and the chunk run is the one of highest value among them.
    assert len(scored) == 1 and scored[0].shape[0] == 6
    candidates = scored[0].numpy()
    assert len(np.unique(candidates[:, 0, 0])) == 6, "the candidates must differ for the choice to matter"
    best = int(np.argmax(candidates[:, 0, 0]))
    assert picky.last_chunk.actions[0, 0] == pytest.approx(candidates[:, 0, 0].max())
    np.testing.assert_allclose(picky.last_chunk.actions, candidates[best], atol=1e-6)
    with pytest.raises(ValueError, match="candidates"):
        RerankingActor(learner, 4, candidates=0)
