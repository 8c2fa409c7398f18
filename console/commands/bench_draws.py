"""`graft bench draws POLICY --task T --object O`: a policy's miss at an object, its sampling noise against
its aim (console.bench.draws_probe)."""

from __future__ import annotations

import argparse
from pathlib import Path

from console.commands.bench import write_figures


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("policy", type=Path, help="an exported policy folder (`graft export`) or a prior folder")
    parser.add_argument("--task", required=True)
    parser.add_argument("--object", required=True, help="one of the task's objects (`graft sim pixels` lists them)")
    parser.add_argument("--within", type=float, default=30.0, help="mm from the object's position: replans probed")
    parser.add_argument("--episodes", type=int, default=10, help="evaluation episodes (from the evaluation seeds)")
    parser.add_argument("--draws", type=int, default=16, help="chunks drawn at each probed replan")
    parser.add_argument("--method", default=None, help="for a prior folder: the method's policy (default graft)")
    parser.add_argument("--threads", type=int, default=None, help="torch threads")
    parser.add_argument("--out", type=Path, default=None, help="also write the figures as JSON here")


def run(args: argparse.Namespace) -> int:
    import torch

    import sim
    from console.bench.draws_probe import probe_draws
    from console.commands.export_eval import policy_argument

    if args.task not in sim.TASKS:
        raise SystemExit(f"graft bench draws: unknown task {args.task!r}; expected one of {sorted(sim.TASKS)}")
    if args.episodes < 1 or args.within <= 0:
        raise SystemExit("graft bench draws: --episodes must be at least 1 and --within above 0")
    if args.threads is not None:
        torch.set_num_threads(args.threads)
    policy = policy_argument(args.policy, args.method)
    try:
        figures, _ = probe_draws(policy, args.task, args.object, args.within, args.episodes, args.draws)
    except ValueError as error:
        raise SystemExit(f"graft bench draws: {error}") from error
    print(f"{args.task}: {figures['successes']}/{args.episodes} successes ({figures['failure_modes']})")
    print(
        f"{figures['replans']} replans in {figures['episodes_near']} episodes with the TCP within "
        f"{args.within:g} mm of {args.object}, {args.draws} chunks drawn at each"
    )
    if figures["replans"]:
        print("per axis (x, y, z), mm:")
        print(f"- sd of the commanded move over draws (median over replans): {figures['median_draw_sd_mm']}")
        print(f"- |TCP after the draws' mean move - object| (median over replans): {figures['median_abs_aim_mm']}")
        print(f"- the same at each episode's last such replan: {figures['last_replan_median_abs_aim_mm']}")
        print(f"- its sd over those episodes: {figures['last_replan_aim_sd_over_episodes_mm']}")
    write_figures(args.out, {"policy": str(args.policy), **figures})
    return 0
