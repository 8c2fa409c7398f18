"""The prior's frozen success per method and task, measured once and kept beside its weights (evaluation.json).

Every method starts from the same prior but not from the same policy: rl-fm acts with the flow head, rl-cp
with the consistency head, graft-union and graft with the consistency head and the anchors' tokens. A table
or a live curve that reads an adapted method against its start needs that method's own figure. Methods the
prior builds into the same policy (graft and graft-union: their grounding objectives differ only once
adaptation starts) are rolled out once and share the figure. Each (method, task) is written as soon as it is
measured, so an interrupted evaluation resumes; a record of other weights, another config, other episodes or
an older task version is measured again.
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable, Sequence
from pathlib import Path

import sim
from console.run.evaluation import EVAL_SEED, EvalResult, evaluate
from graft_core.checkpoint import (
    EVALUATION_FILE,
    EVALUATION_FORMAT,
    EVALUATION_VERSION,
    method_model_config,
    model_config_from_dict,
    policy_from_prior,
    prior_identity,
    read_config,
    read_prior_evaluation,
)


def _fresh_record(prior_dir: Path, episodes: int, seed: int) -> dict:
    return {
        "format": EVALUATION_FORMAT,
        "version": EVALUATION_VERSION,
        "distribution": f"+-{1000 * sim.TaskConfig().randomize_range:g} mm object layouts, seeds from {seed:,}",
        "episodes": episodes,
        "first_seed": seed,
        **prior_identity(prior_dir),
        "methods": {},
    }


def _current(record: dict | None, episodes: int, seed: int) -> bool:
    return record is not None and record.get("episodes") == episodes and record.get("first_seed") == seed


def _figures(result: EvalResult, task: str, command: str, wall_s: float) -> dict:
    return {
        "success_rate": result.success_rate,
        "successes": result.successes,
        "episodes": result.episodes,
        "failure_modes": dict(result.failure_modes),
        "task_version": sim.TASKS[task].version,
        "made_by": command,
        "wall_s": round(wall_s, 1),
    }


def _write(prior_dir: Path, record: dict) -> None:
    path = prior_dir / EVALUATION_FILE
    partial = path.with_suffix(".json.partial")
    partial.write_text(json.dumps(record, indent=2) + "\n")
    partial.replace(path)  # a stop mid-write leaves the last whole record


def _current_figures(figures: dict | None, task: str) -> bool:
    return figures is not None and figures.get("task_version") == sim.TASKS[task].version


def _shared_figures(measured: dict, method: str, task: str, policy_cfg: dict) -> dict | None:
    """The task's figures of another method the prior builds into the same policy, measured (not shared) under
    the task's current version; None when there is none."""
    for other, figures_by_task in measured.items():
        figures = figures_by_task.get(task)
        if (
            other != method
            and policy_cfg.get(other) == policy_cfg[method]
            and _current_figures(figures, task)
            and "same_policy_as" not in figures
        ):
            return {**figures, "same_policy_as": other}
    return None


def evaluate_prior(
    prior_dir: str | Path,
    methods: Sequence[str],
    tasks: Sequence[str],
    episodes: int = 50,
    seed: int = EVAL_SEED,
    command: str = "",
    progress: Callable[[str, str, dict], None] | None = None,
) -> dict:
    """Measure every (method, task) not yet in the prior's current evaluation.json and write it there after each
    one; `progress(method, task, figures)` after each, measured or kept. Returns the record."""
    prior_dir = Path(prior_dir)
    unknown = [t for t in tasks if t not in sim.TASKS]
    if unknown or not tasks or not methods or episodes < 1:
        raise ValueError(f"unknown or no tasks {unknown or list(tasks)}, no methods, or fewer than 1 episode")
    record = read_prior_evaluation(prior_dir)
    if not _current(record, episodes, seed):
        record = _fresh_record(prior_dir, episodes, seed)
    prior_cfg = model_config_from_dict(read_config(prior_dir)["model"])
    policy_cfg = {m: method_model_config(prior_cfg, m) for m in methods}  # raises for an unknown method
    measured = record["methods"]
    for method in methods:
        policy = None  # built once per method, only if some task needs a rollout
        for task in tasks:
            figures = measured.get(method, {}).get(task)
            if not _current_figures(figures, task):
                figures = _shared_figures(measured, method, task, policy_cfg)
                if figures is None:
                    if policy is None:
                        policy = policy_from_prior(prior_dir, method).eval()
                    start = time.perf_counter()
                    result = evaluate(policy, task, episodes, seed)
                    figures = _figures(result, task, command, time.perf_counter() - start)
                measured.setdefault(method, {})[task] = figures
                _write(prior_dir, record)
            if progress is not None:
                progress(method, task, figures)
    return record
