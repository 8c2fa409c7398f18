"""`graft demos` end to end: scripted-expert demonstrations of a sim task recorded to MCAP and read back."""

from __future__ import annotations

import numpy as np
import pytest

import sim
from console.cli import main
from console.run.demos import record_demos
from graft_core.episode_log import load_episodes, read_episode_summary

pytestmark = pytest.mark.slow

TASK = "centrifuge_tube_load" if "centrifuge_tube_load" in sim.TASKS else sorted(sim.TASKS)[0]


def test_demos_command_records_successful_demonstrations_with_proposals(tmp_path, capsys):
    out = tmp_path / "demos"
    code = main(["demos", "--task", TASK, "--n", "2", "--out", str(out), "--image-size", "32", "--patch-size", "8"])
    assert code == 0
    assert "2 demonstrations" in capsys.readouterr().out

    records, errors = load_episodes(out)
    assert errors == [] and len(records) == 2
    assert len({r.episode_id for r in records}) == 2
    for record in records:
        assert record.is_demonstration and record.success and record.terminated and not record.truncated
        assert record.rewards[-1] == 1.0 and record.rewards[:-1].sum() == 0.0
        assert record.observations[0]["images"]["side"].shape == (32, 32, 3)
        assert sorted(record.proposals) == list(range(record.length + 1))  # every frame, s_T included
        masks = record.proposals[0]
        assert masks.masks.shape == (2, 4, 16) and masks.valid.shape == (2, 4)
        assert masks.any_valid and masks.masks[masks.valid].sum() > 0
        assert record.info["task"] == TASK and record.info["proposals"] == "noisy"


def test_recording_resumes_after_the_last_seed(tmp_path):
    first = record_demos(TASK, 1, tmp_path, seed=5, proposals="none", image_size=32, patch_size=8)
    again = record_demos(TASK, 2, tmp_path, seed=5, proposals="none", image_size=32, patch_size=8)
    assert first.recorded == 1 and again.recorded == 1 and len(again.paths) == 2
    seeds = [read_episode_summary(p).meta["seed"] for p in again.paths]
    assert seeds[0] == first.seeds[0] and seeds[1] > seeds[0]
    records, _ = load_episodes(tmp_path)
    assert all(r.proposals == {} for r in records)
    assert not np.array_equal(records[0].actions[:5], records[1].actions[:5])  # different layouts and noise
    env = sim.make(TASK, image_size=32, patch_size=8)
    for record, seed in zip(records, seeds, strict=True):  # the layout each seed gave, for the layout objective
        env.reset(seed=seed)
        assert record.info["layout"] == {g: pytest.approx(list(o)) for g, o in env.object_offsets.items()}
    for record in records:  # the expert's clean action beside every noisy executed one (DART labels)
        assert record.expert_actions is not None and record.expert_actions.shape == record.actions.shape
        assert not np.array_equal(record.expert_actions, record.actions)


def test_pretrain_command_records_trains_resumes_and_exports(tmp_path, capsys):
    from graft_core.checkpoint import WEIGHTS_FILE, policy_from_prior, read_config

    argv = ["pretrain", "--out", str(tmp_path / "run"), "--tasks", TASK, "--demos-per-task", "1", "--steps", "2"]
    argv += ["--checkpoint-every", "1", "--export", str(tmp_path / "exported"), "--export-dtype", "bfloat16"]
    assert main(argv) == 0
    assert main(argv) == 0  # a finished run resumes at its last step and only re-exports
    out = capsys.readouterr().out
    assert "exported:" in out

    config = read_config(tmp_path / "exported")
    assert config["kind"] == "prior" and config["weights_dtype"] == "bfloat16"
    assert (
        config["meta"]["steps"] == 2
        and config["meta"]["final_loss"] > 0
        and "--randomize-range 0.02 " in config["meta"]["command"]
        and "--labels expert " in config["meta"]["command"]
    )
    # the command's defaults are the shipped prior's recipe: keypoints, the lookahead objective, no shift, lr 1e-3
    settings = config["meta"]["pretrain"]
    assert "--keypoints 8 " in config["meta"]["command"] and settings["lambda_lookahead"] == 1.0
    assert settings["shift_pixels"] == 0 and settings["lr"] == 1e-3
    assert config["meta"]["data"]["episodes_per_task"] == {TASK: 1}
    assert (tmp_path / "exported" / WEIGHTS_FILE).stat().st_size < 25e6
    policy = policy_from_prior(tmp_path / "exported", "graft")
    assert policy.anchors is not None and policy.cfg.prefix.image_size == 128 and policy.cfg.expert.keypoints == 8

    # closed-loop selection over the run's two kept checkpoints, exported as a prior
    selected = tmp_path / "selected"
    argv = ["select-prior", str(tmp_path / "run"), "--tasks", TASK, "--episodes", "1", "--export", str(selected)]
    assert main(argv) == 0
    meta = read_config(selected)["meta"]
    assert meta["command"].startswith("graft pretrain") and meta["steps"] in (1, 2)
    assert meta["selection"]["command"].startswith(f"graft select-prior {tmp_path / 'run'} ")
    assert [s["step"] for s in meta["selection"]["scores"]] == [1, 2]
    assert meta["selection"]["selected"] == f"step_{meta['steps']:07d}"
    assert policy_from_prior(selected, "rl-cp").cfg.prefix.image_size == 128
