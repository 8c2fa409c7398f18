"""`graft console`: the FastAPI app and the viser view in one process, one run manager, URLs printed at start."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from console.commands.run_backbone import add_run_backbone_arguments, checked_run_backbone
from console.commands.run_scale import add_scale_arguments, check_scale

# The learner's share of the console's runs. On the Petri dish, stable lifted the prior at 0.25 learner updates
# per env step and not at the 0.055 a free-running CPU learner makes beside the sim (docs/adaptation.md). Where
# the learner is slower than that, the sim waits for it (the robot moves slower than real time); a faster one
# never waits.
CONSOLE_UPDATES_PER_ENV_STEP = 0.25


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "console",
        help="open the lab console (dashboard, 3D view, interventions, masks, episode logs)",
        description="Serve the console: web pages and API on --port, the 3D view (viser) on --viser-port.",
    )
    parser.add_argument("--host", default="127.0.0.1", help="address of the web pages and API (default loopback)")
    parser.add_argument("--port", type=int, default=8000, help="web pages and API port")
    parser.add_argument("--viser-port", type=int, default=8080, help="3D view port (always bound to 127.0.0.1)")
    parser.add_argument("--runs-dir", default="runs", help="folder that holds the runs")
    parser.add_argument("--prior-dir", default=None, help="pretrained prior checkpoint (default: the embedded one)")
    parser.add_argument("--demos-dir", default=None, help="shared MCAP demonstrations (default: recorded per run)")
    parser.add_argument("--num-demos", type=int, default=10, help="demonstrations per run")
    parser.add_argument("--max-episode-steps", type=int, default=None, help="episode length (default: the task's)")
    parser.add_argument("--overrides", default="{}", help='run settings as JSON, e.g. {"replay": {"batch_size": 32}}')
    parser.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="SECTION.KEY=VALUE",
        help="one run setting for every run this console starts, as `graft train --set` (e.g. learner.lambda_q=0)",
    )
    parser.add_argument(
        "--updates-per-step",
        type=float,
        default=None,
        metavar="RATIO",
        help=f"the sim waits whenever the learner has made fewer updates per env step than this (default "
        f"{CONSOLE_UPDATES_PER_ENV_STEP:g}; 0: never wait, the learner runs free; one worker only)",
    )
    add_run_backbone_arguments(parser)
    add_scale_arguments(parser)
    parser.add_argument("--token", default=None, help="access token when serving other hosts (default: generated)")
    parser.add_argument("--start", action="store_true", help="start a run on the default task right away")
    parser.add_argument("--simulated-human", action="store_true", help="with --start: the scripted expert steps in")
    parser.set_defaults(handler=run)


def run(args: argparse.Namespace) -> int:
    import uvicorn

    from console.live.run_manager import ManagerConfig, RunManager, StartRequest
    from console.server.app import create_app
    from console.server.settings import ServerSettings, is_loopback
    from graft_core.checkpoint import DEFAULT_PRIOR_DIR

    check_scale(args, "graft console")
    updates_per_env_step = console_pacing(args.updates_per_step, args.backend)
    overrides = run_settings(args.overrides, args.set)
    prior_dir = args.prior_dir or str(DEFAULT_PRIOR_DIR)
    config = ManagerConfig(
        runs_dir=Path(args.runs_dir),
        prior_dir=prior_dir,
        **checked_run_backbone(args, prior_dir, "graft console"),
        demos_dir=args.demos_dir,
        num_demos=args.num_demos,
        max_episode_steps=args.max_episode_steps,
        updates_per_env_step=updates_per_env_step,
        overrides=overrides,
        backend=args.backend,
        workers=args.workers,
        ray_address=args.address,
    )
    settings = ServerSettings.for_host(args.host, args.port, args.viser_port, args.token)
    manager = RunManager(config)
    app = create_app(manager, settings)
    shown = "127.0.0.1" if is_loopback(args.host) else args.host
    suffix = f"?token={settings.token}" if settings.token else ""
    print(f"GRAFT console: dashboard  http://{shown}:{args.port}/{suffix}")
    print(f"               3D view    http://127.0.0.1:{args.viser_port}/")
    print(f"               API schema http://{shown}:{args.port}/docs")
    if settings.token:
        print(f"               token      {settings.token}  (every data and control route needs it)")
        print(
            f"               the 3D view stays on 127.0.0.1: reach it with ssh -L {args.viser_port}:127.0.0.1:"
            f"{args.viser_port} <this machine>"
        )
    if not Path(config.prior_dir, "config.json").is_file():
        print(f"note: no pretrained prior at {config.prior_dir}; run `graft pretrain` before starting a run")
    elif args.start:
        manager.start(StartRequest(simulated_human=args.simulated_human))
    uvicorn.run(app, host=args.host, port=args.port, log_level="warning")
    return 0


def console_pacing(ratio: float | None, backend: str) -> float | None:
    """--updates-per-step as the run manager takes it: None where the learner runs free."""
    if ratio is not None and (ratio != ratio or ratio < 0):  # NaN or negative
        raise SystemExit(f"graft console: --updates-per-step must be 0 or more, got {ratio}")
    if backend == "ray":
        # Several workers share one learner: one worker's steps do not measure its share.
        if ratio:
            raise SystemExit("graft console: --updates-per-step paces one worker's learner; with --backend ray use 0")
        return None
    if ratio is None:
        return CONSOLE_UPDATES_PER_ENV_STEP
    return ratio or None


def run_settings(overrides_json: str, items: list[str]) -> dict[str, dict]:
    """--overrides JSON merged with --set items (these win), checked before anything is served."""
    from console.commands.train import checked_overrides, parse_overrides

    try:
        overrides = json.loads(overrides_json)
    except json.JSONDecodeError as err:
        raise SystemExit(f"graft console: --overrides is not JSON ({err})") from None
    from graft_core.overrides import merged

    overrides = checked_overrides(overrides, "graft console")
    return merged(overrides, parse_overrides(items, "graft console"))
