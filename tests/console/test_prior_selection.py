"""Choosing the pretraining checkpoint by closed-loop success: the best wins, scores are cached."""

from __future__ import annotations

import json

import pytest

import console.run.prior_selection as selection_module
from console.run.evaluation import EvalResult
from console.run.prior_selection import SELECTION_FILE, select_checkpoint

# successes per (step, task) that the fake rollouts report
SUCCESSES = {250: {"a": 1, "b": 0}, 500: {"a": 3, "b": 2}, 750: {"a": 2, "b": 3}}


@pytest.fixture
def fake_run(tmp_path, monkeypatch):
    for step in SUCCESSES:
        directory = tmp_path / "checkpoints" / f"step_{step:07d}"
        directory.mkdir(parents=True)
        (directory / "config.json").write_text(json.dumps({"meta": {"step": step}}))
    rollouts = []

    def fake_evaluate(policy, task, episodes, seed):
        rollouts.append((policy, task))
        return EvalResult(task=task, episodes=episodes, successes=SUCCESSES[policy][task])

    monkeypatch.setattr(selection_module, "policy_from_prior", lambda d, method: _Policy(int(d.name[5:])))
    monkeypatch.setattr(selection_module, "read_config", lambda d: json.loads((d / "config.json").read_text()))
    monkeypatch.setattr(selection_module, "evaluate", fake_evaluate)
    return tmp_path, rollouts


class _Policy(int):
    def eval(self):
        return int(self)


def test_the_most_successful_checkpoint_wins_ties_going_to_the_later_step(fake_run):
    run, rollouts = fake_run
    selection = select_checkpoint(run, ["a", "b"], episodes=5)
    assert [s.total for s in selection.scores] == [1, 5, 5]
    assert selection.best.step == 750  # 5 == 5: the later, longer-trained checkpoint
    assert len(rollouts) == 6  # every checkpoint on every task


def test_scores_are_cached_and_rescored_only_under_new_settings(fake_run):
    run, rollouts = fake_run
    select_checkpoint(run, ["a", "b"], episodes=5)
    again = select_checkpoint(run, ["b", "a"], episodes=5)
    assert len(rollouts) == 6 and again.best.step == 750  # nothing rolled out twice
    saved = json.loads((run / SELECTION_FILE).read_text())
    assert [s["step"] for s in saved["scores"]] == [250, 500, 750]
    select_checkpoint(run, ["a", "b"], episodes=6)
    assert len(rollouts) == 12


def test_a_run_without_checkpoints_is_a_clear_error(tmp_path):
    with pytest.raises(FileNotFoundError, match="no pretraining checkpoints"):
        select_checkpoint(tmp_path, ["a"], episodes=1)
