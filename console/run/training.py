"""Headless training: one run to its budget with a live progress bar, checkpoints and resume.

The learner checkpoint (`checkpoints/learner.pt`) is written atomically by the learner after every
episode and when it stops; the episode logs are the record of experience. On resume, replay is rebuilt
from the demonstrations and every finished episode log, and the learner continues from its checkpoint,
so no episode is lost or counted twice (an episode cut by a crash never reached a finished log and is
simply run again).
"""

from __future__ import annotations

import dataclasses
import json
import os
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import torch
from tqdm import tqdm

from console.run.factory import (
    LEARNER_CHECKPOINT,
    Run,
    RunSpec,
    build_run,
    check_prior,
    chunk_value,
    run_config_for,
    run_policy,
)
from graft_core.learner import critics_ready_at, saved_gate_open
from graft_core.model.policy import GraftPolicy
from graft_core.runtime.actor import ChunkActor
from graft_core.runtime.metrics import read_metrics

BUDGET_FILE = "budget.json"


@dataclass(frozen=True)
class Budget:
    """Env steps (27,000 = the paper's 45 minutes at 10 Hz) and/or wall-clock minutes of this run."""

    env_steps: int | None = None
    minutes: float | None = None

    def __post_init__(self) -> None:
        if self.env_steps is None and self.minutes is None:
            raise ValueError("give a budget: env steps, minutes, or both")


def newest_logged_version(run_dir: Path) -> int:
    """The highest policy version a finished episode of the run used (0: the prior, or no episode).

    Read from the metrics rows, which the run factory has reconciled with the episode logs.
    """
    path = Path(run_dir) / "metrics.jsonl"
    rows = read_metrics(path) if path.exists() else []
    return max((int(r["policy_version"]) for r in rows), default=0)


def trained_actor(run_dir: Path, policy: GraftPolicy, seed: int) -> Callable[[int], ChunkActor] | None:
    """How the run's actor acts, for a frozen evaluation of `policy` (the run's `trained_policy`): None, the
    plain ChunkActor, unless the run chooses its chunks by its critics (ActorConfig.candidates > 1); then a
    maker of actors holding the checkpoint's critics, ready as the learner had them at that checkpoint."""
    spec = RunSpec(**json.loads((Path(run_dir) / "run.json").read_text()))
    cfg = run_config_for(spec, policy.cfg)
    if cfg.actor.candidates == 1:
        return None
    state = torch.load(Path(run_dir) / LEARNER_CHECKPOINT, weights_only=False, map_location="cpu")
    value = chunk_value(cfg, policy)
    ready = critics_ready_at(saved_gate_open(state, cfg.learner), int(state["iteration"]), cfg.learner)
    value.load(state["critic"], ready=ready)
    return lambda execute_steps: ChunkActor(
        policy, execute_steps, seed=seed, value=value, candidates=cfg.actor.candidates
    )


def trained_policy(run_dir: Path) -> tuple[GraftPolicy, RunSpec, int]:
    """The run's policy as its learner checkpoint left it: (policy, spec, learner iteration)."""
    run_dir = Path(run_dir)
    spec = RunSpec(**json.loads((run_dir / "run.json").read_text()))
    check_prior(run_dir, spec.prior_dir)
    policy = run_policy(spec, device="cpu")  # evaluated and exported on the CPU, wherever the run learnt
    state = torch.load(run_dir / LEARNER_CHECKPOINT, weights_only=False, map_location="cpu")
    policy.load_trainable_state_dict(state["policy"])
    return policy, spec, int(state["iteration"])


def open_run(run_dir: Path, spec: RunSpec | None = None, budget: Budget | None = None) -> tuple[Run, Budget]:
    """A new run (spec and budget given) or the resumption of `run_dir` (spec read back from it, and the
    budget too unless a new one is given)."""
    run_dir = Path(run_dir)
    budget_path = run_dir / BUDGET_FILE
    if spec is None:
        if not (run_dir / "run.json").exists():
            raise FileNotFoundError(f"{run_dir} is not a run folder (no run.json)")
        spec = RunSpec(**json.loads((run_dir / "run.json").read_text()))
        if budget is None:
            if not budget_path.exists():
                raise FileNotFoundError(f"{budget_path} is missing: give the resumed run a budget")
            budget = Budget(**json.loads(budget_path.read_text()))
    if budget is None:
        raise ValueError("a new run needs a budget")
    run = build_run(spec, run_dir, budget.env_steps)
    tmp = budget_path.with_suffix(".tmp")
    tmp.write_text(json.dumps(dataclasses.asdict(budget)))
    os.replace(tmp, budget_path)
    return run, budget


def train(run: Run, budget: Budget, progress: bool = True) -> list[dict]:
    """Run episodes until the budget is spent; returns this invocation's episode rows."""
    runtime = run.runtime
    bar = tqdm(total=budget.env_steps, initial=runtime.env_steps, unit="step", disable=not progress, dynamic_ncols=True)
    bar.set_description(f"{run.spec.method} on {run.spec.task}")

    def on_episode(row: dict) -> None:
        bar.update(row["env_steps"] - bar.n)
        learner = row["learner"]
        bar.set_postfix(
            ep=row["episode"],
            success10=f"{row['rolling_success']:.2f}",
            interv10=f"{row['intervention_rate']:.2f}",
            length=f"{row['episode_length']:.0f}",
            updates=int(learner.get("iteration", 0)),
            version=row["policy_version"],
        )

    max_seconds = None if budget.minutes is None else budget.minutes * 60.0
    try:
        rows = runtime.run(max_env_steps=budget.env_steps, max_seconds=max_seconds, on_episode=on_episode)
    finally:
        bar.close()
    return rows
