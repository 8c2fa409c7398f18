"""The deployable policy: exported weights load back exactly, and nothing of training travels with them."""

from __future__ import annotations

import json

import pytest
import torch

from graft_core.checkpoint import CheckpointError, PriorModel, prior_config, save_prior
from graft_core.deploy import export_policy, load_policy
from graft_core.model.policy import GraftPolicy
from tests.tiny_config import tiny_run_config


def test_export_round_trip_keeps_every_weight(tmp_path):
    torch.manual_seed(0)
    policy = GraftPolicy(tiny_run_config("graft").model)
    export_policy(policy, tmp_path / "policy", {"run": "test"})
    loaded = load_policy(tmp_path / "policy")
    for name, value in policy.state_dict().items():
        assert torch.equal(loaded.state_dict()[name], value), name
    names = set(loaded.state_dict())
    assert any(n.startswith("anchors.") for n in names) and any(n.startswith("prefix.") for n in names)
    assert not any("critic" in n for n in names)
    config = json.loads((tmp_path / "policy" / "config.json").read_text())
    assert "critic" not in config["model"], "the critics' settings are training machinery"


def test_a_prior_is_not_a_deployable_policy(tmp_path):
    save_prior(tmp_path / "prior", PriorModel(prior_config(tiny_run_config("graft").model)))
    with pytest.raises(CheckpointError, match="config.json: expected a 'policy' checkpoint"):
        load_policy(tmp_path / "prior")


def test_leaving_out_a_config_section_that_does_not_exist_is_refused(tmp_path):
    from graft_core.checkpoint import save_checkpoint

    policy = GraftPolicy(tiny_run_config("rl-cp").model)
    with pytest.raises(ValueError, match="no model config sections"):
        save_checkpoint(tmp_path / "x", policy.state_dict(), policy.cfg, "policy", drop_model_sections=("critics",))
    assert not (tmp_path / "x").exists()
