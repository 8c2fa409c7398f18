"""`graft sim ...`: look at the simulated lab tasks (a snapshot of both views with proposal masks, the width of a
pixel where each task is decided)."""

from __future__ import annotations

import argparse

import numpy as np


def register(subparsers: argparse._SubParsersAction) -> None:
    sim_parser = subparsers.add_parser("sim", help="simulated lab tasks: snapshots, pixel widths")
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
    pixels = sim_sub.add_parser(
        "pixels",
        help="how many mm one pixel spans at each object where the expert's tool comes nearest it",
        description="For each of the task's objects, at the step where the scripted expert's tool centre point "
        "comes nearest it: that distance and the width of one pixel at the object in each view (medians over "
        "the seeds' noiseless episodes).",
    )
    pixels.add_argument("--task", required=True, help="task name (one of sim.TASKS)")
    pixels.add_argument("--seeds", type=int, default=5, help="expert episodes (seeds 0..N-1)")
    pixels.add_argument("--image-size", type=int, default=128, help="camera image side, pixels")
    pixels.set_defaults(handler=run_pixels)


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


def run_pixels(args: argparse.Namespace) -> int:
    from sim.pixel_scale import measure
    from sim.rendering import VIEWS

    if args.seeds < 1:
        raise SystemExit("--seeds must be at least 1")
    rows = measure(args.task, seeds=args.seeds, image_size=args.image_size)
    header = f"{'object':<16} {'nearest mm':>10}" + "".join(f" {view + ' mm/px':>14}" for view in VIEWS)
    print(f"{args.task}, {args.image_size} px views, medians over {args.seeds} expert episodes")
    print(header)
    for name, row in rows.items():
        widths = "".join(f" {row[f'{view}_mm_per_px']:>14.2f}" for view in VIEWS)
        print(f"{name:<16} {row['nearest_mm']:>10.1f}{widths}")
    return 0
