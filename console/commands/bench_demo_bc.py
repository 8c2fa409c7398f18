"""`graft bench demo-bc`: how far offline behaviour cloning on the adaptation demonstrations moves the prior.

The supervised baseline beside `graft train`: the learner's L_BC alone, on the task's ten
demonstrations, the prefix frozen; the frozen policy is evaluated before any step and after each
step count in `--steps` (cumulative), on the evaluation seeds `graft eval` uses.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

from console.commands.bench import write_figures

BENCH_DEMOS = Path("results/success/demos")  # where `graft bench success` records each task's ten


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--task", required=True)
    parser.add_argument(
        "--demos", type=Path, default=None, help="demonstration folder (default: results/success/demos/TASK)"
    )
    parser.add_argument("--method", default="rl-cp", help="whose trainable pathway is cloned")
    parser.add_argument("--prior", type=Path, default=None, help="prior folder (default: the shipped prior)")
    parser.add_argument("--lr", type=float, default=3e-5, help="Adam learning rate")
    parser.add_argument("--labels", choices=("executed", "expert"), default="executed")
    parser.add_argument("--steps", type=int, nargs="+", default=[100, 300, 1000, 2000], help="evaluate after these")
    parser.add_argument("--episodes", type=int, default=50, help="evaluation episodes per point")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path, default=None, help="also write the rows as JSON here")


def run(args: argparse.Namespace) -> int:
    from console.run.evaluation import evaluate
    from graft_core.checkpoint import DEFAULT_PRIOR_DIR, policy_from_prior
    from graft_core.demo_finetune import DemoFinetuneConfig, DemoFinetuner
    from graft_core.episode_log import load_episodes

    steps = sorted(set(args.steps))
    if not steps or steps[0] < 1:
        raise SystemExit("graft bench demo-bc: --steps must be positive step counts")
    demos = args.demos or BENCH_DEMOS / args.task
    records, errors = load_episodes(demos)
    for error in errors:
        print(f"skipped: {error}")
    records = [r for r in records if r.is_demonstration]
    if not records:
        raise SystemExit(f"graft bench demo-bc: no demonstrations in {demos} (record them with `graft demos`)")
    policy = policy_from_prior(args.prior or DEFAULT_PRIOR_DIR, method=args.method)
    cfg = DemoFinetuneConfig(lr=args.lr, expert_labels=args.labels == "expert", seed=args.seed)
    tuner = DemoFinetuner(policy, records, cfg)
    print(f"{args.method} on {args.task}: {len(records)} demonstrations, {tuner.num_windows} windows, lr {args.lr}")
    rows: list[dict] = []
    for target in [0, *steps]:
        start = time.perf_counter()
        bc = tuner.train(target - tuner.steps)
        result = evaluate(policy, args.task, args.episodes)
        rows.append(
            {
                "step": target,
                "bc_loss": float(sum(bc[-50:]) / len(bc[-50:])) if bc else None,
                "successes": result.successes,
                "episodes": args.episodes,
                "failure_modes": result.failure_modes,
                "seconds": round(time.perf_counter() - start, 1),
            }
        )
        print(json.dumps(rows[-1]), flush=True)
    print(format_table(rows, args))
    write_figures(
        args.out,
        {
            "task": args.task,
            "method": args.method,
            "lr": args.lr,
            "labels": args.labels,
            "demos": str(demos),
            "rows": rows,
        },
    )
    return 0


def format_table(rows: list[dict], args: argparse.Namespace) -> str:
    lines = [
        f"Offline BC on the demonstrations ({args.method}, {args.task}, lr {args.lr}, {args.labels} labels)",
        "| BC steps | L_BC (last 50 steps) | frozen evaluation | failure modes |",
        "|---|---|---|---|",
    ]
    for row in rows:
        loss = "-" if row["bc_loss"] is None else f"{row['bc_loss']:.2f}"
        modes = ", ".join(f"{k} {v}" for k, v in sorted(row["failure_modes"].items(), key=lambda kv: -kv[1]))
        lines.append(f"| {row['step']} | {loss} | {row['successes']}/{row['episodes']} | {modes} |")
    return "\n".join(lines)
