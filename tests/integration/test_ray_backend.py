"""Two env workers on a loopback Ray node feed one learner; one is killed mid-episode and nothing finished is lost."""

from __future__ import annotations

import pytest

from graft_core.episode_log import list_episode_logs, load_episodes
from graft_core.runtime.metrics import read_metrics
from tests.integration.test_train_resume import TASK, tiny_prior_and_demos  # noqa: F401 (a fixture)

pytestmark = pytest.mark.slow
ray = pytest.importorskip("ray")


def test_two_workers_feed_one_learner_and_a_worker_killed_mid_episode_loses_no_finished_episode(
    tiny_prior_and_demos,  # noqa: F811
    tmp_path,
):
    from console.run.factory import RunSpec
    from console.run.ray_backend import train_on_ray, worker_dir

    prior, demos = tiny_prior_and_demos
    overrides = {"replay": {"batch_size": 8, "min_online_windows": 10}, "learner": {"publish_period": 2}}
    spec = RunSpec(task=TASK, demos_dir=str(demos), num_demos=2, prior_dir=str(prior), overrides=overrides)
    run_dir = tmp_path / "run"
    killed: dict = {}

    def kill_worker_1_once_learning(learner: dict, outcomes: dict, actors) -> None:
        partial = list((worker_dir(run_dir, 1) / "episodes").glob("*.partial"))
        if not killed and learner.get("iteration", 0) >= 2 and partial:  # worker 1 is mid-episode
            killed["logs"] = len(list_episode_logs(worker_dir(run_dir, 1) / "episodes"))
            ray.kill(actors[1])

    figures = train_on_ray(spec, run_dir, 1_600, workers=2, on_progress=kill_worker_1_once_learning)
    assert killed, "worker 1 was never caught mid-episode"
    outcomes = {w["worker"]: w for w in figures["workers"]}
    assert "died" in outcomes[1] and "died" not in outcomes[0] and outcomes[0]["env_steps"] >= 800

    # Every finished episode of both workers reached the learner, once; the one cut by the kill did not finish.
    finished = 0
    for w in (0, 1):
        records, errors = load_episodes(worker_dir(run_dir, w) / "episodes")
        assert not errors
        finished += len(records)
    assert len(list_episode_logs(worker_dir(run_dir, 1) / "episodes")) == killed["logs"]
    learner = figures["learner"]
    assert learner["episodes"] == finished and learner["error"] is None
    # The learner went on after the kill, and worker 0 acted with its published weights.
    assert learner["iteration"] > 2
    rows = read_metrics(worker_dir(run_dir, 0) / "metrics.jsonl")
    assert max(r["policy_version"] for r in rows) > 0
    assert (run_dir / "checkpoints" / "learner.pt").exists()
