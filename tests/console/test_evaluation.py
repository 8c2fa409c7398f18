"""Frozen-policy evaluation: how many actions of each chunk run before the policy replans, and the grounding
share it measures."""

from __future__ import annotations

import numpy as np
import pytest
import torch

import console.run.evaluation as evaluation
from graft_core.model.policy import GraftPolicy
from graft_core.runtime.actor import ChunkActor
from tests.tiny_config import tiny_run_config


@pytest.mark.slow  # 5.4 s of the fast tier's minute
def test_evaluate_replans_every_execute_steps(monkeypatch):
    made: list[ChunkActor] = []

    class RecordingActor(ChunkActor):
        def __init__(self, *args, **kwargs):
            super().__init__(*args, **kwargs)
            self.replans = 0
            made.append(self)

        def _plan(self, obs):
            self.replans += 1
            return super()._plan(obs)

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


def test_attention_share_is_the_attention_mass_inside_the_union():
    union = np.array([0.0, 0.0, 1.0, 1.0])  # (P,)
    attention = np.array([[1.0, 1.0, 2.0, 0.0], [0.0, 0.0, 0.0, 3.0]])  # (N, P), rows unnormalised
    assert evaluation.attention_share(attention, union) == pytest.approx((0.5 + 1.0) / 2)
    assert evaluation.attention_share(np.array([[0.0, 5.0, 0.0, 0.0]]), union) == 0.0
    soft = np.array([0.0, 0.5, 1.0, 0.0])  # a soft mask counts its patches by their weight
    assert evaluation.attention_share(np.full((1, 4), 0.25), soft) == pytest.approx(soft.mean())


@pytest.mark.slow  # two tiny-policy episodes
def test_grounding_is_chance_for_uniform_attention_and_the_coverage_of_a_focused_patch():
    """Uniform attention puts exactly the union's area inside it, so grounding equals chance view by view;
    attention all on the patch most covered by each view's regions (read from the task at the replan) scores
    that patch's coverage, the most any attention can."""
    seen = {}
    best: dict[str, list[float]] = {}  # view -> the most-covered patch's coverage at each replan

    class SetAttention(ChunkActor):
        def __init__(self, policy, execute_steps, inside: bool):
            super().__init__(policy, execute_steps, seed=0)
            self.inside = inside

        def _plan(self, obs):
            info = super()._plan(obs)
            masks, valid = seen["env"].proposal_masks(noisy=False)  # (V, K, P), (V, K)
            for vi, (view, rows) in enumerate(info.attention.items()):
                if not self.inside:
                    info.attention[view] = np.ones_like(rows)
                elif valid[vi].any():
                    focused = np.zeros_like(rows)  # (N, P)
                    union = masks[vi][valid[vi]].max(0)  # (P,) coverage in [0, 1]
                    focused[:, int(np.argmax(union))] = 1.0
                    best.setdefault(view, []).append(float(union.max()))
                    info.attention[view] = focused
            return info

    torch.manual_seed(0)
    policy = GraftPolicy(tiny_run_config("graft").model).eval()
    views = list(policy.cfg.prefix.views)

    def run(inside: bool) -> evaluation.EvalResult:
        return evaluation.evaluate(
            policy,
            "petri_dish_delid",
            1,
            make_actor=lambda e: SetAttention(policy, e, inside),
            watch=lambda episode, env: seen.update(env=env),
        )

    uniform = run(inside=False)
    assert sorted(uniform.grounding) == sorted(uniform.chance) == sorted(views)
    for view in views:
        assert 0.0 < uniform.chance[view] < 1.0
        assert uniform.grounding[view] == pytest.approx(uniform.chance[view])
    focused = run(inside=True)
    for view in views:
        assert focused.grounding[view] == pytest.approx(np.mean(best[view]))
        assert focused.grounding[view] > uniform.grounding[view]
