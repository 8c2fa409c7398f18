"""`graft bench success`: the paper's Table 1 in simulation (4 methods x 4 tasks x seeds), resumable by cell."""

from __future__ import annotations

import argparse
import dataclasses
from pathlib import Path

FULL_OUT = Path("results/success")
QUICK_OUT = Path("runs/success_quick")  # never the committed table: a quick cell is not a Table 1 cell


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--out",
        type=Path,
        default=None,
        help=f"results folder, resumable (default {FULL_OUT}, or {QUICK_OUT} with --quick)",
    )
    parser.add_argument(
        "--quick", action="store_true", help=f"a 15-minute smoke version (2 methods, 1 task, 1 seed) in {QUICK_OUT}"
    )
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--tasks", nargs="+", default=None, help="subset of tasks (default: all four)")
    parser.add_argument("--methods", nargs="+", default=None, help="subset of methods (default: all four)")
    parser.add_argument("--budget-steps", type=int, default=27_000, help="env steps per cell (27000 = 45 min at 10 Hz)")
    parser.add_argument("--time-compression", type=float, default=8.0, help="sim speed over real time")
    parser.add_argument(
        "--catch-up-s",
        type=float,
        default=1.0,
        help="seconds of lost time the control loop may make up by stepping back to back (0: step-paced)",
    )
    parser.add_argument(
        "--updates-per-step",
        type=float,
        default=None,
        help="also hold the loop whenever the learner has fewer updates per env step than this (default: the "
        "learner runs free); a study's cells then learn alike whatever else the machine runs",
    )
    parser.add_argument(
        "--no-simulated-human",
        dest="simulated_human",
        action="store_false",
        help="nobody steps in during training (default: the scripted expert does when recovery is unlikely)",
    )
    parser.add_argument("--eval-episodes", type=int, default=50)
    parser.add_argument(
        "--recipe",
        default="paper",
        help="the cells' RL recipe (paper: the committed Table 1's; stable: give it its own --out)",
    )
    parser.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="SECTION.KEY=VALUE",
        help="change one run setting on top of the recipe, as graft train --set (one piece of a recipe study; "
        "give it its own --out)",
    )
    parser.add_argument(
        "--prior",
        type=Path,
        default=None,
        help="the prior every cell adapts (default: the shipped one); a grid's cells are of one prior only, so give "
        "another its own --out",
    )
    parser.add_argument("--report-only", action="store_true", help="only rebuild the table and curves")


def run(args: argparse.Namespace) -> int:
    from console.bench.success import SuccessBenchConfig, check_config, finished_cells, quick_config, run_all
    from console.bench.success_report import write_report
    from console.commands.train import parse_overrides

    if args.quick:
        cfg = quick_config(args.out or QUICK_OUT)
    else:
        cfg = SuccessBenchConfig(
            out_dir=args.out or FULL_OUT,
            seeds=tuple(args.seeds),
            budget_steps=args.budget_steps,
            time_compression=args.time_compression,
            catch_up_s=args.catch_up_s,
            updates_per_env_step=args.updates_per_step,
            simulated_human=args.simulated_human,
            eval_episodes=args.eval_episodes,
            recipe=args.recipe,
            overrides=parse_overrides(args.set, "graft bench success"),
        )
        if args.tasks:
            cfg = dataclasses.replace(cfg, tasks=tuple(args.tasks))
        if args.methods:
            cfg = dataclasses.replace(cfg, methods=tuple(args.methods))
        if args.prior is not None:
            if not (args.prior / "config.json").is_file():
                raise SystemExit(f"graft bench success: no prior at {args.prior} (no config.json)")
            cfg = dataclasses.replace(cfg, prior_dir=args.prior)
    try:
        check_config(cfg)
    except ValueError as err:
        raise SystemExit(f"graft bench success: {err}") from None
    if args.report_only:
        cells = finished_cells(cfg)
    else:
        cells = run_all(cfg, on_cell=lambda done: write_report(cfg, done))
    print(write_report(cfg, cells))
    print(
        f"budget: {cfg.budget_steps} env steps = {cfg.robot_minutes:.1f} robot minutes at 10 Hz, "
        f"sim at {cfg.time_compression:g}x real time; results in {cfg.out_dir}"
    )
    return 0
