"""`graft bench clone`: a behaviour clone given the true state drives the task and reports what it did."""

from __future__ import annotations

import json

import pytest

from console.cli import main


@pytest.mark.slow  # simulation rollouts: 1-3 s of the fast tier's minute
def test_a_clone_is_trained_on_the_demonstrations_and_scored_on_every_episode(tmp_path, capsys):
    out = tmp_path / "clone.json"
    args = ["bench", "clone", "--task", "liquid_transfer", "--demos", "2", "--episodes", "1", "--steps", "30"]
    assert main([*args, "--with", "tip_content", "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "given state + object offsets + tip_content" in printed and "replanned every 10" in printed
    result = json.loads(out.read_text())
    assert result["extra"] == ["tip_content"] and result["demos"] == 2 and result["replan"] == 10
    assert result["windows"] > 2 * 30  # every window of both demonstrations (each runs tens of steps)
    assert result["successes"] + sum(result["failure_modes"].values()) == 1  # the episode ended one way or another


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["--task", "nonesuch"], "unknown task"),
        (["--task", "petri_dish_delid", "--with", "tip_content"], "belongs to liquid_transfer"),
        (["--task", "petri_dish_delid", "--with", "nonesuch"], "unknown task state"),
        (["--task", "petri_dish_delid", "--replan", "11"], "replan must be between 1"),
        (["--task", "petri_dish_delid", "--demos", "0"], "must be positive"),
    ],
)
def test_bad_choices_are_refused_by_name(argv, message):
    with pytest.raises(SystemExit, match=message):
        main(["bench", "clone", *argv])
