"""bf16 autocast runs only where the hardware does bf16 math: pretraining and the learner's prefix follow it."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

import graft_core.precision
from graft_core.demos import demo_dataset
from graft_core.model.policy import GraftPolicy
from graft_core.prefix_source import FreshPrefix
from graft_core.pretrain import PretrainConfig, fresh_prior, train_step
from graft_core.replay.frames import FrameStore
from graft_core.synthetic import synthetic_episode
from tests.tiny_config import tiny_run_config


@pytest.fixture(params=[False, True], ids=["no-bf16-hardware", "bf16-hardware"])
def bf16_hardware(request, monkeypatch):
    for module in ("graft_core.pretrain", "graft_core.prefix_source"):
        monkeypatch.setattr(f"{module}.bf16_autocast_is_fast", lambda device_type="cpu": request.param)
    return request.param


def test_the_check_answers_for_this_machine_without_error():
    assert isinstance(graft_core.precision.bf16_autocast_is_fast("cpu"), bool)
    assert graft_core.precision.bf16_autocast_is_fast("mps") is False


def test_pretraining_autocasts_the_prefix_only_on_bf16_hardware(bf16_hardware):
    model_cfg = tiny_run_config("graft").model
    rng = np.random.default_rng(0)
    records = [synthetic_episode("d0", 12, model_cfg.prefix, rng, demonstration=True)]
    dataset = demo_dataset(records, model_cfg.prefix, model_cfg.expert.horizon)
    cfg = dataclasses.replace(PretrainConfig(), steps=1, batch_size=2, num_threads=1, bf16_prefix=True)
    prior, optimizer, generator = fresh_prior(model_cfg, cfg, dataset)
    seen = []
    prior.prefix.register_forward_hook(lambda *_: seen.append(torch.is_autocast_enabled("cpu")))
    train_step(prior, optimizer, dataset, 0, cfg, generator)
    assert seen and all(enabled == bf16_hardware for enabled in seen)


def test_the_learners_prefix_autocasts_only_on_bf16_hardware(bf16_hardware):
    policy = GraftPolicy(tiny_run_config("graft").model)
    assert FreshPrefix(policy, FrameStore(), bf16=True).autocast == bf16_hardware
    assert FreshPrefix(policy, FrameStore(), bf16=False).autocast is False
