"""The console's live measure of where the policy looks: attention inside the task's proposal regions."""

from __future__ import annotations

import numpy as np
import pytest

from console.live.grounding_meter import GroundingMeter
from console.viewer.status_panel import grounding_line
from graft_core.runtime.actor import ChunkInfo
from tests.console.helpers import wait_for


class _Regions:
    """Four patches per view; the side view's region is patches 0-1, the wrist's region slot is empty."""

    def proposal_masks(self, noisy: bool = False):
        masks = np.zeros((2, 2, 4), np.float32)
        masks[0, 0, :2] = 1.0
        valid = np.array([[True, False], [False, False]])
        return masks, valid


def _chunk(side_rows: list[list[float]]) -> ChunkInfo:
    attention = {"side": np.array(side_rows), "wrist": np.full((1, 4), 0.25)}
    return ChunkInfo(0, np.zeros((10, 7)), attention, "anchors", 0.01)


def test_the_share_inside_the_regions_is_measured_per_chunk_and_averaged_over_the_recent_ones():
    meter = GroundingMeter(_Regions(), ["side", "wrist"])
    meter.observe(_chunk([[3.0, 1.0, 0.0, 0.0], [0.0, 0.0, 1.0, 1.0]]))  # anchors: all in, all out -> 0.5
    meter.observe(_chunk([[1.0, 1.0, 1.0, 1.0]]))  # spread evenly -> 0.5 of it inside half the view
    meter.observe(_chunk([[1.0, 0.0, 0.0, 0.0]]))  # all inside -> 1.0
    figures = meter.figures()
    assert figures["chunks"] == 3
    assert figures["side"] == pytest.approx({"share": (0.5 + 0.5 + 1.0) / 3, "chance": 0.5})
    assert "wrist" not in figures  # no region in view: nothing to measure there
    assert meter.figures(last=1)["side"]["share"] == pytest.approx(1.0)
    line = grounding_line(figures)
    assert "side 67% (even 50%)" in line and "last 3 chunks" in line
    assert grounding_line(None) == grounding_line({"chunks": 0}) == ""


def test_the_console_status_carries_the_live_runs_grounding(live):
    _, manager = live
    figures = wait_for(lambda: manager.status().get("grounding", {}).get("side"), 30)
    assert 0.0 <= figures["share"] <= 1.0 and 0.0 < figures["chance"] < 1.0
    assert manager.status()["grounding"]["chunks"] >= 1


def test_the_grounding_bench_reads_only_the_chunks_and_episodes_since_its_last_reading():
    from types import SimpleNamespace

    from console.commands.bench_grounding import _reading

    meter = GroundingMeter(_Regions(), ["side", "wrist"])
    learner = SimpleNamespace(stats=lambda: {"iteration": 7.0})
    pacing = {"updates_per_env_step": 0.25, "held_s": 3.0, "held_share": 0.4}
    runtime = SimpleNamespace(
        learner=learner, actor=SimpleNamespace(policy_version=5), episode_index=2, env_steps=90, pacing=lambda: pacing
    )
    config = SimpleNamespace(model=SimpleNamespace(prefix=SimpleNamespace(views=("side", "wrist"))))
    history = [{"autonomous_success": True, "intervened": False}]
    manager = SimpleNamespace(
        grounding=meter, run=SimpleNamespace(runtime=runtime, config=config), history=lambda: list(history)
    )
    meter.observe(_chunk([[0.0, 0.0, 1.0, 1.0]]))  # all outside
    first, seen = _reading(manager, 0, started=0.0)
    meter.observe(_chunk([[1.0, 0.0, 0.0, 0.0]]))  # all inside
    history += [{"autonomous_success": False, "intervened": True}, {"autonomous_success": False, "intervened": False}]
    second, seen = _reading(manager, seen, started=0.0, episodes_since=first["new_episodes"])
    assert (first["chunks"], second["chunks"], seen) == (1, 1, 2)
    assert first["side"]["share"] == pytest.approx(0.0) and second["side"]["share"] == pytest.approx(1.0)
    assert second["learner_updates"] == 7 and second["policy_version"] == 5 and "wrist" not in second
    assert (first["new_episodes"], first["autonomous_successes"], first["intervened"]) == (1, 1, 0)
    assert (second["new_episodes"], second["autonomous_successes"], second["intervened"]) == (2, 0, 1)
    assert second["sim_waited_share"] == 0.4 and second["env_steps"] == 90


def test_the_console_status_carries_the_critics_value_of_the_chunk_in_use(live):
    from console.viewer.status_panel import critics_line

    _, manager = live
    value = wait_for(lambda: manager.status().get("chunk_value"), 60)  # once the actor holds published critics
    assert np.isfinite(value)
    line = critics_line({"critic/q_mean": 0.5}, value)
    assert f"this chunk Q {value:.2f}" in line and "replay Q 0.50" in line and "best of" not in line
    assert manager.status()["chunk_candidates"] == 1  # the paper's actor: one sample
    assert f"this chunk Q {value:.2f} (their best of 8)" in critics_line({"critic/q_mean": 0.5}, value, 8)


def test_the_console_status_carries_the_frozen_success_of_the_runs_own_method_from_its_prior(
    live, console_root, monkeypatch
):
    import json

    import console.live.run_manager as run_manager
    from graft_core.checkpoint import EVALUATION_FILE, EVALUATION_FORMAT, EVALUATION_VERSION, prior_identity

    _, manager = live
    hashed = []
    monkeypatch.setattr(run_manager, "prior_identity", lambda d: hashed.append(d) or prior_identity(d))
    manager._run_prior = None  # as on the run's first status
    status = manager.status()
    run = manager.run
    method, task = run.spec.method, run.spec.task
    other = "rl-cp" if method != "rl-cp" else "rl-fm"
    record = {
        "format": EVALUATION_FORMAT,
        "version": EVALUATION_VERSION,
        **prior_identity(run.spec.prior_dir),
        "methods": {method: {task: {"success_rate": 0.3}}, other: {task: {"success_rate": 0.7}}},
    }
    path = console_root / "prior" / EVALUATION_FILE
    assert str(path.parent) == str(run.spec.prior_dir) and status["prior_success"] is None  # none measured yet
    path.write_text(json.dumps(record))
    try:
        assert manager.status()["prior_success"] == 0.3  # its own method's start, not another's
        assert len(hashed) == 1  # the weights are hashed once per run, not at every poll
    finally:
        path.unlink()
