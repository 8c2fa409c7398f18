"""`graft bench learner`: the paper's Table 2 (learner throughput, cache off/on) on this machine."""

from __future__ import annotations

import argparse
from pathlib import Path

from console.commands.bench import write_figures


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--steps", type=int, default=60, help="learner steps per configuration (the paper used 1000)")
    parser.add_argument("--batch-size", type=int, default=64, help="windows per learner batch (half online, half demo)")
    parser.add_argument("--threads", type=int, default=2, help="torch threads for the learner")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path, default=None, help="also write the figures as JSON here")


def run(args: argparse.Namespace) -> int:
    from console.bench.learner_bench import format_learner_table, run_learner_benchmark

    def on_row(row) -> None:
        print(f"  done: {row.method} cache {row.cache}: {row.steady_steps_per_s:.3f} steady steps/s", flush=True)

    result = run_learner_benchmark(args.steps, args.batch_size, args.threads, args.seed, on_row)
    print(format_learner_table(result))
    write_figures(args.out, result)
    return 0
