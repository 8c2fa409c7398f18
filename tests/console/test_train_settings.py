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
    ],
)
def test_bad_settings_are_refused_with_the_reason(item, message):
    with pytest.raises(SystemExit, match=message):
        parse_overrides([item])
