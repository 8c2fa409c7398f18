"""Pick the pretraining checkpoint that acts best in closed loop, on seeds kept apart from evaluation.

Behaviour cloning's loss keeps falling after closed-loop success has peaked (the clone fits the
demonstrations ever more closely and drifts further once off them), so the last checkpoint is not
necessarily the best prior. Every kept checkpoint of a pretraining run is rolled out on the same
selection seeds (from SELECTION_SEED, clear of the evaluation seeds from 1_000_000 and the
demonstration seeds from 100_000), and the one with the most successes over all tasks wins (ties:
the later step). Scores are cached in `<run>/selection.json`, so an interrupted selection resumes.
"""

from __future__ import annotations

import json
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path

from console.run.evaluation import evaluate
from graft_core.checkpoint import load_prior, policy_from_prior, read_config, save_prior
from graft_core.pretrain import checkpoint_dirs

SELECTION_SEED = 2_000_000
SELECTION_FILE = "selection.json"


@dataclass
class CheckpointScore:
    checkpoint: str  # folder name under <run>/checkpoints
    step: int
    successes: dict[str, int] = field(default_factory=dict)  # task -> successes over `episodes`

    @property
    def total(self) -> int:
        return sum(self.successes.values())


@dataclass
class Selection:
    method: str
    episodes: int  # per task
    seed: int
    scores: list[CheckpointScore]

    @property
    def best(self) -> CheckpointScore:
        return max(self.scores, key=lambda s: (s.total, s.step))


def _settings(method: str, episodes: int, seed: int, tasks: Sequence[str]) -> dict:
    return {"method": method, "episodes": episodes, "seed": seed, "tasks": sorted(tasks)}


def _cached(path: Path, settings: dict) -> dict[str, CheckpointScore]:
    if not path.exists():
        return {}
    saved = json.loads(path.read_text())
    if saved.get("settings") != settings:
        return {}  # scored under other settings: score again
    return {s["checkpoint"]: CheckpointScore(**s) for s in saved.get("scores", [])}


def select_checkpoint(
    run_dir: str | Path,
    tasks: Sequence[str],
    episodes: int,
    method: str = "rl-cp",
    seed: int = SELECTION_SEED,
    progress: Callable[[CheckpointScore], None] | None = None,
) -> Selection:
    """Score every kept checkpoint of the pretraining run in `run_dir` (cached), best by `Selection.best`."""
    run_dir = Path(run_dir)
    directories = checkpoint_dirs(run_dir)
    if not directories:
        raise FileNotFoundError(f"{run_dir}: no pretraining checkpoints under checkpoints/")
    settings = _settings(method, episodes, seed, tasks)
    cache_path = run_dir / SELECTION_FILE
    cached = _cached(cache_path, settings)
    scores = []
    for directory in directories:
        score = cached.get(directory.name)
        if score is None:
            policy = policy_from_prior(directory, method).eval()
            score = CheckpointScore(directory.name, int(read_config(directory)["meta"]["step"]))
            for task in sorted(tasks):
                score.successes[task] = evaluate(policy, task, episodes, seed).successes
        scores.append(score)
        cache_path.write_text(json.dumps({"settings": settings, "scores": [asdict(s) for s in scores]}, indent=2))
        if progress is not None:
            progress(score)
    return Selection(method, episodes, seed, scores)


def export_selected(run_dir: str | Path, selection: Selection, out: str | Path, command: str, dtype=None) -> Path:
    """Write the selected checkpoint as a prior to `out`, its meta saying how it was chosen."""
    best = Path(run_dir) / "checkpoints" / selection.best.checkpoint
    meta = read_config(best)["meta"]
    meta = {**meta, "steps": meta["step"], "final_loss": meta.get("loss")}
    meta["selection"] = {
        "command": command,
        "method": selection.method,
        "episodes_per_task": selection.episodes,
        "seed": selection.seed,
        "selected": selection.best.checkpoint,
        "scores": [asdict(s) for s in selection.scores],
    }
    return save_prior(out, load_prior(best), meta, dtype=dtype)
