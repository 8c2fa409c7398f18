"""A run remembers the prior it started from: resuming or exporting it over a replaced prior is refused."""

from __future__ import annotations

import json

import pytest

from console.run.factory import PRIOR_FILE, check_prior
from graft_core.checkpoint import prior_identity


def _prior(folder, weights: bytes, config: str):
    folder.mkdir(exist_ok=True)
    (folder / "model.safetensors").write_bytes(weights)
    (folder / "config.json").write_text(config)
    return folder


def test_a_run_records_its_prior_and_refuses_a_replaced_one(tmp_path):
    prior = _prior(tmp_path / "prior", b"weights", '{"model": {}}')
    run = tmp_path / "run"
    run.mkdir()
    check_prior(run, prior)
    assert json.loads((run / PRIOR_FILE).read_text()) == prior_identity(prior)
    check_prior(run, prior)  # the same files: accepted
    _prior(prior, b"re-pretrained weights", '{"model": {}}')
    with pytest.raises(ValueError, match=r"is not the prior .* started from \(prior [0-9a-f]{16} -> [0-9a-f]{16}\)"):
        check_prior(run, prior)
    _prior(prior, b"weights", '{"model": {"flow_steps": 5}}')
    with pytest.raises(ValueError, match=r"prior_config"):
        check_prior(run, prior)


def test_a_run_made_before_priors_were_recorded_is_not_checked(tmp_path):
    prior = _prior(tmp_path / "prior", b"weights", "{}")
    run = tmp_path / "old-run"
    (run / "episodes").mkdir(parents=True)
    check_prior(run, prior)
    assert not (run / PRIOR_FILE).exists()
