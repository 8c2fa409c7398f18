"""Checkpoints: exact round trips, the prior feeding all four methods, and clear errors for bad files."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest
import torch

from graft_core.checkpoint import (
    CONFIG_FILE,
    WEIGHTS_FILE,
    CheckpointError,
    PriorModel,
    load_prior,
    model_config_from_dict,
    model_config_to_dict,
    policy_from_prior,
    read_config,
    save_prior,
)
from graft_core.config import METHODS
from graft_core.model.obs import batch_from_observations
from graft_core.synthetic import synthetic_episode
from tests.tiny_config import tiny_run_config


@pytest.fixture
def tiny_model_cfg():
    return tiny_run_config("graft").model


@pytest.fixture
def prior(tiny_model_cfg):
    torch.manual_seed(0)
    model = PriorModel(tiny_model_cfg)
    with torch.no_grad():  # make every tensor distinct from its initial value (zeros, ones stay otherwise)
        for p in model.parameters():
            p.add_(torch.randn_like(p) * 0.01)
    return model


def test_model_config_round_trips_through_json(tiny_model_cfg):
    data = json.loads(json.dumps(model_config_to_dict(tiny_model_cfg)))
    rebuilt = model_config_from_dict(data)
    assert rebuilt == tiny_model_cfg
    assert isinstance(rebuilt.prefix.views, tuple)  # JSON lists become the tuple fields again


def test_model_config_rejects_unknown_fields(tiny_model_cfg):
    data = model_config_to_dict(tiny_model_cfg)
    data["expert"]["widht"] = 3
    with pytest.raises(ValueError, match="widht"):
        model_config_from_dict(data)


def test_prior_round_trip_is_exact(prior, tmp_path):
    save_prior(tmp_path / "prior", prior, {"command": "test", "seed": 0})
    loaded = load_prior(tmp_path / "prior")
    expected, got = prior.state_dict(), loaded.state_dict()
    assert set(got) == set(expected)
    for part in ("prefix.", "anchors.", "flow_head.", "consistency_head."):
        assert any(k.startswith(part) for k in got), part
    for name, tensor in expected.items():
        assert torch.equal(got[name], tensor), name
    assert loaded.cfg == prior.cfg
    assert read_config(tmp_path / "prior")["meta"] == {"command": "test", "seed": 0}


def test_bfloat16_prior_halves_the_file_and_loads_rounded_weights(prior, tmp_path):
    save_prior(tmp_path / "f32", prior)
    save_prior(tmp_path / "bf16", prior, dtype=torch.bfloat16)
    f32_size = (tmp_path / "f32" / WEIGHTS_FILE).stat().st_size
    bf16_size = (tmp_path / "bf16" / WEIGHTS_FILE).stat().st_size
    assert bf16_size < 0.55 * f32_size
    loaded = load_prior(tmp_path / "bf16").state_dict()
    for name, tensor in prior.state_dict().items():
        assert loaded[name].dtype == torch.float32
        assert torch.equal(loaded[name], tensor.to(torch.bfloat16).float()), name


def _head_source(method):
    return "flow_head." if METHODS[method].model.expert.head == "flow" else "consistency_head."


@pytest.mark.parametrize("method", list(METHODS))
def test_policy_from_prior_loads_the_shared_prefix_and_the_methods_head(prior, tmp_path, method):
    save_prior(tmp_path / "prior", prior)
    policy = policy_from_prior(tmp_path / "prior", method)
    prior_state, state = prior.state_dict(), policy.state_dict()

    prefix_keys = [k for k in prior_state if k.startswith("prefix.")]
    assert prefix_keys and all(torch.equal(state[k], prior_state[k]) for k in prefix_keys)
    source = _head_source(method)
    head_keys = [k for k in state if k.startswith("head.")]
    assert head_keys and all(torch.equal(state[k], prior_state[source + k.removeprefix("head.")]) for k in head_keys)
    wants_anchors = METHODS[method].model.anchors.enabled
    assert (policy.anchors is not None) == wants_anchors
    if wants_anchors:
        assert all(torch.equal(state[k], prior_state[k]) for k in state if k.startswith("anchors."))
    assert policy.cfg.expert.head == METHODS[method].model.expert.head
    assert not any(p.requires_grad for p in policy.prefix.parameters())  # frozen for adaptation

    rng = np.random.default_rng(0)
    episode = synthetic_episode("e", 3, policy.cfg.prefix, rng)
    obs = batch_from_observations(episode.observations, policy.cfg.prefix)
    out = policy.infer(obs, generator=torch.Generator().manual_seed(0))
    assert out.actions.shape == (4, policy.cfg.expert.horizon, policy.cfg.expert.action_dim)
    assert torch.isfinite(out.actions).all() and out.actions.abs().max() <= 1.0


def test_flow_and_consistency_policies_differ_only_in_head(prior, tmp_path):
    save_prior(tmp_path / "prior", prior)
    fm = policy_from_prior(tmp_path / "prior", "rl-fm").state_dict()
    cp = policy_from_prior(tmp_path / "prior", "rl-cp").state_dict()
    assert set(fm) == set(cp)
    assert not all(torch.equal(fm[k], cp[k]) for k in fm if k.startswith("head."))


def test_missing_checkpoint_names_the_file(tmp_path):
    with pytest.raises(CheckpointError, match=str(tmp_path / "nowhere" / CONFIG_FILE)):
        policy_from_prior(tmp_path / "nowhere", "graft")


def test_corrupt_weights_name_the_file(prior, tmp_path):
    save_prior(tmp_path / "prior", prior)
    (tmp_path / "prior" / WEIGHTS_FILE).write_bytes(b"not a safetensors file at all")
    with pytest.raises(CheckpointError, match=f"{tmp_path / 'prior' / WEIGHTS_FILE}.*corrupt"):
        load_prior(tmp_path / "prior")


def test_corrupt_config_names_the_file(prior, tmp_path):
    save_prior(tmp_path / "prior", prior)
    (tmp_path / "prior" / CONFIG_FILE).write_text("{ truncated")
    with pytest.raises(CheckpointError, match=str(tmp_path / "prior" / CONFIG_FILE)):
        policy_from_prior(tmp_path / "prior", "rl-cp")


def test_mismatched_shapes_name_the_file_and_tensor(prior, tmp_path):
    save_prior(tmp_path / "prior", prior)
    config_path = tmp_path / "prior" / CONFIG_FILE
    config = json.loads(config_path.read_text())
    config["model"]["expert"]["mlp_width"] = 2 * config["model"]["expert"]["mlp_width"]
    config_path.write_text(json.dumps(config))
    with pytest.raises(CheckpointError, match=f"{tmp_path / 'prior' / WEIGHTS_FILE}.*shape mismatch.*mlp"):
        policy_from_prior(tmp_path / "prior", "graft")


def test_policy_from_prior_rejects_an_unknown_method(prior, tmp_path):
    save_prior(tmp_path / "prior", prior)
    with pytest.raises(ValueError, match="unknown method"):
        policy_from_prior(tmp_path / "prior", "rl-xx")


def test_method_configs_keep_the_priors_widths(tmp_path):
    cfg = tiny_run_config("graft").model
    wide = dataclasses.replace(cfg, expert=dataclasses.replace(cfg.expert, width=48))
    save_prior(tmp_path / "prior", PriorModel(wide))
    policy = policy_from_prior(tmp_path / "prior", "rl-fm")
    assert policy.cfg.expert.width == 48 and policy.cfg.prefix == cfg.prefix


def test_state_statistics_travel_with_the_prior(prior, tmp_path):
    prior.consistency_head.expert.state_norm.fit(torch.randn(50, 8) * 0.05 + 0.4)
    save_prior(tmp_path / "fitted", prior)
    fitted = policy_from_prior(tmp_path / "fitted", "rl-cp").head.expert.state_norm
    assert torch.equal(fitted.std, prior.consistency_head.expert.state_norm.std)


def test_a_version_1_checkpoint_is_refused_with_the_reason(prior, tmp_path):
    # Version 1 models did not add state and time to the action tokens: the weights would load and
    # act differently, so they are refused instead.
    save_prior(tmp_path / "old", prior)
    path = tmp_path / "old" / CONFIG_FILE
    config = json.loads(path.read_text())
    path.write_text(json.dumps({**config, "version": 1}))
    with pytest.raises(CheckpointError, match="version 1.*retrain") as err:
        load_prior(tmp_path / "old")
    assert str(path) in str(err.value)


def test_the_priors_frozen_success_is_read_per_method_and_only_for_the_weights_it_was_measured_on(tmp_path):
    import json
    import shutil

    from graft_core.checkpoint import DEFAULT_PRIOR_DIR, EVALUATION_FILE, prior_frozen_success, prior_identity
    from graft_core.config import METHODS

    tasks = {"petri_dish_delid", "centrifuge_tube_load", "liquid_transfer", "pipette_tip_attach"}
    shipped = {method: prior_frozen_success(DEFAULT_PRIOR_DIR, method) for method in METHODS}
    assert all(set(rates) == tasks for rates in shipped.values()), "the shipped prior's evaluation is incomplete"
    assert all(0.0 <= rate <= 1.0 for rates in shipped.values() for rate in rates.values())
    assert shipped["graft-union"] == shipped["graft"]  # the same policy from a prior: one rollout, one figure
    assert prior_frozen_success(DEFAULT_PRIOR_DIR, "no-such-method") == {}
    copy = tmp_path / "prior"
    shutil.copytree(DEFAULT_PRIOR_DIR, copy)
    assert prior_frozen_success(copy, "graft") == shipped["graft"]
    identity = prior_identity(copy)  # a caller that already holds the fingerprints gets the same answer
    assert prior_frozen_success(copy, "graft", identity) == shipped["graft"]
    assert prior_frozen_success(copy, "graft", {**identity, "prior": "0" * 16}) == {}  # not for other weights
    record = json.loads((copy / EVALUATION_FILE).read_text())
    record["prior"] = "0" * len(record["prior"])  # measured on other weights
    (copy / EVALUATION_FILE).write_text(json.dumps(record))
    assert prior_frozen_success(copy, "graft") == {}
    assert prior_frozen_success(tmp_path, "graft") == {}  # no evaluation at all
