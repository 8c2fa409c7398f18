"""`graft bench actor`: chunk latency at batch 1, consistency vs flow head, prefix and head separately."""

from __future__ import annotations

import argparse
import json
from pathlib import Path


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--repeats", type=int, default=50, help="chunks timed per method (median reported)")
    parser.add_argument("--threads", type=int, default=1, help="torch threads for the actor")
    parser.add_argument("--out", type=Path, default=None, help="also write the figures as JSON here")


def run(args: argparse.Namespace) -> int:
    from graft_core.bench.actor_bench import format_actor_table, run_actor_benchmark

    result = run_actor_benchmark(args.repeats, args.threads)
    print(format_actor_table(result))
    if args.out is not None:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(result, indent=2))
    return 0
