"""`graft demos`: record scripted-expert demonstrations of a sim task as MCAP episode logs."""

from __future__ import annotations

import argparse


def register(subparsers: argparse._SubParsersAction) -> None:
    from console.run.demos import DEFAULT_NOISE, PROPOSAL_MODES

    text = "record successful scripted-expert demonstrations (one MCAP log each, with proposal masks)"
    parser = subparsers.add_parser("demos", help=text, description=text + ". Ten per task is the adaptation set.")
    parser.add_argument(
        "--task",
        required=True,
        help="sim task: petri_dish_delid, centrifuge_tube_load, liquid_transfer or pipette_tip_attach",
    )
    parser.add_argument("--n", type=int, default=10, help="successful demonstrations the folder should hold")
    parser.add_argument("--out", required=True, help="folder for the episode logs (created; existing demos count)")
    parser.add_argument("--seed", type=int, default=0, help="first episode seed; failed attempts move to the next")
    parser.add_argument(
        "--noise", type=float, default=DEFAULT_NOISE, help="std of the expert's action noise, normalised units"
    )
    parser.add_argument(
        "--proposals",
        choices=PROPOSAL_MODES,
        default="noisy",
        help="proposal masks on every frame: 'noisy' (default) imitates an offline proposal generator "
        "(dilated, shifted, dropped and spurious regions), 'exact' uses the segmentation masks, 'none' skips them",
    )
    parser.add_argument("--image-size", type=int, default=128, help="camera image side, pixels (the prior's)")
    parser.add_argument("--patch-size", type=int, default=16, help="proposal-mask patch side, pixels (the prior's)")
    parser.add_argument(
        "--randomize-range", type=float, default=0.03, help="half-width of the object perturbation, m (paper: 0.03)"
    )
    parser.add_argument("--max-steps", type=int, default=None, help="episode length limit (default: the task's)")
    parser.set_defaults(handler=run)


def run(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    from console.run.demos import existing_demos, record_demos

    already = min(len(existing_demos(args.out, args.task)), args.n)
    with tqdm(total=args.n, initial=already, desc=f"demos {args.task}", unit="demo") as bar:

        def progress(recorded: int, discarded: int) -> None:
            bar.update(already + recorded - bar.n)
            bar.set_postfix(discarded=discarded)

        recording = record_demos(
            args.task,
            args.n,
            args.out,
            seed=args.seed,
            noise=args.noise,
            proposals=args.proposals,
            progress=progress,
            image_size=args.image_size,
            patch_size=args.patch_size,
            randomize_range=args.randomize_range,
            max_steps=args.max_steps,
        )
    print(
        f"{args.out}: {len(recording.paths)} demonstrations of {args.task} "
        f"({recording.recorded} recorded now, {recording.discarded} failed expert attempts discarded)"
    )
    return 0
