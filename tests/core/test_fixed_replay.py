"""The learner on a fixed replay (`graft bench critic --learn`): evaluations on schedule, the actor trained."""

from __future__ import annotations

import pytest
import torch

from console.bench.fixed_replay import learn_on_fixed_replay
from tests.core.test_critic_probe import _learner


def test_evaluates_at_each_count_and_trains_the_actor_in_between():
    learner = _learner()
    seen: list[tuple[int, dict]] = []

    def evaluate(policy) -> dict:
        assert policy is learner.policy
        seen.append((learner.iteration, {k: v.clone() for k, v in policy.trainable_state_dict().items()}))
        return {"successes": len(seen)}

    rows = learn_on_fixed_replay(learner, [0, 2, 3], evaluate)
    assert [r["iterations"] for r in rows] == [0, 2, 3]
    assert [it for it, _ in seen] == [0, 2, 3] and learner.iteration == 3
    assert [r["successes"] for r in rows] == [1, 2, 3]
    assert "actor/bc" not in rows[0]  # nothing was learnt before the first evaluation
    assert rows[0]["chunk_rms_change"] == 0.0 and rows[0]["chunk_drift"] == [0.0] * learner.cfg.model.expert.action_dim
    assert rows[-1]["chunk_rms_change"] > 0
    for row in rows[1:]:
        assert row["actor/bc"] >= 0 and "actor/q" in row and "critic/q_mean" in row and row["critic/loss"] >= 0
    before, after = seen[0][1], seen[-1][1]
    assert any(not torch.equal(before[k], after[k]) for k in before)


@pytest.mark.parametrize("counts", [[], [3, 1], [1, 1], [-1, 2]])
def test_refuses_a_schedule_that_is_not_ascending(counts):
    with pytest.raises(ValueError, match="ascending"):
        learn_on_fixed_replay(_learner(), counts, lambda policy: {})
