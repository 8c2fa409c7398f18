"""The `graft` command line: one entry point whose subcommands come from `console.commands`."""

from __future__ import annotations

import argparse
import importlib
from collections.abc import Sequence

# Each module registers its own subcommands; `bench` gathers the benchmarks of every family.
COMMAND_MODULES = (
    "console.commands.bench",
    "console.commands.sim_commands",
    "console.commands.train",
    "console.commands.export_eval",
    "console.commands.demos",
    "console.commands.pretrain",
    "console.commands.select_prior",
    "console.commands.eval_prior",
    "console.commands.console_cmd",
)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="graft",
        description="GRAFT lab console: grounded online adaptation of VLA policies.",
    )
    subparsers = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for name in COMMAND_MODULES:
        importlib.import_module(name).register(subparsers)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    result = args.handler(args)
    return int(result or 0)


if __name__ == "__main__":
    raise SystemExit(main())
