"""`graft bench ...`: the benchmarks that print the project's speed figures."""

from __future__ import annotations

import argparse
import importlib
import json
from pathlib import Path

# (name, module, help). Each module exposes `add_arguments(parser)` and `run(args) -> int`.
BENCHMARKS = (
    ("learner", "console.commands.bench_learner", "learner throughput: the paper's Table 2 on this machine"),
    ("actor", "console.commands.bench_actor", "chunk latency at batch 1: consistency vs flow head"),
    ("sim", "console.commands.bench_sim", "control steps/s with both camera views rendered, and mask cost"),
    ("success", "console.commands.bench_success", "the paper's Table 1 in simulation: 4 methods x 4 tasks x seeds"),
    ("fit", "console.commands.bench_fit", "pretraining variants: held-out behaviour-cloning error of the prior"),
    ("demo-bc", "console.commands.bench_demo_bc", "offline BC on the adaptation demos: how far they move the prior"),
    (
        "clone",
        "console.commands.bench_clone",
        "behaviour cloning given the true state, no images: does the state hold what the expert uses",
    ),
    ("critic", "console.commands.bench_critic", "fresh critics on a run's replay: what their action gradient says"),
    (
        "locate",
        "console.commands.bench_locate",
        "how precisely the critics' inputs and the action expert's keypoints place the task's objects",
    ),
    ("follow", "console.commands.bench_follow", "does the policy's end effector follow the objects' layout"),
    ("takeovers", "console.commands.bench_takeovers", "would the simulated human take over the policy's own successes"),
    (
        "handovers",
        "console.commands.bench_handovers",
        "a run's logged episodes replayed: where the policy was at a takeover",
    ),
    (
        "draws",
        "console.commands.bench_draws",
        "a policy's miss at an object: the spread of its chunks over noise draws against where they aim",
    ),
    (
        "learner-process",
        "console.commands.bench_learner_process",
        "the learner beside a 10 Hz loop (process or thread) against alone; publication, shipping, restart",
    ),
    ("scale", "console.commands.bench_scale", "Ray: env steps/s and learner updates/s against the env workers"),
    ("console", "console.commands.bench_console", "console: control rate with learning, take-over latency, stream fps"),
    ("grounding", "console.commands.bench_grounding", "console run: how fast attention gathers on the task's objects"),
)


def register(subparsers: argparse._SubParsersAction) -> None:
    bench = subparsers.add_parser("bench", help="run a benchmark and print its figures")
    bench_sub = bench.add_subparsers(dest="benchmark", required=True, metavar="BENCHMARK")
    for name, module_name, help_text in BENCHMARKS:
        module = importlib.import_module(module_name)
        parser = bench_sub.add_parser(name, help=help_text, description=help_text)
        module.add_arguments(parser)
        parser.set_defaults(handler=module.run)


def print_figures(rows: list[tuple[str, float, str]], decimals: int = 2, target_width: int = 10) -> None:
    """A benchmark's (figure, value, target) rows as an aligned table."""
    width = max(len(r[0]) for r in rows)
    print(f"{'figure':<{width}} {'value':>10} {'target':>{target_width}}")
    print("-" * (width + 12 + target_width))
    for name, value, target in rows:
        print(f"{name:<{width}} {value:>10.{decimals}f} {target:>{target_width}}")


def write_figures(path: Path | None, figures: object) -> None:
    """Write a benchmark's figures as JSON to `path` (its folder created), when one was given."""
    if path is not None:
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps(figures, indent=2))
