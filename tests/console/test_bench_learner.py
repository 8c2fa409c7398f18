"""`graft bench learner --recipe`: the timed iterations are the named recipe's, its critic warm-up left out."""

from __future__ import annotations

import json

import pytest

from console.bench import learner_bench
from console.cli import main


@pytest.mark.slow  # about 20 s: six small learner configurations on the embedded prefix
def test_bench_learner_times_the_named_recipes_whole_iteration(tmp_path, capsys, monkeypatch):
    built = []
    inner = learner_bench.Learner

    def recording_learner(policy, buffers, cfg, **kwargs):
        built.append(cfg)
        return inner(policy, buffers, cfg, **kwargs)

    monkeypatch.setattr(learner_bench, "Learner", recording_learner)
    out = tmp_path / "learner.json"
    # One torch thread: the test checks the wiring, and two intra-op threads on a busy two-core machine
    # spin against each other (this command took over 600 s so, 25 s with one).
    args = "bench learner --recipe stable --steps 2 --batch-size 4 --online-windows 30 --threads 1".split()
    assert main([*args, "--demos", "1", "--demo-length", "10", "--out", str(out)]) == 0
    assert "recipe stable" in capsys.readouterr().out
    assert json.loads(out.read_text())["recipe"] == "stable"
    assert len(built) == 6
    for cfg in built:
        assert cfg.recipe == "stable" and cfg.model.critic.num_critics == 10
        assert cfg.learner.critic_warmup == 0  # every timed step updates the actor
        assert cfg.replay.batch_size == 4


def test_bench_learner_refuses_an_unknown_recipe(capsys):
    with pytest.raises(SystemExit):
        main(["bench", "learner", "--recipe", "nonesuch"])
    assert "nonesuch" in capsys.readouterr().err
