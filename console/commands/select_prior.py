"""`graft select-prior RUN`: roll out every kept pretraining checkpoint and export the best as the prior."""

from __future__ import annotations

import argparse
from pathlib import Path

from console.commands.pretrain import command_line, resolve_tasks


def register(subparsers: argparse._SubParsersAction) -> None:
    text = "score a pretraining run's checkpoints in closed loop (selection seeds) and export the best prior"
    parser = subparsers.add_parser("select-prior", help=text, description=text + ".")
    parser.add_argument("run", type=Path, help="the --out folder of `graft pretrain`")
    parser.add_argument("--tasks", nargs="+", default=None, help="sim tasks to score on (default: every task)")
    parser.add_argument("--episodes", type=int, default=20, help="episodes per task and checkpoint")
    parser.add_argument("--method", default="rl-cp", help="which method's policy to roll out")
    parser.add_argument("--export", type=Path, default=None, help="write the best checkpoint here as a prior")
    parser.add_argument("--export-dtype", choices=("float32", "bfloat16"), default="float32")
    parser.set_defaults(handler=run)


def run(args: argparse.Namespace) -> int:
    import torch

    from console.run.prior_selection import export_selected, select_checkpoint

    tasks = resolve_tasks(args.tasks)
    if args.episodes < 1:
        raise SystemExit("--episodes must be at least 1")
    print(f"{'checkpoint':<16}{'step':>6}  " + "  ".join(f"{t[:12]:>12}" for t in sorted(tasks)) + "   total")

    def show(score) -> None:
        cells = "  ".join(f"{score.successes[t]:>9}/{args.episodes:<2}" for t in sorted(tasks))
        print(f"{score.checkpoint:<16}{score.step:>6}  {cells}   {score.total}", flush=True)

    try:
        selection = select_checkpoint(args.run, tasks, args.episodes, args.method, progress=show)
    except FileNotFoundError as err:
        raise SystemExit(str(err)) from err
    best = selection.best
    print(f"best: {best.checkpoint} ({best.total}/{args.episodes * len(tasks)} on the selection seeds)")
    if args.export is not None:
        dtype = torch.bfloat16 if args.export_dtype == "bfloat16" else None
        command = command_line(args, positional=("run",))
        exported = export_selected(args.run, selection, args.export, command, dtype=dtype)
        print(f"exported: {exported} ({(exported / 'model.safetensors').stat().st_size / 1e6:.1f} MB)")
    return 0
