"""`graft train` end to end on a sim task with a tiny prior: killed mid-run, resumed, nothing lost or doubled."""

from __future__ import annotations

import hashlib
import json
import os
import signal
import subprocess
import sys
import time

import pytest
import torch

from graft_core.checkpoint import PriorModel, prior_config, save_prior
from graft_core.episode_log import list_episode_logs, load_episodes
from graft_core.runtime.metrics import read_metrics
from tests.tiny_config import tiny_run_config

pytestmark = pytest.mark.slow
TASK = "petri_dish_delid"


@pytest.fixture(scope="module")
def tiny_prior_and_demos(tmp_path_factory):
    from console.run.demos import record_demos

    root = tmp_path_factory.mktemp("assets")
    cfg = prior_config(tiny_run_config("graft").model)
    save_prior(root / "prior", PriorModel(cfg))
    record_demos(TASK, 2, root / "demos", seed=0, image_size=cfg.prefix.image_size, patch_size=cfg.prefix.patch_size)
    return root / "prior", root / "demos"


def _train(args: list[str]) -> subprocess.Popen:
    env = {**os.environ, "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}
    return subprocess.Popen(
        [sys.executable, "-m", "console.cli", "train", *args],
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )


def _trained_run(prior, demos, run_dir, method: str, steps: int = 300) -> None:
    """A short `graft train` run without the simulated human, trained to its end: the paper's recipe (its actor
    updates from the first iteration), paced so the learner process is up and updating well before the end."""
    args = ["--task", TASK, "--method", method, "--budget-steps", str(steps), "--run-dir", str(run_dir)]
    args += ["--recipe", "paper", "--realtime-hz", "30"]
    proc = _train([*args, "--demos", str(demos), "--num-demos", "2", "--prior", str(prior), "--no-human"])
    output, _ = proc.communicate(timeout=600)
    assert proc.returncode == 0, output


def test_killed_run_resumes_without_losing_or_duplicating_episodes(tiny_prior_and_demos, tmp_path):
    prior, demos = tiny_prior_and_demos
    run_dir = tmp_path / "run"
    budget = 900  # room for the learner process to start and update before the kill
    proc = _train(
        [
            "--task",
            TASK,
            "--method",
            "graft",
            "--budget-steps",
            str(budget),
            "--run-dir",
            str(run_dir),
            "--demos",
            str(demos),
            "--num-demos",
            "2",
            "--prior",
            str(prior),
            "--realtime-hz",  # paced, so the learner process has started and updated well before the budget ends
            "40",
        ]
    )
    checkpoint = run_dir / "checkpoints" / "learner.pt"

    def learner_has_checkpointed() -> bool:  # the checkpoint is replaced atomically, so a read sees a whole one
        return checkpoint.exists() and torch.load(checkpoint, weights_only=False)["iteration"] > 0

    deadline = time.monotonic() + 240
    while not (run_dir / "episodes").exists() or len(list_episode_logs(run_dir / "episodes")) < 2:
        assert proc.poll() is None, proc.stdout.read()
        assert time.monotonic() < deadline, "no episode finished in time"
        time.sleep(0.2)
    while not learner_has_checkpointed():  # so the resume has learning to go on from
        assert proc.poll() is None, proc.stdout.read()
        assert time.monotonic() < deadline, "the learner wrote no checkpoint after an update in time"
        time.sleep(0.2)
    while not list((run_dir / "episodes").glob("*.partial")):  # kill mid-episode, with a log half written
        assert proc.poll() is None, proc.stdout.read()
        assert time.monotonic() < deadline, "no episode was under way"
        time.sleep(0.01)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    before = {p.name: hashlib.sha256(p.read_bytes()).hexdigest() for p in list_episode_logs(run_dir / "episodes")}
    iteration_at_kill = torch.load(checkpoint, weights_only=False)["iteration"]
    assert iteration_at_kill > 0

    resumed = _train(["--resume", str(run_dir)])
    output, _ = resumed.communicate(timeout=600)
    assert resumed.returncode == 0, output

    records, errors = load_episodes(run_dir / "episodes")
    assert not errors
    names = [p.name for p in list_episode_logs(run_dir / "episodes")]
    after = {p.name: hashlib.sha256(p.read_bytes()).hexdigest() for p in list_episode_logs(run_dir / "episodes")}
    assert {name: after.get(name) for name in before} == before, (
        "episodes finished before the kill were lost or rewritten"
    )
    assert not list((run_dir / "episodes").glob("*.partial")), "the episode cut off by the kill was left behind"
    assert names == [f"episode_{i:06d}.mcap" for i in range(len(names))]
    assert len({r.episode_id for r in records}) == len(records)
    rows = read_metrics(run_dir / "metrics.jsonl")
    assert [r["episode"] for r in rows] == list(range(len(records)))
    assert rows[-1]["env_steps"] == sum(r.length for r in records) >= budget
    assert json.loads((run_dir / "run.json").read_text())["task"] == TASK
    # The resumed learner went on from the checkpoint it found, not from the prior: its first episode ran on
    # the checkpoint's weights (a learner started over would have left the actor on the prior, version 0).
    first_resumed = rows[len(before)]
    assert first_resumed["policy_version"] >= iteration_at_kill > 0
    assert first_resumed["learner"]["iteration"] >= iteration_at_kill
    assert torch.load(checkpoint, weights_only=False)["iteration"] >= iteration_at_kill

    # A finished run resumed with a larger budget goes on to it, numbering on from its last episode.
    extended_budget = rows[-1]["env_steps"] + 100
    extended = _train(["--resume", str(run_dir), "--budget-steps", str(extended_budget)])
    output, _ = extended.communicate(timeout=600)
    assert extended.returncode == 0, output
    more = read_metrics(run_dir / "metrics.jsonl")
    assert [r["episode"] for r in more] == list(range(len(more))) and len(more) > len(rows)
    assert more[-1]["env_steps"] >= extended_budget
    assert json.loads((run_dir / "budget.json").read_text())["env_steps"] == extended_budget


def test_critic_probe_runs_on_a_recorded_run(tiny_prior_and_demos, tmp_path):
    from console.cli import main

    prior, demos = tiny_prior_and_demos
    run_dir = tmp_path / "run"
    _trained_run(prior, demos, run_dir, "rl-cp")
    out = tmp_path / "critic.json"
    probe = ["bench", "critic", str(run_dir), "--iterations", "3", "--every", "2", "--out", str(out)]
    rerank = ["--rerank", "1", "2", "--rerank-episodes", "1", "--learn", "0", "2"]
    assert main([*probe, "--set", "replay.takeover_ends_attempt=true", *rerank]) == 0
    figures = json.loads(out.read_text())
    assert [r["iteration"] for r in figures["rows"]] == [0, 2, 3]
    assert [(r["candidates"], r["episodes"]) for r in figures["rerank"]] == [(1, 1), (2, 1)]
    assert [(r["iterations"], r["episodes"]) for r in figures["learn"]] == [(0, 1), (2, 1)]
    assert "actor/bc" in figures["learn"][1] and 0 <= figures["learn"][1]["successes"] <= 1
    assert figures["overrides"]["replay"]["takeover_ends_attempt"] is True
    with pytest.raises(SystemExit, match="run.json not found"):
        main(["bench", "critic", str(tmp_path)])


def test_a_trained_run_exports_without_its_training_machinery_and_the_export_evaluates(tiny_prior_and_demos, tmp_path):
    from safetensors import safe_open

    from console.cli import main
    from console.run.training import trained_policy
    from graft_core.checkpoint import policy_from_prior
    from graft_core.deploy import load_policy

    prior, demos = tiny_prior_and_demos
    run_dir = tmp_path / "run"
    _trained_run(prior, demos, run_dir, "graft")
    learner_state = torch.load(run_dir / "checkpoints" / "learner.pt", weights_only=False)
    assert learner_state["critic"] and learner_state["iteration"] > 0, "the run has critics to leave behind"

    out = tmp_path / "export"
    assert main(["export", str(run_dir), "--out", str(out)]) == 0
    with safe_open(str(out / "model.safetensors"), "pt") as weights:
        names = list(weights.keys())
    assert names and not [n for n in names if "critic" in n or "mask" in n or "proposal" in n]
    config = json.loads((out / "config.json").read_text())
    assert config["kind"] == "policy" and "critic" not in config["model"]
    trained, _, iteration = trained_policy(run_dir)
    assert config["meta"]["learner_iteration"] == iteration
    deployed = load_policy(out)
    for name, value in trained.state_dict().items():
        assert torch.equal(deployed.state_dict()[name], value), name
    start = policy_from_prior(prior, "graft").state_dict()
    assert any(not torch.equal(start[n], v) for n, v in deployed.state_dict().items()), "the prior was exported"
    result = tmp_path / "eval.json"
    threads = torch.get_num_threads()
    try:
        assert main(["eval", str(out), "--task", TASK, "--episodes", "1", "--out", str(result), "--threads", "1"]) == 0
        assert torch.get_num_threads() == 1
        with pytest.raises(SystemExit, match="--threads must be at least 1, got 0"):
            main(["eval", str(out), "--task", TASK, "--episodes", "1", "--threads", "0"])
    finally:
        torch.set_num_threads(threads)
    evaluated = json.loads(result.read_text())
    assert evaluated["episodes"] == 1 and evaluated["wall_s"] > 0


def test_a_bench_cell_trains_evaluates_and_records_its_protocol(tiny_prior_and_demos, tmp_path):
    import sim
    from console.bench.success import SETTINGS_FILE, SuccessBenchConfig, run_cell

    prior, _ = tiny_prior_and_demos
    cfg = SuccessBenchConfig(out_dir=tmp_path, prior_dir=prior, budget_steps=200, eval_episodes=1)
    cell = run_cell(cfg, "centrifuge_tube_load", "rl-cp", 0, progress=False)
    assert cell["env_steps"] >= 200 and cell["eval_episodes"] == 1 and cell["episodes"] >= 1
    assert cell["budget"]["env_steps"] == 200 and cell["time_compression"] == 8.0 and cell["catch_up_s"] == 1.0
    assert json.loads((tmp_path / "runs/centrifuge_tube_load/rl-cp/s0/run.json").read_text())["catch_up_s"] == 1.0
    assert cell["task_version"] == sim.TASKS["centrifuge_tube_load"].version
    # The sitting's wall time covers training and evaluation; a fresh cell is not a resumed one.
    assert cell["sitting"]["wall_s"] >= cell["train_wall_s"] > 0 and cell["sitting"]["resumed"] is False
    # The learner's speed once learning began, against the same update timed alone after the cell.
    if cell["learner_updates_per_s_learning"] > 0:
        assert cell["standalone_updates_per_s"] > 0
        assert cell["ratio_to_standalone"] == cell["learner_updates_per_s_learning"] / cell["standalone_updates_per_s"]
    else:
        assert cell["standalone_updates_per_s"] == 0.0 and cell["ratio_to_standalone"] is None
    folder = tmp_path / "runs" / "centrifuge_tube_load" / "rl-cp" / "s0"
    assert json.loads((folder / SETTINGS_FILE).read_text())["task_version"] == cell["task_version"]
    assert len(list((tmp_path / "demos" / "centrifuge_tube_load").glob("*.mcap"))) == 10
    # Finished: asked again it is read back, not run again; under another budget it is refused.
    assert run_cell(cfg, "centrifuge_tube_load", "rl-cp", 0, progress=False) == cell
    longer = SuccessBenchConfig(out_dir=tmp_path, prior_dir=prior, budget_steps=400, eval_episodes=1)
    with pytest.raises(RuntimeError, match="another protocol"):
        run_cell(longer, "centrifuge_tube_load", "rl-cp", 0, progress=False)


def test_a_learner_killed_mid_run_is_restarted_with_nothing_lost_or_doubled(tiny_prior_and_demos, tmp_path):
    import threading

    from console.run.factory import RunSpec, build_run, replay_from_logs

    prior, demos = tiny_prior_and_demos
    overrides = {"replay": {"batch_size": 8, "min_online_windows": 10}, "learner": {"publish_period": 2}}
    spec = RunSpec(task=TASK, demos_dir=str(demos), num_demos=2, prior_dir=str(prior), overrides=overrides)
    run = build_run(spec, tmp_path / "run", budget_steps=2_000)
    run.env.max_steps = 40
    link = run.runtime.learner
    killed: dict = {}

    def kill_once_learning() -> None:
        while link.iteration < 3 and time.monotonic() < deadline:
            time.sleep(0.05)
        killed["pid"], killed["iteration"], killed["at"] = link.pid, link.iteration, time.monotonic()
        os.kill(link.pid, signal.SIGKILL)
        while link.restarts == 0 and time.monotonic() < deadline:
            time.sleep(0.01)
        killed["noticed_s"] = time.monotonic() - killed["at"]

    deadline = time.monotonic() + 300
    killer = threading.Thread(target=kill_once_learning)
    killer.start()

    def stop_once_the_new_weights_ran(row: dict) -> None:
        if "noticed_s" in killed and row["policy_version"] > killed["iteration"] or time.monotonic() > deadline:
            run.runtime.stop()

    rows = run.runtime.run(max_env_steps=20_000, on_episode=stop_once_the_new_weights_ran)
    killer.join()
    assert link.restarts == 1 and killed["noticed_s"] < 1.0 and link.pid != killed["pid"]
    assert link.error is None and link.stats()["state"] == "stopped"

    records, errors = load_episodes(tmp_path / "run" / "episodes")
    assert not errors and len(records) == len(rows) == rows[-1]["episode"] + 1
    # The learner went on learning after the restart, and the actor used its new weights: versions rise.
    versions = [r["policy_version"] for r in rows]
    assert versions == sorted(versions) and versions[-1] > killed["iteration"]
    final = torch.load(tmp_path / "run" / "checkpoints" / "learner.pt", weights_only=False)
    assert final["episodes"] == len(records) and final["iteration"] > killed["iteration"]
    # Replay in the restarted learner holds every finished episode exactly once.
    rebuilt = replay_from_logs(spec, tmp_path / "run", run.config, records)
    stats = link.stats()
    assert stats["episodes"] == len(records), (stats, link.last_error)
    assert stats["replay/online"] == rebuilt.num_online, (stats, link.last_error)
    assert stats["replay/frames"] == len(rebuilt.frames)
