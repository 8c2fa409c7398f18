"""The `graft` command line: every command and benchmark has --help, and bad input is a clear error."""

from __future__ import annotations

import pytest

from console.cli import build_parser, main


@pytest.mark.parametrize(
    "argv", [["--help"], ["bench", "--help"], ["bench", "learner", "--help"], ["bench", "actor", "--help"]]
)
def test_help_exits_cleanly(argv, capsys):
    with pytest.raises(SystemExit) as exit_info:
        main(argv)
    assert exit_info.value.code == 0
    assert "usage: graft" in capsys.readouterr().out


def test_unknown_command_is_an_error(capsys):
    with pytest.raises(SystemExit) as exit_info:
        build_parser().parse_args(["teleport"])
    assert exit_info.value.code == 2
    assert "invalid choice" in capsys.readouterr().err


def test_bench_learner_defaults_match_the_paper_setup():
    args = build_parser().parse_args(["bench", "learner"])
    assert args.batch_size == 64 and args.threads == 2
    assert callable(args.handler)


def test_pretrain_defaults_are_the_shipped_priors_recipe():
    args = build_parser().parse_args(["pretrain", "--out", "run"])
    assert (args.keypoints, args.lookahead_weight, args.shift_pixels, args.lr) == (8, 1.0, 0, 1e-3)
    assert (args.steps, args.batch_size, args.labels, args.randomize_range) == (4500, 32, "expert", 0.02)


def test_pretrain_refuses_the_lookahead_objective_without_keypoints(tmp_path):
    with pytest.raises(SystemExit, match="--lookahead-weight 1.0 needs --keypoints"):
        main(["pretrain", "--out", str(tmp_path / "run"), "--keypoints", "0", "--lookahead-weight", "1"])
    assert not (tmp_path / "run").exists()  # refused before any demonstration is recorded


def test_train_refuses_a_bad_or_unheld_catch_up_and_a_resume_keeps_its_own_pacing(tmp_path):
    with pytest.raises(SystemExit, match="--catch-up-s must be 0 or more, got -1.0"):
        main(["train", "--budget-steps", "10", "--realtime-hz", "80", "--catch-up-s", "-1", "--run-dir", str(tmp_path)])
    with pytest.raises(SystemExit, match="give --realtime-hz with it"):
        main(["train", "--budget-steps", "10", "--catch-up-s", "1", "--run-dir", str(tmp_path)])
    with pytest.raises(SystemExit, match="drop --realtime-hz, --catch-up-s"):
        main(["train", "--resume", str(tmp_path), "--realtime-hz", "80", "--catch-up-s", "1"])
    assert not any(tmp_path.iterdir()), "refused before the run folder was written"


def test_bench_success_paces_by_catching_up_one_second_by_default():
    args = build_parser().parse_args(["bench", "success"])
    assert (args.time_compression, args.catch_up_s) == (8.0, 1.0)
