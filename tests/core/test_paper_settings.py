"""The methods' defaults are the paper's stated values (METHOD section, Algorithm 1 and the protocol)."""

from __future__ import annotations

import pytest

import sim
from graft_core.config import method_config

METHODS = ("rl-fm", "rl-cp", "graft-union", "graft")


@pytest.mark.parametrize("method", METHODS)
def test_learning_follows_algorithm_1(method):
    cfg = method_config(method)
    assert cfg.replay.min_online_windows == 100  # the learner starts at 100 online windows
    assert cfg.replay.gamma == 0.98  # eq. (critic_target)
    assert cfg.replay.recorded_demo_share == 0.0  # half online, half demo, the demo half uniform
    assert (cfg.learner.critic_updates, cfg.learner.actor_updates) == (2, 1)
    assert (cfg.learner.lambda_bc, cfg.learner.lambda_q, cfg.learner.lambda_gen) == (0.5, 1.0, 0.0)
    assert cfg.learner.q_warmup == 0 and cfg.learner.conservative_alpha == 0.0
    assert cfg.learner.q_through_rotation and not cfg.learner.q_centred_gradient
    assert cfg.model.expert.horizon == cfg.replay.horizon == 10  # H
    assert cfg.model.critic.num_critics == 2  # twin critics


def test_grounding_and_anchors_use_the_papers_single_configuration():
    for method, objective in (("graft-union", "union"), ("graft", "freedice")):
        cfg = method_config(method)
        g, a = cfg.grounding, cfg.model.anchors
        assert g.objective == objective and g.period == 10  # every ten iterations
        assert (g.lambda_anc, g.m_dup, g.alpha, g.beta) == (0.25, 0.90, 0.4, 0.5)
        assert a.enabled and (a.tau_a, a.temperature_g, a.alpha_g, a.beta_g) == (0.5, 1.5, 0.1, 0.04)
    for method in ("rl-fm", "rl-cp"):
        cfg = method_config(method)
        assert cfg.grounding.objective == "none" and not cfg.model.anchors.enabled


def test_execution_length_is_ten_but_three_on_the_pipette_task():
    for task in ("petri_dish_delid", "centrifuge_tube_load", "liquid_transfer"):
        assert sim.TASKS[task].execute_steps == 10
    assert sim.TASKS["pipette_tip_attach"].execute_steps == 3
