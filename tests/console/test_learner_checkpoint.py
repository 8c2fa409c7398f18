"""The learner checkpoint of a run: a resumed learner never reuses a logged policy version for other weights."""

from __future__ import annotations

import json
from types import SimpleNamespace

import torch

from console.run.factory import LEARNER_CHECKPOINT
from console.run.training import newest_logged_version
from graft_core.learner import Learner
from graft_core.model.policy import GraftPolicy
from graft_core.replay.buffer import ReplayBuffers
from graft_core.runtime.learner_link import restore_learner
from tests.tiny_config import tiny_run_config


def _run(run_dir, logged_versions: list[int]) -> SimpleNamespace:
    cfg = tiny_run_config("rl-cp")
    torch.manual_seed(0)
    learner = Learner(GraftPolicy(cfg.model), ReplayBuffers.from_run_config(cfg), cfg)
    run_dir.mkdir(exist_ok=True)
    rows = [{"kind": "episode", "episode": i, "policy_version": v} for i, v in enumerate(logged_versions)]
    (run_dir / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
    return SimpleNamespace(run_dir=run_dir, runtime=SimpleNamespace(learner=learner))


def _checkpoint(run, iteration: int) -> None:
    run.runtime.learner.iteration = iteration
    path = run.run_dir / LEARNER_CHECKPOINT
    path.parent.mkdir(parents=True, exist_ok=True)
    torch.save(run.runtime.learner.state_dict(), path)


def load_learner(run) -> bool:
    """What a run's learner does as it starts (in its process or thread): restore, then publish above the logs."""
    return restore_learner(run.runtime.learner, run.run_dir / LEARNER_CHECKPOINT, newest_logged_version(run.run_dir))


def test_a_checkpoint_older_than_the_logs_publishes_above_them(tmp_path):
    writer = _run(tmp_path / "run", [0, 0, 20, 40])  # episodes ran on version 40; the checkpoint is at 20
    _checkpoint(writer, 20)
    resumed = _run(tmp_path / "run", [0, 0, 20, 40])
    assert load_learner(resumed)
    learner = resumed.runtime.learner
    assert learner.iteration == 20, "the learner goes on from its checkpoint"
    assert learner.publisher.latest().version == 41


def test_a_checkpoint_as_new_as_the_logs_keeps_its_versions(tmp_path):
    writer = _run(tmp_path / "run", [0, 20])
    _checkpoint(writer, 23)
    resumed = _run(tmp_path / "run", [0, 20])
    assert load_learner(resumed)
    assert resumed.runtime.learner.publisher.latest().version == 23


def test_without_a_checkpoint_the_prior_stays_version_0_and_later_versions_skip_the_logged(tmp_path):
    run = _run(tmp_path / "run", [0, 20])  # the crash came before the first checkpoint was written
    assert not load_learner(run)
    learner = run.runtime.learner
    assert learner.publisher.latest() is None, "nothing to publish: the actor starts from the prior"
    assert learner.iteration == 0 and learner.version == 21
