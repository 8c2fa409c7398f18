"""`graft bench grounding`: what a person watching a console run sees change, reading by reading.

Starts the run `make console` starts (the console's run manager with its defaults: the shipped prior,
its default task, `graft`, the `stable` recipe, the loop at 10 Hz in real time waiting for the learner
below the console's updates per env step, the learner in its own process, no simulated human), and every
`--every` seconds reads what the console's status shows: the share of each view's attention inside the task's
proposal regions over the chunks sampled since the last reading (`console.live.grounding_meter`), beside the
share of the view those regions cover; and the episodes finished since the last reading, with their
autonomous successes (no person or simulated human stepped in).
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

from console.commands.bench import write_figures


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--task", default=None, help="sim task (default: the console's)")
    parser.add_argument("--method", default="graft", help="method preset")
    parser.add_argument("--minutes", type=float, default=10.0, help="how long the run goes on (real time)")
    parser.add_argument("--every", type=float, default=60.0, help="seconds between readings")
    parser.add_argument(
        "--updates-per-step",
        type=float,
        default=None,
        metavar="RATIO",
        help="as `graft console --updates-per-step` (default the console's; 0: the learner runs free)",
    )
    parser.add_argument("--simulated-human", action="store_true", help="the scripted expert steps in, as in Table 1")
    parser.add_argument("--out", type=Path, default=None, help="also write the readings to this JSON file")


def _reading(manager, since: int, started: float, episodes_since: int = 0) -> tuple[dict, int]:
    """The chunks measured since chunk `since` (each view's mean share and chance) and the episodes finished
    since episode row `episodes_since`; and the new chunk count."""
    from console.live.grounding_meter import mean_by_view

    chunks = list(manager.grounding.chunks)
    # The meter keeps a bounded history; readings count from what it still holds.
    new = chunks[min(since, len(chunks)) :]
    episodes = manager.history()[episodes_since:]
    runtime = manager.run.runtime
    learner = runtime.learner.stats()
    pacing = runtime.pacing()
    row = {
        "minutes": (time.monotonic() - started) / 60,
        "learner_updates": int(learner.get("iteration", 0)),
        "policy_version": runtime.actor.policy_version,
        "episodes": runtime.episode_index,
        "env_steps": runtime.env_steps,
        "new_episodes": len(episodes),
        "autonomous_successes": sum(bool(e.get("autonomous_success")) for e in episodes),
        "intervened": sum(bool(e.get("intervened")) for e in episodes),
        "sim_waited_share": None if pacing is None else pacing["held_share"],
        "chunks": len(new),
        **mean_by_view(new, list(manager.run.config.model.prefix.views)),
    }
    return row, len(chunks)


def run(args: argparse.Namespace) -> int:
    from console.commands.console_cmd import console_pacing
    from console.live.run_manager import ManagerConfig, RunManager, StartRequest
    from console.run.factory import DEFAULT_TASK

    if args.minutes <= 0 or args.every <= 0:
        raise SystemExit("graft bench grounding: --minutes and --every must be above 0")
    pacing = console_pacing(args.updates_per_step, "local")
    task = args.task or DEFAULT_TASK
    scratch = Path(tempfile.mkdtemp(prefix="graft-bench-grounding-"))
    manager = RunManager(ManagerConfig(runs_dir=scratch / "runs", updates_per_env_step=pacing))
    manager.start(
        StartRequest(
            task=task,
            method=args.method,
            budget_minutes=args.minutes + 5,
            simulated_human=args.simulated_human,
        )
    )
    while manager.state == "starting":
        time.sleep(0.2)
    if manager.state != "running":
        raise SystemExit(f"graft bench grounding: the run did not start: {manager.error}")
    rows, seen, episodes_seen, started = [], 0, 0, time.monotonic()
    try:
        while time.monotonic() - started < args.minutes * 60:
            time.sleep(min(args.every, args.minutes * 60 - (time.monotonic() - started)))
            row, seen = _reading(manager, seen, started, episodes_seen)
            episodes_seen += row["new_episodes"]
            rows.append(row)
            views = " · ".join(
                f"{v} {row[v]['share']:.1%} (even {row[v]['chance']:.1%})" for v in ("side", "wrist") if v in row
            )
            print(
                f"{row['minutes']:5.1f} min  updates {row['learner_updates']:5d}  version {row['policy_version']:4d}"
                f"  episodes {row['new_episodes']:3d} ({row['autonomous_successes']} alone)"
                f"  chunks {row['chunks']:3d}  {views}",
                flush=True,
            )
    finally:
        manager.stop(wait=60)
    figures = {"task": task, "method": args.method, "minutes": args.minutes, "updates_per_env_step": pacing}
    write_figures(args.out, {**figures, "simulated_human": args.simulated_human, "readings": rows})
    return 0
