"""Frozen-policy evaluation: how many actions of each chunk run before the policy replans."""

from __future__ import annotations

import pytest
import torch

import console.evaluation as evaluation
from graft_core.model.policy import GraftPolicy
from graft_core.runtime.actor import ChunkActor
from tests.tiny_config import tiny_run_config


def test_evaluate_replans_every_execute_steps(monkeypatch):
    made: list[ChunkActor] = []

    class RecordingActor(ChunkActor):
        def __init__(self, *args, **kwargs):
            super().__init__(*args, **kwargs)
            self.replans = 0
            made.append(self)

        def _replan(self, obs):
            self.replans += 1
            super()._replan(obs)

    monkeypatch.setattr(evaluation, "ChunkActor", RecordingActor)
    torch.manual_seed(0)
    policy = GraftPolicy(tiny_run_config("rl-cp").model).eval()
    result = evaluation.evaluate(policy, "petri_dish_delid", 1, execute_steps=4)
    (actor,) = made
    assert actor.execute_steps == 4
    steps = result.lengths[0]
    assert actor.replans == -(-steps // 4)  # one chunk per 4 steps, the last one maybe cut short
    evaluation.evaluate(policy, "pipette_tip_attach", 0)
    assert made[1].execute_steps == 3  # without the option: the task's own e
    with pytest.raises(ValueError, match="execute_steps"):
        evaluation.evaluate(policy, "petri_dish_delid", 1, execute_steps=0)  # refused, not the default
