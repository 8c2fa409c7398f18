"""`graft bench draws`: a policy's chunks drawn again at the same moments, without changing its episodes."""

from __future__ import annotations

import numpy as np
import pytest
import torch

import console.bench.draws_probe as draws_probe
from console.cli import main
from console.run.evaluation import evaluate
from graft_core.model.policy import GraftPolicy
from graft_core.runtime.actor import ChunkActor
from tests.tiny_config import tiny_run_config


def test_the_executed_move_is_the_first_e_translations_in_mm() -> None:
    actions = np.zeros((2, 5, 7))  # (K, H, A)
    actions[0, :, 0] = 1.0  # +x at every step: 10 mm a step
    actions[1, :2, 1] = -0.5  # -y for two steps only
    actions[:, :, 3:] = 9.0  # rotations and the gripper do not move the TCP
    moves = draws_probe.executed_moves(actions, execute_steps=3)
    assert moves == pytest.approx(np.array([[30.0, 0.0, 0.0], [0.0, -10.0, 0.0]]))


def test_the_summary_reads_the_last_replan_of_each_episode() -> None:
    rows = draws_probe.DrawRows()
    for episode, aim in ((0, [4.0, -1.0, 0.0]), (0, [1.0, 2.0, 3.0]), (1, [-3.0, 4.0, 1.0])):
        rows.episodes.append(episode)
        rows.move_sd_mm.append(np.array([0.1, 0.2, 0.3]))
        rows.aim_mm.append(np.array(aim))
    summary = draws_probe.summarise(rows)
    assert (summary["replans"], summary["episodes_near"]) == (3, 2)
    assert summary["median_draw_sd_mm"] == pytest.approx([0.1, 0.2, 0.3])
    assert summary["median_abs_aim_mm"] == pytest.approx([3.0, 2.0, 1.0])
    assert summary["last_replan_median_abs_aim_mm"] == pytest.approx([2.0, 3.0, 2.0])  # episode 0's second row
    assert summary["last_replan_aim_sd_over_episodes_mm"] == pytest.approx([2.0, 1.0, 1.0])
    assert draws_probe.summarise(draws_probe.DrawRows()) == {"replans": 0, "episodes_near": 0}


@pytest.mark.slow  # two tiny-policy pipette episodes
def test_the_probe_draws_at_every_replan_near_the_object_and_leaves_the_episode_as_it_was(monkeypatch) -> None:
    torch.manual_seed(0)
    policy = GraftPolicy(tiny_run_config("rl-cp").model).eval()
    chunks: dict[str, list[np.ndarray]] = {"plain": [], "probed": []}

    def recording(kind: str, make_actor):
        def make(execute_steps: int) -> ChunkActor:
            actor = make_actor(execute_steps)
            actor.chunk_listeners.append(lambda info: chunks[kind].append(info.actions.copy()))
            return actor

        return make

    plain_actor = recording("plain", lambda e: ChunkActor(policy, e, seed=0))
    plain = evaluate(policy, "pipette_tip_attach", 1, seed=0, make_actor=plain_actor)  # the layouts of seed 0

    def evaluate_recorded(*args, make_actor, **kwargs):
        return evaluate(*args, make_actor=recording("probed", make_actor), **kwargs)

    monkeypatch.setattr(draws_probe, "evaluate", evaluate_recorded)
    # Everywhere is within 10 m of the tip: every replan is probed.
    figures, rows = draws_probe.probe_draws(policy, "pipette_tip_attach", "tip1", 10_000.0, 1, draws=4, seed=0)
    assert figures["lengths"] == plain.lengths and figures["failure_modes"] == plain.failure_modes
    assert len(chunks["probed"]) == len(chunks["plain"]) == figures["replans"] == len(rows.episodes) > 0
    for probed, alone in zip(chunks["probed"], chunks["plain"], strict=True):
        assert np.array_equal(probed, alone), "the probe's draws changed the episode's own chunks"
    sd = np.array(rows.move_sd_mm)  # (R, 3)
    assert np.all(np.isfinite(sd)) and np.all(sd.max(axis=0) > 0), "an untrained policy's draws differ"
    assert all(np.all(np.isfinite(aim)) for aim in rows.aim_mm)
    # Nowhere is within a micrometre of it: nothing is probed, and the figures say so.
    figures, _ = draws_probe.probe_draws(policy, "pipette_tip_attach", "tip1", 1e-3, 1, draws=4, seed=0)
    assert figures["replans"] == 0 and figures["lengths"] == plain.lengths


def test_bad_arguments_are_refused() -> None:
    policy = GraftPolicy(tiny_run_config("rl-cp").model).eval()
    with pytest.raises(ValueError, match="at least 2"):
        draws_probe.probe_draws(policy, "pipette_tip_attach", "tip1", 30.0, 1, draws=1)
    with pytest.raises(ValueError, match="no object 'lid'.*tip1"):
        draws_probe.probe_draws(policy, "pipette_tip_attach", "lid", 30.0, 1)
    with pytest.raises(SystemExit, match="unknown task"):
        main(["bench", "draws", "somewhere", "--task", "mop_floor", "--object", "tip1"])
    with pytest.raises(SystemExit, match="--within above 0"):
        main(["bench", "draws", "somewhere", "--task", "pipette_tip_attach", "--object", "tip1", "--within", "0"])
