"""Offline BC on demonstrations (the `graft bench demo-bc` baseline): it fits, and leaves the prefix alone."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from graft_core.demo_finetune import DemoFinetuneConfig, DemoFinetuner
from graft_core.model.policy import GraftPolicy
from graft_core.synthetic import synthetic_episode
from tests.tiny_config import tiny_run_config


def _setup(lr: float = 1e-3):
    torch.manual_seed(0)
    policy = GraftPolicy(tiny_run_config("rl-cp").model)
    rng = np.random.default_rng(0)
    demos = [synthetic_episode(f"d{i}", 8, policy.cfg.prefix, rng, demonstration=True) for i in range(2)]
    return policy, demos, DemoFinetuner(policy, demos, DemoFinetuneConfig(lr=lr, batch_size=8))


def test_bc_loss_falls_and_only_the_trainable_pathway_moves():
    policy, _, tuner = _setup()
    prefix_before = {k: v.clone() for k, v in policy.prefix.state_dict().items()}
    head_before = {k: v.clone() for k, v in policy.trainable_state_dict().items()}
    losses = tuner.train(60)
    assert len(losses) == 60 and tuner.steps == 60
    assert np.mean(losses[-10:]) < 0.7 * np.mean(losses[:10])
    for name, value in policy.prefix.state_dict().items():
        assert torch.equal(value, prefix_before[name]), name
    moved = [k for k, v in policy.trainable_state_dict().items() if not torch.equal(v, head_before[k])]
    assert any(k.startswith("head.") for k in moved)
    assert not policy.training  # left ready for evaluation


def test_precomputed_prefix_matches_a_fresh_pass_for_every_window():
    policy, _, tuner = _setup()
    rows = torch.arange(tuner.num_windows)
    obs, _ = tuner.data.batch(rows)
    fresh = policy.encode(obs).to_tensors()
    for name, value in fresh.items():
        torch.testing.assert_close(tuner.prefix[name], value)


def test_bad_requests_are_refused():
    policy, demos, tuner = _setup()
    with pytest.raises(ValueError, match="steps must be >= 0"):
        tuner.train(-1)
    with pytest.raises(ValueError, match="no expert action labels"):
        DemoFinetuner(policy, demos, DemoFinetuneConfig(expert_labels=True))
