"""`graft eval-prior`: each method's frozen start measured once, shared where the policy is the same, resumable."""

from __future__ import annotations

import json
import shutil

import pytest

import console.run.prior_evaluation as prior_evaluation
from console.run.evaluation import EvalResult
from console.run.prior_evaluation import evaluate_prior
from graft_core.checkpoint import DEFAULT_PRIOR_DIR, EVALUATION_FILE, prior_frozen_success

SUCCESSES = {"rl-fm": 4, "rl-cp": 3, "graft": 2}  # what the fake rollouts report, by the policy's method


@pytest.fixture
def prior(tmp_path, monkeypatch):
    """A copy of the shipped prior's files without its evaluation, and rollouts that record what they ran."""
    copy = tmp_path / "prior"
    copy.mkdir()
    for name in ("config.json", "model.safetensors"):
        shutil.copy(DEFAULT_PRIOR_DIR / name, copy / name)
    rollouts, built = [], []

    def fake_evaluate(policy, task, episodes, seed):
        rollouts.append((policy.method, task))
        return EvalResult(task=task, episodes=episodes, successes=SUCCESSES[policy.method], failure_modes={"x": 1})

    class _Policy:
        def __init__(self, method):
            self.method = method

        def eval(self):
            return self

    def build(directory, method):
        built.append(method)
        return _Policy(method)

    monkeypatch.setattr(prior_evaluation, "policy_from_prior", build)
    monkeypatch.setattr(prior_evaluation, "evaluate", fake_evaluate)
    return copy, rollouts, built


def test_each_method_gets_its_own_figure_and_graft_union_shares_grafts_policy(prior):
    directory, rollouts, built = prior
    methods = ["rl-fm", "rl-cp", "graft", "graft-union"]
    evaluate_prior(directory, methods, ["petri_dish_delid", "liquid_transfer"], episodes=5)
    # graft-union's policy from the prior is graft's (the same head and anchors): it is not rolled out again,
    # and each method's policy is built once for all its tasks.
    assert built == ["rl-fm", "rl-cp", "graft"]
    assert sorted(rollouts) == sorted(
        (m, t) for m in ("rl-fm", "rl-cp", "graft") for t in ("petri_dish_delid", "liquid_transfer")
    )
    assert prior_frozen_success(directory, "rl-fm") == {"petri_dish_delid": 0.8, "liquid_transfer": 0.8}
    assert prior_frozen_success(directory, "rl-cp")["liquid_transfer"] == 0.6
    assert prior_frozen_success(directory, "graft-union") == prior_frozen_success(directory, "graft")
    record = json.loads((directory / EVALUATION_FILE).read_text())
    assert record["methods"]["graft-union"]["liquid_transfer"]["same_policy_as"] == "graft"
    assert record["methods"]["rl-cp"]["petri_dish_delid"]["failure_modes"] == {"x": 1}


def test_an_interrupted_evaluation_keeps_what_it_measured_and_resumes(prior, monkeypatch):
    directory, rollouts, built = prior
    real = prior_evaluation.evaluate

    def stop_on_graft(policy, task, episodes, seed):
        if policy.method == "graft":
            raise KeyboardInterrupt
        return real(policy, task, episodes, seed)

    monkeypatch.setattr(prior_evaluation, "evaluate", stop_on_graft)
    with pytest.raises(KeyboardInterrupt):
        evaluate_prior(directory, ["rl-cp", "graft"], ["petri_dish_delid"], episodes=5)
    assert prior_frozen_success(directory, "rl-cp") == {"petri_dish_delid": 0.6}  # written before the stop
    monkeypatch.setattr(prior_evaluation, "evaluate", real)
    evaluate_prior(directory, ["rl-cp", "graft"], ["petri_dish_delid"], episodes=5)
    assert rollouts == [("rl-cp", "petri_dish_delid"), ("graft", "petri_dish_delid")]  # rl-cp not rolled out again
    evaluate_prior(directory, ["rl-cp"], ["petri_dish_delid"], episodes=6)  # other episodes: measured afresh
    assert len(rollouts) == 3 and prior_frozen_success(directory, "graft") == {}


def test_figures_of_other_weights_are_not_read_and_are_measured_again(prior):
    directory, rollouts, built = prior
    evaluate_prior(directory, ["rl-cp"], ["petri_dish_delid"], episodes=5)
    record = json.loads((directory / EVALUATION_FILE).read_text())
    record["prior"] = "0" * len(record["prior"])  # as if the weights had been replaced since
    (directory / EVALUATION_FILE).write_text(json.dumps(record))
    assert prior_frozen_success(directory, "rl-cp") == {}
    evaluate_prior(directory, ["rl-cp"], ["petri_dish_delid"], episodes=5)
    assert len(rollouts) == 2
    assert prior_frozen_success(directory, "rl-cp") == {"petri_dish_delid": 0.6}


def test_a_record_of_an_older_task_version_is_measured_again(prior):
    directory, rollouts, built = prior
    evaluate_prior(directory, ["rl-cp"], ["petri_dish_delid"], episodes=5)
    record = json.loads((directory / EVALUATION_FILE).read_text())
    record["methods"]["rl-cp"]["petri_dish_delid"]["task_version"] -= 1
    (directory / EVALUATION_FILE).write_text(json.dumps(record))
    evaluate_prior(directory, ["rl-cp"], ["petri_dish_delid"], episodes=5)
    assert len(rollouts) == 2


def test_bad_input_is_refused_before_any_rollout(prior):
    directory, rollouts, built = prior
    with pytest.raises(ValueError, match="unknown or no tasks"):
        evaluate_prior(directory, ["rl-cp"], ["no_such_task"], episodes=5)
    with pytest.raises(ValueError, match="unknown method"):
        evaluate_prior(directory, ["rl-cp", "sac"], ["petri_dish_delid"], episodes=5)
    assert rollouts == [] and built == []


def test_the_command_refuses_a_folder_that_is_not_a_prior(tmp_path):
    from console.cli import main

    with pytest.raises(SystemExit, match="checkpoint config not found"):
        main(["eval-prior", str(tmp_path), "--tasks", "petri_dish_delid"])
