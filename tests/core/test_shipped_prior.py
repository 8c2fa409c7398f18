"""The prior that ships with the project loads into the current model for every method, and acts."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from safetensors.torch import load_file

from graft_core.checkpoint import DEFAULT_PRIOR_DIR, load_prior, policy_from_prior, read_config
from graft_core.config import METHODS, method_config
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


def _shipped_tensors() -> dict[str, torch.Tensor]:
    """Every tensor of the shipped weights file, as stored, in float32."""
    return {k: v.float() for k, v in load_file(str(DEFAULT_PRIOR_DIR / "model.safetensors")).items()}


def test_shipped_prior_loads_every_tensor_of_the_file():
    stored, model = _shipped_tensors(), load_prior().state_dict()
    assert set(model) == set(stored)
    for name, value in stored.items():
        assert torch.equal(model[name], value), name


@pytest.mark.parametrize("method", sorted(METHODS))
def test_shipped_prior_loads_into_every_method_and_acts(method):
    stored = _shipped_tensors()
    policy = policy_from_prior(DEFAULT_PRIOR_DIR, method).eval()
    own = policy.state_dict()
    # The prefix, the method's head (its expert included) and, where the method has them, the anchors:
    # each policy tensor is the file's tensor of that name. Only the pretraining lookahead stays behind.
    preset = method_config(method).model
    head = "flow_head." if preset.expert.head == "flow" else "consistency_head."
    expected = {}
    for name, value in stored.items():
        if name.startswith(("prefix.", "anchors.")):
            expected[name] = value
        elif name.startswith(head) and ".expert.lookahead_out." not in name:
            expected["head." + name.removeprefix(head)] = value
    if not preset.anchors.enabled:
        expected = {k: v for k, v in expected.items() if not k.startswith("anchors.")}
    assert any(k.startswith("head.") for k in expected) and any(k.startswith("prefix.") for k in expected)
    assert set(own) == set(expected), sorted(set(own) ^ set(expected))[:5]
    for name, value in expected.items():
        assert torch.equal(own[name], value), name
    episode = synthetic_episode("shipped", 1, policy.cfg.prefix, np.random.default_rng(0))
    out = policy.infer(batch_from_observations(episode.observations[:1], policy.cfg.prefix))
    assert out.actions.shape == (1, 10, 7) and torch.isfinite(out.actions).all()
