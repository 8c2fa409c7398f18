"""`graft bench takeovers POLICY --task T`: would the simulated human take over the policy's own successes?"""

from __future__ import annotations

import argparse
from pathlib import Path

from console.commands.bench import write_figures


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "policy", type=Path, nargs="?", default=None, help="exported policy folder, or a prior folder with --method"
    )
    parser.add_argument(
        "--expert-noise",
        type=float,
        default=None,
        help="watch the scripted expert with this action noise instead of a policy (the ten adaptation "
        "demonstrations use 0.1, the pretraining ones 0.3)",
    )
    parser.add_argument("--task", required=True)
    parser.add_argument("--episodes", type=int, default=50)
    parser.add_argument("--method", default=None, help="when POLICY is a prior: which method's policy to build")
    parser.add_argument("--seed", type=int, default=1_000_000, help="first seed (the evaluation seeds by default)")
    parser.add_argument(
        "--takeover-after",
        type=int,
        nargs="+",
        default=[1, 3, 5, 10],
        help="consecutive troubled steps before the human steps in (training uses 3)",
    )
    parser.add_argument("--out", type=Path, default=None, help="also write the figures as JSON here")


def run(args: argparse.Namespace) -> int:
    import sim
    from console.bench.takeover_probe import watch_expert_takeovers, watch_takeovers
    from console.commands.export_eval import policy_argument

    if args.task not in sim.TASKS:
        raise SystemExit(f"graft bench takeovers: unknown task {args.task!r}; expected one of {sorted(sim.TASKS)}")
    if any(k < 1 for k in args.takeover_after):
        raise SystemExit("graft bench takeovers: --takeover-after values must be >= 1")
    if (args.policy is None) == (args.expert_noise is None):
        raise SystemExit("graft bench takeovers: give a POLICY or --expert-noise, not both")
    if args.policy is None:
        watched = watch_expert_takeovers(args.task, args.episodes, args.expert_noise, args.seed)
    else:
        watched = watch_takeovers(policy_argument(args.policy, args.method), args.task, args.episodes, args.seed)
    rows = [watched.summary(k) for k in args.takeover_after]
    print(f"{args.task}: {rows[0]['successes']}/{rows[0]['episodes']} successes with nobody stepping in")
    print("| takeover after (steps) | episodes taken over | successes taken over | their reasons |")
    print("|---|---|---|---|")
    for r in rows:
        reasons = ", ".join(f"{k} {v}" for k, v in sorted(r["reasons_in_successes"].items())) or "-"
        print(f"| {r['takeover_after']} | {r['taken_over']} | {r['successes_taken_over']} | {reasons} |")
    runs = rows[0]["longest_trouble_in_successes"]
    troubled = [r for r in runs if r > 0]
    print(f"successes with any troubled step: {len(troubled)} of {len(runs)}; their longest runs (steps): {troubled}")
    write_figures(args.out, {**_what_was_watched(args), "rows": rows})
    return 0


def _what_was_watched(args: argparse.Namespace) -> dict:
    """The figures' header: the task and its version, the seeds, and the policy (by fingerprint) or expert."""
    import sim
    from graft_core.checkpoint import prior_identity, read_config

    head = {"task": args.task, "task_version": sim.TASKS[args.task].version, "first_seed": args.seed}
    if args.policy is None:
        return {**head, "watched": f"scripted expert, noise {args.expert_noise:g}"}
    config = read_config(args.policy)
    kind = config.get("kind")
    method = (args.method or "graft") if kind == "prior" else config.get("meta", {}).get("method")
    return {**head, "watched": str(args.policy), "kind": kind, "method": method, **prior_identity(args.policy)}
