"""`--backbone`, `--backbone-path` and `--device` of the commands that run a prior (train, console).

A run's prefix is its prior's: a prior pretrained on the embedded prefix holds it, one pretrained on a
PaliGemma (`graft pretrain --backbone paligemma --backbone-path DIR`) names the backbone's folder.
`--backbone` states which the run expects (refused when the prior says otherwise), `--backbone-path` says
where the prior's backbone is on this machine, `--device` where the policies run.
"""

from __future__ import annotations

import argparse
from pathlib import Path


def add_run_backbone_arguments(parser: argparse.ArgumentParser) -> None:
    group = parser.add_argument_group("the prior's backbone (docs/backbone.md)")
    group.add_argument(
        "--backbone",
        choices=("embedded", "paligemma"),
        default=None,
        help="the prefix the prior must have been pretrained on (default: whichever it was)",
    )
    group.add_argument(
        "--backbone-path", default=None, help="where the prior's PaliGemma / pi0 folder is on this machine"
    )
    group.add_argument("--device", default="cpu", help="where the actor's and learner's policies run: cpu, cuda[:N]")


def checked_run_backbone(args: argparse.Namespace, prior_dir: str | Path, command: str) -> dict[str, str]:
    """RunSpec's {"backbone_path", "device"} from the flags, after checking them against the prior in
    `prior_dir`; a mismatch ends the command with what to do instead."""
    from console.run.factory import checked_device
    from graft_core.checkpoint import CheckpointError, read_config

    try:
        checked_device(args.device)
    except ValueError as err:
        raise SystemExit(f"{command}: --{err}") from None
    try:
        prefix = read_config(prior_dir)["model"]["prefix"]
    except (CheckpointError, KeyError) as err:
        if args.backbone is None and args.backbone_path is None:
            return {"backbone_path": "", "device": args.device}  # the run reports a missing prior itself
        raise SystemExit(f"{command}: cannot read the prior's backbone: {err}") from None
    has = prefix.get("backbone", "embedded")
    if args.backbone is not None and args.backbone != has:
        raise SystemExit(
            f"{command}: the prior {prior_dir} was pretrained on the {has} prefix, not {args.backbone}; "
            f"pretrain one with `graft pretrain --backbone {args.backbone} ...` and pass it with --prior"
        )
    if args.backbone_path is not None:
        if has == "embedded":
            raise SystemExit(f"{command}: the prior {prior_dir} holds its own (embedded) prefix; drop --backbone-path")
        if not Path(args.backbone_path).is_dir():
            raise SystemExit(f"{command}: --backbone-path {args.backbone_path}: no such folder")
        return {"backbone_path": str(Path(args.backbone_path).resolve()), "device": args.device}
    return {"backbone_path": "", "device": args.device}
