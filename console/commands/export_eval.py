"""`graft export` (a run's deployable policy), `graft eval` (a frozen policy on a sim task),
`graft open-loop` (a policy's chunks against the scripted expert's) and `graft state-probe` (what the
state alone predicts of demonstrated chunks)."""

from __future__ import annotations

import argparse
import dataclasses
import json
from pathlib import Path


def register(subparsers: argparse._SubParsersAction) -> None:
    export = subparsers.add_parser("export", help="write a run's deployable policy (no critics, no masks)")
    export.add_argument("run", type=Path, help="run folder (with run.json and checkpoints/learner.pt)")
    export.add_argument("--out", type=Path, required=True, help="folder to write the policy to")
    export.set_defaults(handler=run_export)

    evaluate = subparsers.add_parser("eval", help="evaluate an exported policy (or the prior) on a sim task")
    evaluate.add_argument("policy", type=Path, help="exported policy folder, or a prior folder with --method")
    evaluate.add_argument("--task", required=True)
    evaluate.add_argument("--episodes", type=int, default=50)
    evaluate.add_argument("--method", default=None, help="when POLICY is a prior: which method's policy to build")
    evaluate.add_argument("--seed", type=int, default=1_000_000, help="first evaluation seed (training uses others)")
    evaluate.add_argument("--out", type=Path, default=None, help="also write the result as JSON")
    evaluate.add_argument(
        "--execute-steps", type=int, default=None, help="actions run per chunk before replanning (default: the task's)"
    )
    evaluate.add_argument("--threads", type=int, default=None, help="torch threads for the policy (default: torch's)")
    evaluate.set_defaults(handler=run_eval)

    fit = subparsers.add_parser("open-loop", help="a policy's chunks against the scripted expert's, per action dim")
    fit.add_argument("policy", type=Path, help="exported policy folder, or a prior folder with --method")
    fit.add_argument("--task", required=True)
    fit.add_argument("--episodes", type=int, default=5, help="expert episodes to query the policy along")
    fit.add_argument("--method", default=None, help="when POLICY is a prior: which method's policy to build")
    fit.add_argument("--seed", type=int, default=1_000_000, help="first episode seed")
    fit.add_argument("--randomize-range", type=float, default=0.03, help="object perturbation half-width, m")
    fit.set_defaults(handler=run_open_loop)

    probe = subparsers.add_parser("state-probe", help="how well the state alone predicts demonstrated chunks")
    probe.add_argument("demos", type=Path, help="a folder of demonstration episode logs")
    probe.add_argument("--steps", type=int, default=3000, help="MLP training steps")
    probe.add_argument("--seed", type=int, default=0)
    probe.set_defaults(handler=run_state_probe)


def run_export(args: argparse.Namespace) -> int:
    from console.run.training import trained_policy
    from graft_core.deploy import export_policy

    policy, spec, iteration = trained_policy(args.run)
    meta = {"run": str(args.run), "learner_iteration": iteration, **dataclasses.asdict(spec)}
    export_policy(policy, args.out, meta)
    print(f"exported {spec.method} policy (learner iteration {iteration}) to {args.out}")
    return 0


def policy_argument(path: Path, method: str | None):
    """The policy a command's POLICY argument names: an exported policy folder, or a prior folder built as
    `method`'s policy (graft when not given)."""
    from graft_core.checkpoint import policy_from_prior, read_config
    from graft_core.deploy import load_policy

    if read_config(path).get("kind") == "prior":
        return policy_from_prior(path, method or "graft").eval()
    return load_policy(path)


def run_eval(args: argparse.Namespace) -> int:
    import time

    import torch
    from tqdm import tqdm

    from console.run.evaluation import evaluate

    if args.threads is not None:
        if args.threads < 1:
            raise SystemExit(f"--threads must be at least 1, got {args.threads}")
        torch.set_num_threads(args.threads)
    policy = policy_argument(args.policy, args.method)
    bar = tqdm(total=args.episodes, unit="episode")

    def progress(done: int, result) -> None:
        bar.update(1)
        bar.set_postfix(success=f"{result.successes}/{done}")

    start = time.perf_counter()
    result = evaluate(policy, args.task, args.episodes, args.seed, progress, args.execute_steps)
    wall_s = time.perf_counter() - start
    bar.close()
    print(f"{args.task}: {result.successes}/{result.episodes} successes ({100 * result.success_rate:.1f}%)")
    print(f"evaluated in {wall_s:.1f} s on {torch.get_num_threads()} torch threads ({sum(result.lengths)} steps)")
    print(f"failure modes: {result.failure_modes}")
    for view, share in result.grounding.items():
        print(f"grounding {view}: {share:.3f} of attention inside proposals (chance {result.chance[view]:.3f})")
    if args.out is not None:
        args.out.write_text(
            json.dumps({**dataclasses.asdict(result), "success_rate": result.success_rate, "wall_s": wall_s}, indent=2)
        )
    return 0


def _print_per_action_dim(rows: dict[str, object]) -> None:
    """A header of the action dimensions, then one row per (label, (A,) values)."""
    from console.bench.open_loop import ACTION_NAMES

    print(f"{'':<18}" + "".join(f"{name:>9}" for name in ACTION_NAMES))
    for label, values in rows.items():
        print(f"{label:<18}" + "".join(f"{v:>9.3f}" for v in values))


def run_open_loop(args: argparse.Namespace) -> int:
    from console.bench.open_loop import open_loop_fit

    fit = open_loop_fit(
        policy_argument(args.policy, args.method), args.task, args.episodes, args.seed, args.randomize_range
    )
    mm = 1000 * args.randomize_range
    print(f"{args.task}: {fit.queries} chunks along {fit.episodes} expert episodes (objects within +-{mm:g} mm)")
    _print_per_action_dim({"rms error": fit.rms_error, "expert mean |a|": fit.mean_abs_action})
    return 0


def run_state_probe(args: argparse.Namespace) -> int:
    from console.bench.state_probe import state_probe
    from graft_core.episode_log import load_episodes

    records, errors = load_episodes(args.demos)
    for error in errors:
        print(f"skipped: {error}")
    try:
        result = state_probe([r for r in records if r.is_demonstration], steps=args.steps, seed=args.seed)
    except ValueError as err:
        raise SystemExit(f"graft state-probe: {args.demos}: {err}") from None
    print(f"{args.demos}: state-only MLP, {result.train_windows} windows to train, {result.held_out_windows} held out")
    _print_per_action_dim({"held-out rms": result.rms_error})
    return 0
