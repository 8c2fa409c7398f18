"""`graft eval-prior PRIOR`: each method's frozen success from the prior, kept beside it as evaluation.json."""

from __future__ import annotations

import argparse
from pathlib import Path

from console.commands.pretrain import command_line, resolve_tasks


def register(subparsers: argparse._SubParsersAction) -> None:
    text = (
        "roll out each method's policy as the prior builds it (frozen) on the evaluation seeds and keep the figures "
        "in PRIOR/evaluation.json, which tables and the console's curves read as each method's start"
    )
    parser = subparsers.add_parser("eval-prior", help=text, description=text + ". Resumes where it stopped.")
    parser.add_argument("prior", type=Path, help="a prior folder (graft_core/assets/prior for the shipped one)")
    parser.add_argument("--methods", nargs="+", default=["rl-fm", "rl-cp", "graft-union", "graft"])
    parser.add_argument("--tasks", nargs="+", default=None, help="sim tasks (default: every task)")
    parser.add_argument("--episodes", type=int, default=50, help="episodes per method and task")
    parser.add_argument("--threads", type=int, default=None, help="torch threads for the policy (default: torch's)")
    parser.set_defaults(handler=run)


def run(args: argparse.Namespace) -> int:
    import torch

    from console.run.prior_evaluation import evaluate_prior
    from graft_core.checkpoint import EVALUATION_FILE, CheckpointError, read_config

    tasks = resolve_tasks(args.tasks)
    if args.threads is not None:
        if args.threads < 1:
            raise SystemExit(f"--threads must be at least 1, got {args.threads}")
        torch.set_num_threads(args.threads)
    try:
        kind = read_config(args.prior).get("kind")
    except CheckpointError as err:
        raise SystemExit(f"graft eval-prior: {err}") from None
    if kind != "prior":
        raise SystemExit(f"graft eval-prior: {args.prior} is not a prior (its config.json's kind is {kind!r})")

    def show(method: str, task: str, figures: dict) -> None:
        shared = f" (the same policy as {figures['same_policy_as']})" if "same_policy_as" in figures else ""
        print(
            f"{method:<12} {task:<22} {figures['successes']}/{figures['episodes']}{shared}  {figures['failure_modes']}",
            flush=True,
        )

    try:
        evaluate_prior(
            args.prior, args.methods, tasks, args.episodes, command=command_line(args, ("prior",)), progress=show
        )
    except ValueError as err:
        raise SystemExit(f"graft eval-prior: {err}") from None
    print(f"written: {args.prior / EVALUATION_FILE}")
    return 0
