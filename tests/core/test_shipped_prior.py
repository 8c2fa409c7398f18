"""The prior that ships with the project loads into the current model for every method, and acts."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from graft_core.checkpoint import DEFAULT_PRIOR_DIR, load_prior, policy_from_prior, read_config
from graft_core.config import METHODS
from graft_core.model.obs import batch_from_observations
from graft_core.model.state_norm import MIN_STD
from graft_core.synthetic import synthetic_episode

MAX_MB = 25


def test_shipped_prior_is_small_enough_and_says_how_it_was_made():
    weights = DEFAULT_PRIOR_DIR / "model.safetensors"
    assert weights.stat().st_size <= MAX_MB * 1e6
    meta = read_config(DEFAULT_PRIOR_DIR)["meta"]
    assert meta["command"].startswith("graft pretrain") and "--seed" in meta["command"]


def test_shipped_prior_standardises_the_state_with_fitted_statistics():
    # `--state-norm fit`: both heads carry the statistics of the demonstration frames, not the identity.
    prior = load_prior()
    flow, consistency = prior.flow_head.expert.state_norm, prior.consistency_head.expert.state_norm
    assert torch.equal(flow.mean, consistency.mean) and torch.equal(flow.std, consistency.std)
    assert not torch.equal(consistency.std, torch.ones(8))
    assert (consistency.std >= MIN_STD).all() and (consistency.std[:3] > MIN_STD).all()  # the TCP moves


@pytest.mark.parametrize("method", sorted(METHODS))
def test_shipped_prior_loads_into_every_method_and_acts(method):
    prior = load_prior()
    policy = policy_from_prior(DEFAULT_PRIOR_DIR, method).eval()
    for name, value in prior.prefix.state_dict().items():
        assert torch.equal(policy.prefix.state_dict()[name], value), name
    episode = synthetic_episode("shipped", 1, policy.cfg.prefix, np.random.default_rng(0))
    out = policy.infer(batch_from_observations(episode.observations[:1], policy.cfg.prefix))
    assert out.actions.shape == (1, 10, 7) and torch.isfinite(out.actions).all()
