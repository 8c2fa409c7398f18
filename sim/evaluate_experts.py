"""Success rate of the scripted experts over many seeds: `python -m sim.evaluate_experts --seeds 100`."""

from __future__ import annotations

import argparse
import collections
import time

import sim


def evaluate(task: str, seeds: int, noise: float = 0.0, first_seed: int = 0) -> dict:
    """Run the expert state-only on `seeds` episodes; returns successes, mean length and failure modes."""
    env = sim.make(task, render=False)
    successes, lengths, failures = 0, [], collections.Counter()
    for seed in range(first_seed, first_seed + seeds):
        obs, _ = env.reset(seed=seed)
        expert = sim.make_expert(env, noise=noise, seed=seed)
        terminated = truncated = False
        while not (terminated or truncated):
            obs, _, terminated, truncated, info = env.step(expert.act(obs))
        successes += info["success"]
        lengths.append(info["steps"])
        if not info["success"]:
            failures[info["failure_mode"]] += 1
    return {
        "successes": successes,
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
