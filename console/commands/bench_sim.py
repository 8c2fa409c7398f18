"""`graft bench sim`: control steps/s of the lab tasks with both camera views rendered, and the mask cost."""

from __future__ import annotations

import argparse
import json
import time

# Steps an online run of the paper's budget simulates: 45 minutes at 10 Hz.
RUN_STEPS = 27_000


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--task", default="all", help="task name, or 'all' (default) for every task")
    parser.add_argument("--steps", type=int, default=300, help="control steps timed per task and setting")
    parser.add_argument("--image-size", type=int, default=128, help="camera image side, pixels")
    parser.add_argument("--mask-frames", type=int, default=50, help="frames timed for the proposal masks")
    parser.add_argument("--out", default=None, help="also write the figures to this JSON file")


def _rollout_rate(env, steps: int, seed: int) -> float:
    """Control steps per second while the (noisy) scripted expert drives the task, resetting as episodes end."""
    import sim

    obs, _ = env.reset(seed=seed)
    expert = sim.make_expert(env, noise=0.2, seed=seed)
    start = time.perf_counter()
    for _ in range(steps):
        obs, _, terminated, truncated, _ = env.step(expert.act(obs))
        if terminated or truncated:
            seed += 1
            obs, _ = env.reset(seed=seed)
    return steps / (time.perf_counter() - start)


def _mask_ms(env, frames: int, noisy: bool) -> float:
    import numpy as np

    rng = np.random.default_rng(0)
    env.reset(seed=0)
    env.proposal_masks(noisy=noisy, rng=rng)  # the first call creates the segmentation renderer
    start = time.perf_counter()
    for _ in range(frames):
        env.proposal_masks(noisy=noisy, rng=rng)
    return (time.perf_counter() - start) / frames * 1e3


def measure(task: str, steps: int, image_size: int, mask_frames: int) -> dict[str, float]:
    import sim

    state_only = sim.make(task, image_size=image_size, render=False)
    rendered = sim.make(task, image_size=image_size)
    _rollout_rate(rendered, 10, seed=0)  # warm up the renderer
    figures = {
        "steps_per_s_no_render": _rollout_rate(state_only, steps, seed=0),
        "steps_per_s_two_views": _rollout_rate(rendered, steps, seed=0),
        "mask_ms_per_frame": _mask_ms(rendered, mask_frames, noisy=False),
        "noisy_mask_ms_per_frame": _mask_ms(rendered, mask_frames, noisy=True),
    }
    figures["ms_per_step_two_views"] = 1e3 / figures["steps_per_s_two_views"]
    figures["minutes_for_27000_steps"] = RUN_STEPS / figures["steps_per_s_two_views"] / 60
    state_only.close()
    rendered.close()
    return figures


def run(args: argparse.Namespace) -> int:
    import sim

    tasks = list(sim.TASKS) if args.task == "all" else [args.task]
    results = {}
    header = (
        f"{'task':<22} {'steps/s no render':>18} {'steps/s 2 views':>16} {'ms/step':>8} "
        f"{'masks ms':>9} {'noisy ms':>9} {'27k steps min':>14}"
    )
    print(f"graft bench sim: {args.steps} control steps per setting, images {args.image_size} px, 10 Hz control")
    print(header)
    print("-" * len(header))
    for task in tasks:
        figures = measure(task, args.steps, args.image_size, args.mask_frames)
        results[task] = figures
        print(
            f"{task:<22} {figures['steps_per_s_no_render']:>18.1f} {figures['steps_per_s_two_views']:>16.1f} "
            f"{figures['ms_per_step_two_views']:>8.2f} {figures['mask_ms_per_frame']:>9.2f} "
            f"{figures['noisy_mask_ms_per_frame']:>9.2f} {figures['minutes_for_27000_steps']:>14.2f}"
        )
    if args.out:
        payload = {"steps": args.steps, "image_size": args.image_size, "tasks": results}
        with open(args.out, "w") as handle:
            json.dump(payload, handle, indent=2)
        print(f"wrote {args.out}")
    return 0
