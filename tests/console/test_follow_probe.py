"""`graft bench follow`: the gain of the TCP on each object's offset, from synthetic traces and the expert."""

from __future__ import annotations

import numpy as np
import pytest

from console.bench.follow_probe import FollowTraces, follow_gains, gains_over_time, record_traces


def test_a_tcp_that_follows_one_object_has_gain_one_on_it_and_zero_on_the_other():
    rng = np.random.default_rng(0)
    offsets = rng.uniform(-0.03, 0.03, (40, 2, 2))  # (N, K, 2)
    tcp = 0.4 + offsets[:, 1] + rng.normal(0, 1e-4, (40, 2))  # follows object 1
    gains = follow_gains(tcp, offsets)
    np.testing.assert_allclose(gains[1], [1.0, 1.0], atol=0.02)
    np.testing.assert_allclose(gains[0], [0.0, 0.0], atol=0.02)
    fixed = follow_gains(np.full((40, 2), 0.4) + rng.normal(0, 1e-4, (40, 2)), offsets)  # a replayed trajectory
    np.testing.assert_allclose(fixed, 0.0, atol=0.02)


def test_too_few_episodes_for_the_regression_are_refused():
    with pytest.raises(ValueError, match="cannot fit"):
        follow_gains(np.zeros((5, 2)), np.zeros((5, 2, 2)))


def test_steps_are_scored_while_enough_episodes_still_run():
    rng = np.random.default_rng(1)
    offsets = rng.uniform(-0.03, 0.03, (8, 1, 2))
    tcp = [np.tile(offsets[i, 0], (30 if i < 6 else 10, 1)) for i in range(8)]  # two episodes end early
    rows = gains_over_time(FollowTraces(["dish"], offsets, tcp, [True] * 8), stride=10)
    assert [(r["step"], r["episodes"]) for r in rows] == [(10, 8), (20, 6), (30, 6)]
    assert all(np.allclose(r["gains"]["dish"], 1.0) for r in rows)


@pytest.mark.slow
def test_the_scripted_expert_servos_to_the_dish():
    from sim.experts import make_expert

    traces = record_traces(
        "petri_dish_delid", lambda env: make_expert(env).act, episodes=6, seed=1_000_000, image_size=32, patch_size=8
    )
    assert all(traces.successes) and traces.offsets.shape == (6, 1, 2)
    rows = gains_over_time(traces)
    assert rows[1]["step"] == 20 and np.allclose(rows[1]["gains"][traces.objects[0]], 1.0, atol=0.05)
