"""`graft bench actor`: chunk latency at batch 1, consistency vs flow head, prefix and head separately."""

from __future__ import annotations

import argparse
from pathlib import Path

from console.bench.backbone import add_backbone_arguments, backbone_choice
from console.commands.bench import write_figures


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--repeats", type=int, default=50, help="chunks timed per method (median reported)")
    parser.add_argument("--threads", type=int, default=1, help="torch threads for the actor")
    parser.add_argument("--out", type=Path, default=None, help="also write the figures as JSON here")
    add_backbone_arguments(parser)


def run(args: argparse.Namespace) -> int:
    from console.bench.actor_bench import format_actor_table, run_actor_benchmark

    result = run_actor_benchmark(args.repeats, args.threads, backbone=backbone_choice(args, "graft bench actor"))
    print(format_actor_table(result))
    write_figures(args.out, result)
    return 0
