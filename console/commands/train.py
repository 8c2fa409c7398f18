"""`graft train`: online adaptation of the prior on a sim task, headless, with the simulated human."""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

from console.commands.run_backbone import add_run_backbone_arguments, checked_run_backbone
from console.commands.run_scale import add_scale_arguments, check_scale
from graft_core.config import METHODS
from graft_core.recipes import DEFAULT_RECIPE, RECIPES


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser("train", help="adapt the pretrained prior online on a sim task (headless)")
    parser.add_argument("--task", default=None, help="sim task (default: centrifuge_tube_load)")
    parser.add_argument("--method", choices=sorted(METHODS), default="graft")
    parser.add_argument(
        "--recipe",
        choices=sorted(RECIPES),
        default=DEFAULT_RECIPE,
        help="the RL recipe: stable (critic warm-up, ranking gate, bounded Q pull) or paper (eq. actor_objective)",
    )
    budget = parser.add_argument_group("budget (at least one, unless resuming)")
    budget.add_argument("--budget-steps", type=int, default=None, help="env steps (27000 = 45 min at 10 Hz)")
    budget.add_argument("--budget-minutes", type=float, default=None, help="wall-clock minutes of this run")
    parser.add_argument("--run-dir", type=Path, default=None, help="run folder (default: runs/<task>-<method>-s<seed>)")
    parser.add_argument("--resume", type=Path, default=None, metavar="RUN", help="continue the run in this folder")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--demos", type=Path, default=None, help="folder of MCAP demonstrations (default: record them)")
    parser.add_argument("--num-demos", type=int, default=10, help="demonstrations the run uses (the paper: 10)")
    parser.add_argument("--prior", type=Path, default=None, help="prior checkpoint folder (default: the shipped prior)")
    parser.add_argument("--updates-per-step", type=float, default=None, help="learner updates per env step (pacing)")
    parser.add_argument("--no-human", action="store_true", help="no simulated human interventions")
    parser.add_argument("--learner-threads", type=int, default=1, help="torch threads of the learner thread")
    parser.add_argument(
        "--realtime-hz", type=float, default=None, help="hold the control loop to at most this rate (the bench: 80)"
    )
    parser.add_argument(
        "--catch-up-s",
        type=float,
        default=0.0,
        help="with --realtime-hz, seconds of lost time the loop may make up by stepping back to back "
        "(the bench: 1; 0: every step at least a period after the last, as on a robot)",
    )
    add_run_backbone_arguments(parser)
    add_scale_arguments(parser)
    parser.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="SECTION.KEY=VALUE",
        help="change one run setting, e.g. learner.lambda_q=0.1 or replay.takeover_ends_attempt=true (repeatable)",
    )
    parser.set_defaults(handler=run)


def parse_overrides(items: list[str], command: str = "graft train") -> dict:
    """["learner.lambda_q=0.1", "model.critic.hidden=512", ...] -> the nested overrides
    {"learner": {"lambda_q": 0.1}, "model": {"critic": {"hidden": 512}}}, checked against the run config.
    A value is read as JSON where it parses (numbers, true/false, null, lists), else as a string."""
    from graft_core.overrides import nested

    dotted = {}
    for item in items:
        name, sep, text = item.partition("=")
        if not sep or not name:
            raise SystemExit(f"{command}: --set wants NAME=VALUE (NAME as SECTION.KEY, any depth), got {item!r}")
        try:
            dotted[name] = json.loads(text)
        except json.JSONDecodeError:
            dotted[name] = text
    try:
        overrides = nested(dotted)
    except ValueError as err:
        raise SystemExit(f"{command}: {err}") from None
    return checked_overrides(overrides, command)


def checked_overrides(overrides: dict, command: str = "graft train") -> dict:
    """`overrides` as the run config takes them (ints widened to floats where a float is wanted); an unknown
    setting, a value of the wrong type or outside a setting's choices ends the command, naming it."""
    from console.run.factory import RunSpec, run_config_for
    from graft_core.overrides import checked_overrides as checked

    try:
        checked_values = checked(run_config_for(RunSpec()), overrides)
        run_config_for(RunSpec(overrides=checked_values))  # the rules a run adds (the prior fixes the model)
    except ValueError as err:
        raise SystemExit(f"{command}: {err}") from None
    return checked_values


# Flags that define a run, with their defaults: a resumed run takes these from its run.json, so giving one is refused.
RUN_DEFINING = {
    "task": None,
    "method": "graft",
    "recipe": DEFAULT_RECIPE,
    "seed": 0,
    "demos": None,
    "num_demos": 10,
    "prior": None,
    "updates_per_step": None,
    "no_human": False,
    "learner_threads": 1,
    "realtime_hz": None,
    "catch_up_s": 0.0,
    "set": [],
    "run_dir": None,
    "backbone": None,
    "backbone_path": None,
    "device": "cpu",
}


def run(args: argparse.Namespace) -> int:
    from console.run.factory import DEFAULT_TASK, RunSpec
    from console.run.training import Budget, open_run, train
    from graft_core.checkpoint import DEFAULT_PRIOR_DIR

    if args.realtime_hz is not None and args.realtime_hz <= 0:
        raise SystemExit(f"graft train: --realtime-hz must be above 0, got {args.realtime_hz}")
    if args.catch_up_s < 0:
        raise SystemExit(f"graft train: --catch-up-s must be 0 or more, got {args.catch_up_s}")
    if args.catch_up_s > 0 and args.realtime_hz is None:
        raise SystemExit("graft train: --catch-up-s paces a held loop; give --realtime-hz with it")
    check_scale(args, "graft train")
    if args.resume is not None:
        if args.backend == "ray":
            raise SystemExit("graft train: a Ray run goes on when the same command is given again, not by --resume")
        given = [
            f"--{name.replace('_', '-')}" for name, default in RUN_DEFINING.items() if getattr(args, name) != default
        ]
        if given:
            raise SystemExit(f"graft train: a resumed run keeps its own settings; drop {', '.join(given)}")
        # A budget given on resume replaces the run's (to extend a finished run, say); otherwise it keeps its own.
        new_budget = None
        if args.budget_steps is not None or args.budget_minutes is not None:
            new_budget = Budget(args.budget_steps, args.budget_minutes)
        run_, budget = open_run(args.resume, budget=new_budget)
    else:
        if args.budget_steps is None and args.budget_minutes is None:
            raise SystemExit("graft train: give --budget-steps and/or --budget-minutes (or --resume RUN)")
        task = args.task or DEFAULT_TASK
        spec_kwargs = {
            "task": task,
            "method": args.method,
            "recipe": args.recipe,
            "seed": args.seed,
            "simulated_human": not args.no_human,
            "updates_per_env_step": args.updates_per_step,
            "learner_threads": args.learner_threads,
            "num_demos": args.num_demos,
            "realtime_hz": args.realtime_hz,
            "catch_up_s": args.catch_up_s,
            "overrides": parse_overrides(args.set),
        }
        if args.demos is not None:
            spec_kwargs["demos_dir"] = str(args.demos)
        if args.prior is not None:
            spec_kwargs["prior_dir"] = str(args.prior)
        spec_kwargs.update(checked_run_backbone(args, spec_kwargs.get("prior_dir", DEFAULT_PRIOR_DIR), "graft train"))
        run_dir = args.run_dir or Path("runs") / f"{task}-{args.method}-s{args.seed}"
        if args.backend == "ray":
            return _train_on_ray(args, RunSpec(**spec_kwargs), run_dir)
        run_, budget = open_run(run_dir, RunSpec(**spec_kwargs), Budget(args.budget_steps, args.budget_minutes))
    start = time.monotonic()
    rows = train(run_, budget)
    metrics = run_.runtime.metrics.rolling()
    print(
        f"{len(rows)} episodes in {time.monotonic() - start:.0f} s; rolling success {metrics['rolling_success']:.2f}, "
        f"intervention rate {metrics['intervention_rate']:.2f}; logs in {run_.run_dir}"
    )
    return 0


def _train_on_ray(args: argparse.Namespace, spec, run_dir: Path) -> int:
    from console.run.ray_backend import train_on_ray

    if args.budget_steps is None:
        raise SystemExit("graft train: --backend ray takes its budget in env steps (--budget-steps)")
    start = time.monotonic()

    def progress(learner: dict, outcomes: dict, _actors) -> None:
        iteration, episodes = int(learner.get("iteration", 0)), int(learner.get("episodes", 0))
        print(f"learner iteration {iteration}, {episodes} episodes in replay", flush=True)

    figures = train_on_ray(spec, run_dir, args.budget_steps, args.workers, args.address, on_progress=progress)
    for worker in figures["workers"]:
        print(
            f"worker {worker['worker']}: "
            + (worker.get("died") or f"{worker['episodes']} episodes, {worker['env_steps']} steps")
        )
    learner = figures["learner"]
    print(
        f"{int(learner.get('episodes', 0))} episodes from {args.workers} workers in {time.monotonic() - start:.0f} s; "
        f"{int(learner.get('iteration', 0))} learner updates; logs in {run_dir}/workers"
    )
    return 0
