"""`graft bench learner`: the paper's Table 2 (learner throughput, cache off/on) on this machine."""

from __future__ import annotations

import argparse
from pathlib import Path

from console.bench.backbone import add_backbone_arguments, backbone_choice
from console.commands.bench import write_figures
from graft_core.recipes import RECIPES


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--steps", type=int, default=60, help="learner steps per configuration (the paper used 1000)")
    parser.add_argument("--batch-size", type=int, default=64, help="windows per learner batch (half online, half demo)")
    parser.add_argument("--threads", type=int, default=2, help="torch threads for the learner")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument(
        "--recipe",
        choices=RECIPES,
        default="paper",
        help="the learner's settings: the paper's (Table 2's) or a named recipe's, its critic warm-up left out",
    )
    parser.add_argument("--out", type=Path, default=None, help="also write the figures as JSON here")
    add_backbone_arguments(parser)
    replay = parser.add_argument_group("the synthetic replay (default: the paper's 946 windows and 10 demonstrations)")
    replay.add_argument("--online-windows", type=int, default=None)
    replay.add_argument("--demos", type=int, default=None)
    replay.add_argument("--demo-length", type=int, default=None, help="steps per demonstration (default 80)")


def run(args: argparse.Namespace) -> int:
    import dataclasses

    from console.bench.learner_bench import PAPER_REPLAY, format_learner_table, run_learner_benchmark

    backbone = backbone_choice(args, "graft bench learner")
    given = {"online_windows": args.online_windows, "demos": args.demos, "demo_length": args.demo_length}
    if any(v is not None and v < (0 if k == "demos" else 1) for k, v in given.items()):
        raise SystemExit(f"graft bench learner: replay sizes must be positive, got {given}")
    replay = dataclasses.replace(PAPER_REPLAY, **{k: v for k, v in given.items() if v is not None})

    def on_row(row) -> None:
        print(f"  done: {row.method} cache {row.cache}: {row.steady_steps_per_s:.3f} steady steps/s", flush=True)

    result = run_learner_benchmark(
        args.steps,
        args.batch_size,
        args.threads,
        args.seed,
        on_row,
        backbone=backbone,
        replay=replay,
        recipe=args.recipe,
    )
    print(format_learner_table(result))
    write_figures(args.out, result)
    return 0
