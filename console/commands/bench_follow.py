"""`graft bench follow`: does the policy's end effector follow the objects' layout (console.bench.follow_probe)?"""

from __future__ import annotations

import argparse
from pathlib import Path

from console.commands.bench import write_figures

FIRST_SEED = 1_000_000  # the evaluation seeds, so the figures sit beside `graft eval`'s


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--task", required=True)
    parser.add_argument("--episodes", type=int, default=30)
    parser.add_argument("--prior", type=Path, default=None, help="prior folder (default: the shipped prior)")
    parser.add_argument("--method", default="rl-cp", choices=("rl-fm", "rl-cp", "graft-union", "graft"))
    parser.add_argument("--expert", action="store_true", help="roll out the noiseless scripted expert instead")
    parser.add_argument("--stride", type=int, default=10, help="steps between scored moments")
    parser.add_argument("--out", type=Path, default=None, help="also write the figures as JSON here")


def run(args: argparse.Namespace) -> int:
    import sim
    from console.bench.follow_probe import gains_over_time, record_traces
    from graft_core.checkpoint import DEFAULT_PRIOR_DIR, policy_from_prior
    from graft_core.config import PrefixConfig
    from graft_core.runtime.actor import ChunkActor
    from sim.experts import make_expert

    if args.task not in sim.TASKS:
        raise SystemExit(f"graft bench follow: unknown task {args.task!r}; expected one of {sorted(sim.TASKS)}")
    if args.expert:
        cfg, who = PrefixConfig(), "scripted expert (noiseless)"

        def make_act(env):
            return make_expert(env, noise=0.0).act

    else:
        prior = args.prior or DEFAULT_PRIOR_DIR
        policy = policy_from_prior(prior, method=args.method).eval()
        cfg, who = policy.cfg.prefix, f"{args.method} from {args.prior or 'the shipped prior'}"
        actor = ChunkActor(policy, sim.TASKS[args.task].execute_steps, seed=FIRST_SEED)

        def make_act(env):
            actor.reset()
            return actor.act

    traces = record_traces(args.task, make_act, args.episodes, FIRST_SEED, cfg.image_size, cfg.patch_size)
    try:
        rows = gains_over_time(traces, args.stride)
    except ValueError as error:
        raise SystemExit(f"graft bench follow: {error}") from error
    print(f"{args.task}, {who}: {sum(traces.successes)}/{args.episodes} successes")
    print("| step | episodes running | " + " | ".join(f"gain on {o} (x, y)" for o in traces.objects) + " |")
    print("|---" * (2 + len(traces.objects)) + "|")
    for r in rows:
        gains = " | ".join(f"{g[0]:.2f}, {g[1]:.2f}" for g in r["gains"].values())
        print(f"| {r['step']} | {r['episodes']} | {gains} |")
    write_figures(args.out, {"task": args.task, "policy": who, "successes": sum(traces.successes), "rows": rows})
    return 0
