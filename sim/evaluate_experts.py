"""Success rate of the scripted experts over many seeds: `python -m sim.evaluate_experts --seeds 100`."""

from __future__ import annotations

import argparse
import collections
import time
from collections.abc import Callable

import sim


def evaluate(
    task: str, seeds: int, noise: float = 0.0, first_seed: int = 0, watch: Callable[[int, object], None] | None = None
) -> dict:
    """Run the expert state-only on `seeds` episodes; returns successes (and per episode), mean length and
    failure modes. `watch(episode, env)`, if given, sees the task before every action."""
    env = sim.make(task, render=False)
    lengths, failures, succeeded = [], collections.Counter(), []
    for episode, seed in enumerate(range(first_seed, first_seed + seeds)):
        obs, _ = env.reset(seed=seed)
        expert = sim.make_expert(env, noise=noise, seed=seed)
        terminated = truncated = False
        while not (terminated or truncated):
            if watch is not None:
                watch(episode, env)
            obs, _, terminated, truncated, info = env.step(expert.act(obs))
        succeeded.append(bool(info["success"]))
        lengths.append(info["steps"])
        if not info["success"]:
            failures[info["failure_mode"]] += 1
    return {
        "successes": sum(succeeded),
        "succeeded": succeeded,
        "episodes": seeds,
        "mean_steps": sum(lengths) / len(lengths),
        "failures": dict(failures),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--seeds", type=int, default=100, help="episodes per task (seeds 0..N-1)")
    parser.add_argument("--task", default="all", help="task name or 'all'")
    parser.add_argument("--noise", type=float, default=0.0, help="expert action noise (normalised units)")
    args = parser.parse_args()
    tasks = list(sim.TASKS) if args.task == "all" else [args.task]
    print(f"{'task':<22} {'success':>9} {'mean steps':>11} {'seconds':>8}  failures")
    for task in tasks:
        start = time.perf_counter()
        result = evaluate(task, args.seeds, args.noise)
        print(
            f"{task:<22} {result['successes']:>4}/{result['episodes']:<4} {result['mean_steps']:>11.1f} "
            f"{time.perf_counter() - start:>8.1f}  {result['failures'] or '-'}"
        )


if __name__ == "__main__":
    main()
