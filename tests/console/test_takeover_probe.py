"""`graft bench takeovers`: when the simulated human would step in, read from a policy's own episodes."""

from __future__ import annotations

import pytest

from console.bench.takeover_probe import TakeoverWatch, longest_run, takeover_step, watch_expert_takeovers
from console.cli import main


def test_a_takeover_comes_at_the_end_of_the_first_long_enough_troubled_run():
    trace = [None, "in_trouble", None, "in_trouble", "in_trouble", "late", "late"]
    assert takeover_step(trace, 1) == (1, "in_trouble")
    assert takeover_step(trace, 2) == (4, "in_trouble")
    assert takeover_step(trace, 3) == (5, "in_trouble"), "the run is named by its first step's reason"
    assert takeover_step(trace, 5) is None
    assert longest_run(trace) == 4 and longest_run([None, None]) == 0


def test_summary_counts_successes_that_would_be_taken_over():
    watch = TakeoverWatch(
        "t",
        succeeded=[True, True, False],
        traces=[[None, "in_trouble", "in_trouble", None], [None] * 4, ["terminal"] * 3],
    )
    one, three = watch.summary(1), watch.summary(3)
    assert (one["taken_over"], one["successes_taken_over"], one["reasons_in_successes"]) == (2, 1, {"in_trouble": 1})
    assert (three["taken_over"], three["successes_taken_over"]) == (1, 0)
    assert one["longest_trouble_in_successes"] == [2, 0]


@pytest.mark.slow  # simulation rollouts: 1-3 s of the fast tier's minute
def test_the_scripted_expert_is_never_taken_over_on_the_centrifuge():
    watched = watch_expert_takeovers("centrifuge_tube_load", episodes=2, noise=0.1)
    assert watched.succeeded == [True, True]
    assert len(watched.traces) == 2 and all(len(t) > 10 for t in watched.traces), "one entry per step"
    assert watched.summary(1)["taken_over"] == 0


def test_the_command_wants_a_policy_or_the_expert():
    with pytest.raises(SystemExit, match="give a POLICY or --expert-noise"):
        main(["bench", "takeovers", "--task", "centrifuge_tube_load"])
    with pytest.raises(SystemExit, match="unknown task"):
        main(["bench", "takeovers", "--expert-noise", "0.1", "--task", "mop_floor"])
