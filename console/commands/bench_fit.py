"""`graft bench fit`: how fast pretraining variants fit demonstrations (held-out one-step BC error)."""

from __future__ import annotations

import argparse
from pathlib import Path

from console.commands.bench import write_figures


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("demos", type=Path, help="a folder of demonstration logs (e.g. runs/prior/demos/<task>)")
    parser.add_argument("--held-out", type=int, default=5, help="last episodes (by name) scored, not trained on")
    parser.add_argument("--steps", type=int, default=400, help="pretraining steps per variant")
    parser.add_argument("--eval-every", type=int, default=100, help="steps between held-out scores")
    parser.add_argument(
        "--variants", type=int, nargs="+", default=None, help="variant numbers to run, 1-based (default: all)"
    )
    parser.add_argument(
        "--labels",
        choices=("expert", "executed"),
        default="expert",
        help="clone the expert's noiseless actions, as graft pretrain does (default; needed for the layout gain), "
        "or the executed ones",
    )
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path, default=None, help="also write the rows as JSON here")


def run(args: argparse.Namespace) -> int:
    from console.bench.fit_bench import format_fit_table, run_fit_benchmark, select_variants
    from graft_core.episode_log import load_episodes

    records, errors = load_episodes(args.demos)
    for error in errors:
        print(f"skipped: {error}")
    demos = [r for r in records if r.is_demonstration]
    if len(demos) <= args.held_out or args.held_out < 1:
        raise SystemExit(f"graft bench fit: {args.demos}: {len(demos)} demonstrations, need more than --held-out")
    try:
        variants = select_variants(args.variants)
    except ValueError as error:
        raise SystemExit(f"graft bench fit: {error}") from error
    train, held = demos[: -args.held_out], demos[-args.held_out :]
    if args.labels == "expert" and any(r.expert_actions is None for r in demos):
        print("some demonstrations carry no expert labels: cloning the executed actions, no layout gain")
    print(f"{args.demos}: {len(train)} episodes to train, {len(held)} held out; {args.steps} steps per variant")
    rows = run_fit_benchmark(
        train, held, args.steps, args.eval_every, variants, seed=args.seed, expert_labels=args.labels == "expert"
    )
    print(format_fit_table(rows))
    write_figures(args.out, rows)
    return 0
