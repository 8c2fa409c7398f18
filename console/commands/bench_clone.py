"""`graft bench clone`: behaviour cloning given the true state, no images: is the information there?"""

from __future__ import annotations

import argparse
import dataclasses
from pathlib import Path

from console.commands.bench import write_figures


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--task", required=True)
    parser.add_argument("--demos", type=int, default=100, help="scripted demonstrations (expert noise, DART labels)")
    parser.add_argument("--episodes", type=int, default=30, help="evaluation episodes on graft eval's seeds")
    parser.add_argument("--horizon", type=int, default=10, help="chunk length the clone predicts")
    parser.add_argument(
        "--replan", type=int, default=None, help="actions of each chunk run before the next (default: the task's e)"
    )
    parser.add_argument("--steps", type=int, default=6000, help="training steps (batch 128)")
    parser.add_argument(
        "--with",
        dest="extra",
        action="append",
        default=[],
        metavar="STATE",
        help="task state the robot's state lacks, given to the clone too (liquid_transfer: tip_content)",
    )
    parser.add_argument("--noise", type=float, default=0.3, help="the expert's action noise while recording")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path, default=None, help="also write the figures as JSON here")


def run(args: argparse.Namespace) -> int:
    import sim
    from console.bench.privileged_clone import privileged_clone

    if args.task not in sim.TASKS:
        raise SystemExit(f"graft bench clone: unknown task {args.task!r}; expected one of {sorted(sim.TASKS)}")
    if min(args.demos, args.episodes, args.steps, args.horizon) < 1:
        raise SystemExit("graft bench clone: --demos, --episodes, --steps and --horizon must be positive")
    try:
        result = privileged_clone(
            args.task,
            args.demos,
            args.episodes,
            args.horizon,
            args.replan,
            args.steps,
            args.extra,
            args.noise,
            args.seed,
        )
    except ValueError as error:
        raise SystemExit(f"graft bench clone: {error}") from None
    given = " + ".join(["state", "object offsets", *result.extra])
    print(
        f"{result.task}: a clone of {result.demos} demonstrations ({result.windows} windows) given {given}, "
        f"chunks of {result.horizon} replanned every {result.replan}: {result.successes}/{result.episodes} "
        f"successes, failures {result.failure_modes or '-'} (final training loss {result.final_loss:.4f})"
    )
    write_figures(args.out, dataclasses.asdict(result))
    return 0
