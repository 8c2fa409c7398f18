"""`--backend`, `--workers` and `--address` of the commands that run several env workers (train, console).

`--backend ray` puts the learner and the env workers in Ray actors (an optional extra: pip install -e
'.[ray]'), on a loopback node of this machine unless `--address` joins a cluster; `local` is one env and
its learner process.
"""

from __future__ import annotations

import argparse


def add_scale_arguments(parser: argparse.ArgumentParser) -> None:
    scale = parser.add_argument_group("several env workers (Ray, an optional extra: pip install -e '.[ray]')")
    scale.add_argument(
        "--backend", choices=("local", "ray"), default="local", help="local: one env, its learner process"
    )
    scale.add_argument("--workers", type=int, default=1, help="env workers feeding the one learner (--backend ray)")
    scale.add_argument("--address", default=None, help="a Ray cluster to join (default: a loopback node of this run)")


def check_scale(args: argparse.Namespace, command: str) -> None:
    """Exit with a message when the flags do not go together, or Ray is asked for and not installed."""
    if args.workers < 1 or (args.workers > 1 and args.backend != "ray"):
        raise SystemExit(f"{command}: --workers {args.workers} needs --backend ray (and at least 1 worker)")
    if args.address is not None and args.backend != "ray":
        raise SystemExit(f"{command}: --address joins a Ray cluster; give --backend ray with it")
    if args.backend == "ray":
        try:
            import ray  # noqa: F401
        except ImportError:
            raise SystemExit(f"{command}: --backend ray needs Ray: pip install -e '.[ray]'") from None
