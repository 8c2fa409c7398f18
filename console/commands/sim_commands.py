"""`graft sim ...`: look at the simulated lab tasks (a snapshot of both views with proposal masks)."""

from __future__ import annotations

import argparse

import numpy as np


def register(subparsers: argparse._SubParsersAction) -> None:
    sim_parser = subparsers.add_parser("sim", help="simulated lab tasks: snapshots")
    sim_sub = sim_parser.add_subparsers(dest="sim_command", required=True, metavar="SIM_COMMAND")
    snap = sim_sub.add_parser(
        "snapshot",
        help="write both camera views side by side with proposal masks overlaid",
        description="Write both camera views side by side with proposal masks overlaid.",
    )
    snap.add_argument("--task", required=True, help="task name (one of sim.TASKS)")
    snap.add_argument("--out", required=True, help="PNG file to write")
    snap.add_argument("--seed", type=int, default=0, help="episode seed")
    snap.add_argument(
        "--expert-steps",
        type=int,
        default=None,
        help="control steps of the scripted expert before the picture (default: task-specific)",
    )
    snap.add_argument("--image-size", type=int, default=128, help="camera image side, pixels")
    snap.add_argument("--scale", type=int, default=2, help="upscaling of the written picture")
    snap.add_argument("--no-masks", action="store_true", help="leave the proposal masks off")
    snap.set_defaults(handler=run_snapshot)


def run_snapshot(args: argparse.Namespace) -> int:
    from PIL import Image

    import sim
    from sim.overlay import snapshot
    from sim.rendering import VIEWS

    env = sim.make(args.task, image_size=args.image_size)
    obs, _ = env.reset(seed=args.seed)
    expert = sim.make_expert(env)
    for _ in range(args.expert_steps if args.expert_steps is not None else sim.TASKS[args.task].snapshot_steps):
        obs, _, terminated, truncated, _ = env.step(expert.act(obs))
        if terminated or truncated:
            break
    masks, valid = env.proposal_masks()
    if args.no_masks:
        valid = np.zeros_like(valid)
    picture = snapshot(obs["images"], masks, valid, env.config.patch_size, VIEWS, scale=args.scale)
    Image.fromarray(picture).save(args.out)
    names = ", ".join(
        f"{name} ({colour})"
        for name, colour in zip(env.proposal_names(), ("red", "blue", "green", "yellow"), strict=True)
        if name
    )
    print(f"wrote {args.out}: {args.task}, views {' | '.join(VIEWS)}, masks {names}")
    env.close()
    return 0
