"""`graft train --set SECTION.KEY=VALUE`: run settings from the command line, checked before a run starts."""

from __future__ import annotations

import pytest

from console.commands.train import parse_overrides
from console.run.factory import RunSpec, run_config_for


def test_settings_parse_into_run_overrides_with_their_types():
    overrides = parse_overrides(["learner.lambda_q=1", "learner.q_warmup=300", "replay.takeover_ends_attempt=true"])
    assert overrides == {"learner": {"lambda_q": 1.0, "q_warmup": 300}, "replay": {"takeover_ends_attempt": True}}
    assert type(overrides["learner"]["lambda_q"]) is float
    cfg = run_config_for(RunSpec(method="rl-cp", overrides=overrides))
    assert cfg.learner.q_warmup == 300 and cfg.replay.takeover_ends_attempt and cfg.method == "rl-cp"


def test_a_nested_setting_reaches_its_field_at_any_depth():
    overrides = parse_overrides(["model.critic.hidden=512", "model.critic.polyak_tau=1", "seed=3"])
    assert overrides == {"model": {"critic": {"hidden": 512, "polyak_tau": 1.0}}, "seed": 3}
    cfg = run_config_for(RunSpec(overrides=overrides))
    assert cfg.model.critic.hidden == 512 and cfg.model.critic.polyak_tau == 1.0 and cfg.seed == 3
    assert cfg.model.expert == run_config_for(RunSpec()).model.expert  # nothing else moved


@pytest.mark.parametrize(
    ("item", "message"),
    [
        ("lambda_q=1", "unknown setting 'lambda_q'"),
        ("learner.lambda_q", "NAME=VALUE"),
        ("learner..lambda_q=1", "SECTION.NAME"),
        ("model.expert.nope=1", "unknown setting 'model.expert.nope'"),
        ("model.expert.width=64", "the prior's architecture"),
        ("model.critic=1", "model.critic is a section"),
        ("learner.nope=1", "unknown setting"),
        ("nosection.x=1", "unknown setting"),
        ("learner.lambda_q=abc", "wants a float"),
        ("learner.q_warmup=1.5", "wants a int"),
        ("learner.q_warmup=true", "wants a int"),
        ("grounding.objective=bogus", "is one of"),
        ("learner.bc_source=online", "is one of"),
        ("replay.demo_windows=policy", "is one of"),
        ("learner.num_threads=2", "unknown setting"),
    ],
)
def test_bad_settings_are_refused_with_the_reason(item, message):
    with pytest.raises(SystemExit, match=message):
        parse_overrides([item])


def test_resume_keeps_the_runs_own_settings_and_the_rate_must_be_positive(tmp_path):
    from console.cli import main

    with pytest.raises(SystemExit, match="keeps its own settings"):
        main(["train", "--resume", str(tmp_path), "--set", "learner.lambda_q=0.1"])
    with pytest.raises(SystemExit, match="drop --task, --seed, --prior$"):
        main(["train", "--resume", str(tmp_path), "--task", "liquid_transfer", "--seed", "3", "--prior", "p"])
    with pytest.raises(FileNotFoundError, match="not a run folder"):  # a budget alone is allowed through
        main(["train", "--resume", str(tmp_path), "--budget-steps", "100"])
    with pytest.raises(SystemExit, match="above 0"):
        main(["train", "--budget-steps", "10", "--realtime-hz", "0"])


def test_a_shared_demonstrations_folder_gives_each_run_its_own_tasks_demonstrations(tmp_path):
    import numpy as np

    from console.run.factory import task_demonstrations
    from graft_core.episode_log import episode_log_path, write_episode
    from graft_core.synthetic import synthetic_episode
    from tests.tiny_config import tiny_run_config

    prefix, rng = tiny_run_config("graft").model.prefix, np.random.default_rng(0)
    logs = [("pd-0", "petri_dish_delid", True), ("ct-0", "centrifuge_tube_load", True)]
    logs += [("pd-online", "petri_dish_delid", False), ("pd-1", "petri_dish_delid", True)]
    for i, (name, task, demo) in enumerate(logs):
        record = synthetic_episode(name, 4, prefix, rng, demonstration=demo)
        write_episode(episode_log_path(tmp_path, i), record, {"task": task})
    assert [r.episode_id for r in task_demonstrations(tmp_path, "petri_dish_delid")] == ["pd-0", "pd-1"]
    assert [r.episode_id for r in task_demonstrations(tmp_path, "centrifuge_tube_load")] == ["ct-0"]
    assert task_demonstrations(tmp_path / "missing", "petri_dish_delid") == []
    (tmp_path / "episode_000009.mcap").write_bytes(b"not a log")
    with pytest.raises(RuntimeError, match="episode_000009.mcap"):
        task_demonstrations(tmp_path, "petri_dish_delid")


def test_console_run_settings_merge_json_and_set_and_are_checked_at_launch():
    from console.commands.console_cmd import run_settings

    merged = run_settings('{"replay": {"batch_size": 32}, "learner": {"lambda_q": 1}}', ["learner.lambda_q=0"])
    assert merged == {"replay": {"batch_size": 32}, "learner": {"lambda_q": 0.0}}  # --set wins, ints widened
    assert type(merged["learner"]["lambda_q"]) is float
    for overrides, items, message in (
        ("{", [], "--overrides is not JSON"),
        ('{"learner": {"nope": 1}}', [], "graft console: unknown setting"),
        ('{"learner": 3}', [], "learner is a section of settings"),
        ("{}", ["replay.recorded_demo_share=lots"], "graft console: setting replay.recorded_demo_share wants a float"),
    ):
        with pytest.raises(SystemExit, match=message):
            run_settings(overrides, items)


def test_a_run_records_its_recipe_and_keeps_the_recipes_critics_on_the_priors_model():
    from graft_core.config import method_config
    from graft_core.recipes import RECIPES

    prior_model = method_config("graft").model  # a prior's model carries the paper's twin critics
    cfg = run_config_for(RunSpec(recipe="stable"), prior_model)
    stable = RECIPES["stable"]
    assert cfg.recipe == "stable" and cfg.model.critic.num_critics == stable["critic"]["num_critics"]
    assert cfg.learner.critic_warmup == stable["learner"]["critic_warmup"] > 0
    assert cfg.model.expert == prior_model.expert
    paper = run_config_for(RunSpec())  # a run folder from before recipes resumes as the paper's
    assert paper.recipe == "paper" and paper.model.critic.num_critics == 2 and paper.learner.critic_warmup == 0
    with pytest.raises(ValueError, match="unknown recipe 'gentle'"):
        run_config_for(RunSpec(recipe="gentle"))
    assert parse_overrides(["model.critic.num_critics=4"]) == {"model": {"critic": {"num_critics": 4}}}
    tweaked = run_config_for(RunSpec(recipe="stable", overrides={"model": {"critic": {"num_critics": 4}}}), prior_model)
    assert tweaked.model.critic.num_critics == 4 and tweaked.model.critic.target_subset == 2


@pytest.mark.parametrize("command", ["train", "console"])
def test_several_workers_need_the_ray_backend_on_train_and_console(command):
    import argparse

    from console.commands.run_scale import add_scale_arguments, check_scale

    parser = argparse.ArgumentParser()
    add_scale_arguments(parser)
    with pytest.raises(SystemExit, match=f"graft {command}: --workers 2 needs --backend ray"):
        check_scale(parser.parse_args(["--workers", "2"]), f"graft {command}")
    with pytest.raises(SystemExit, match="--address joins a Ray cluster"):
        check_scale(parser.parse_args(["--address", "10.0.0.1:6379"]), f"graft {command}")
    with pytest.raises(SystemExit, match="at least 1 worker"):
        check_scale(parser.parse_args(["--backend", "ray", "--workers", "0"]), f"graft {command}")
    pytest.importorskip("ray")
    check_scale(parser.parse_args(["--backend", "ray", "--workers", "3"]), f"graft {command}")


def test_the_console_keeps_the_learners_share_by_default_and_refuses_what_it_cannot_keep():
    from console.commands.console_cmd import CONSOLE_UPDATES_PER_ENV_STEP, console_pacing

    assert console_pacing(None, "local") == CONSOLE_UPDATES_PER_ENV_STEP == 0.25
    assert console_pacing(0.5, "local") == 0.5
    assert console_pacing(0.0, "local") is None  # 0: the learner runs free, the sim never waits
    assert console_pacing(None, "ray") is None and console_pacing(0.0, "ray") is None
    with pytest.raises(SystemExit, match="with --backend ray use 0"):
        console_pacing(0.25, "ray")
    for bad in (-0.1, float("nan")):
        with pytest.raises(SystemExit, match="must be 0 or more"):
            console_pacing(bad, "local")
