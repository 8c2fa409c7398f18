"""`graft train --set SECTION.KEY=VALUE`: run settings from the command line, checked before a run starts."""

from __future__ import annotations

import pytest

from console.commands.train import parse_overrides
from console.run_factory import RunSpec, run_config_for


def test_settings_parse_into_run_overrides_with_their_types():
    overrides = parse_overrides(["learner.lambda_q=1", "learner.q_warmup=300", "replay.takeover_ends_attempt=true"])
    assert overrides == {"learner": {"lambda_q": 1.0, "q_warmup": 300}, "replay": {"takeover_ends_attempt": True}}
    assert type(overrides["learner"]["lambda_q"]) is float
    cfg = run_config_for(RunSpec(method="rl-cp", overrides=overrides))
    assert cfg.learner.q_warmup == 300 and cfg.replay.takeover_ends_attempt and cfg.method == "rl-cp"


@pytest.mark.parametrize(
    ("item", "message"),
    [
        ("lambda_q=1", "SECTION.KEY=VALUE"),
        ("learner.lambda_q", "SECTION.KEY=VALUE"),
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
    with pytest.raises(SystemExit, match="above 0"):
        main(["train", "--budget-steps", "10", "--realtime-hz", "0"])
