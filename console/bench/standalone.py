"""The learner's update measured alone: the reference a learner beside the control loop is compared with."""

from __future__ import annotations

import json
import time
from pathlib import Path

import torch

PREFILL_BATCH = 128  # frames per prefix pass while the cache is filled
WARM_COVERAGE = 0.95  # a run's learner is measured once its cache holds this share of replay's frames


def cache_warm(stats: dict) -> bool:
    """Whether a learner's figures say its prefix cache holds WARM_COVERAGE of replay's frames."""
    frames, entries = stats.get("replay/frames"), stats.get("cache/entries")
    return bool(frames) and entries is not None and entries >= WARM_COVERAGE * frames


def wait_for_warm_cache(link, timeout_s: float) -> dict:
    """Wait (at most `timeout_s`) until a run's learner link reports a warm cache; whether it did, and how long."""
    print("waiting for the learner's prefix cache to hold the replay ...", flush=True)
    start = time.monotonic()
    while not cache_warm(link.stats()) and time.monotonic() - start < timeout_s:
        time.sleep(0.5)
    return {"reached": cache_warm(link.stats()), "waited_s": time.monotonic() - start}


def standalone_updates_per_s(run_dir: Path, steps: int = 30, budget_steps: int | None = None) -> float:
    """Updates/s of the run's learner alone in this process: built from the run's own logs as its process
    builds it, with its torch threads (`learner_threads`) and its prefix cache filled with every replay frame
    (a run's learner reaches that within its first minutes: the cache holds a slot per frame), `steps`
    warm-up updates, then `steps` timed."""
    from console.run.factory import RunSpec, build_learner
    from graft_core.episode_log import list_episode_logs
    from graft_core.runtime.learner_process import LearnerStart

    run_dir = Path(run_dir)
    spec = RunSpec(**json.loads((run_dir / "run.json").read_text()))
    episodes = len(list_episode_logs(run_dir / "episodes"))
    learner = build_learner(spec, run_dir, budget_steps, LearnerStart(episodes=episodes, version_floor=0))
    if not learner.ready():
        raise RuntimeError(f"{run_dir} holds too few online windows for the learner to update")
    threads = torch.get_num_threads()
    torch.set_num_threads(spec.learner_threads)  # the run's learner has this many torch threads, no more
    try:
        keys = learner.buffers.frames.keys()
        for first in range(0, len(keys), PREFILL_BATCH):
            learner.prefix_source.get(keys[first : first + PREFILL_BATCH])
        for _ in range(steps):
            learner.step()
        start = time.perf_counter()
        for _ in range(steps):
            learner.step()
        return steps / (time.perf_counter() - start)
    finally:
        torch.set_num_threads(threads)
