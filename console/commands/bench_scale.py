"""`graft bench scale --workers 1 2`: env steps/s and learner updates/s against the number of Ray env workers.

Each setting is a fresh run on a loopback Ray node: N env workers (the sim as fast as it steps, the
simulated human on) feed one learner actor until every worker has spent `--steps-per-worker`. The
figures are measured from the moment learning starts, so Ray's and the workers' start-up is left out.
On a two-core machine every worker and the learner share the same two cores: the figures say what the
boundary costs and where it saturates, not what a cluster would reach.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

MIN_WINDOW_S = 5.0  # a shorter window than this says nothing


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--workers", type=int, nargs="+", default=[1, 2])
    parser.add_argument("--task", default="centrifuge_tube_load")
    parser.add_argument("--method", default="rl-cp")
    parser.add_argument("--steps-per-worker", type=int, default=4_000)
    parser.add_argument("--demos", type=Path, default=None, help="demonstrations folder (default: record 10 once)")
    parser.add_argument("--address", default=None, help="a Ray cluster to run on (default: a loopback node)")
    parser.add_argument("--out", type=Path, default=None, help="write the figures as JSON")


def measure(args: argparse.Namespace, workers: int, demos: Path) -> dict:
    from console.run.factory import RunSpec
    from console.run.ray_backend import train_on_ray

    scratch = Path(tempfile.mkdtemp(prefix=f"graft-bench-scale-{workers}-"))
    spec = RunSpec(task=args.task, method=args.method, demos_dir=str(demos))
    marks: dict = {}

    def progress(learner: dict, outcomes: dict, actors) -> None:
        import ray

        now = time.monotonic()
        if "t0" not in marks and learner.get("iteration", 0) >= 1:
            steps = sum(p["env_steps"] for p in ray.get([a.progress.remote() for a in actors]))
            marks.update(t0=now, steps0=steps, iteration0=learner["iteration"])
        if "t0" in marks and not outcomes:  # every worker still running: the window where all N feed the learner
            steps = sum(p["env_steps"] for p in ray.get([a.progress.remote() for a in actors]))
            marks.update(t1=now, steps1=steps, iteration1=learner["iteration"])

    start = time.monotonic()
    figures = train_on_ray(spec, scratch, args.steps_per_worker * workers, workers, args.address, on_progress=progress)
    window = marks.get("t1", 0.0) - marks.get("t0", 0.0)
    if window < MIN_WINDOW_S:
        raise RuntimeError(f"every worker fed the learner for only {window:.1f} s: give more --steps-per-worker")
    return {
        "workers": workers,
        "window_s": window,
        "env_steps_per_s": (marks["steps1"] - marks["steps0"]) / window,
        "learner_updates_per_s": (marks["iteration1"] - marks["iteration0"]) / window,
        "wall_s": time.monotonic() - start,
        "episodes": figures["learner"].get("episodes"),
    }


def run(args: argparse.Namespace) -> int:
    try:
        import ray  # noqa: F401
    except ImportError:
        raise SystemExit("graft bench scale needs Ray: pip install -e '.[ray]'") from None
    from console.commands.bench import write_figures
    from console.run.demos import record_demos
    from console.run.factory import RunSpec, run_config_for

    demos = args.demos
    if demos is None:
        demos = Path(tempfile.mkdtemp(prefix="graft-bench-scale-demos-"))
        prefix = run_config_for(RunSpec()).model.prefix
        record_demos(args.task, 10, demos, seed=10_000, image_size=prefix.image_size, patch_size=prefix.patch_size)
    rows = [measure(args, n, demos) for n in args.workers]
    print(f"graft bench scale: {args.task}, {args.method}, Ray on a loopback node, the learner as one actor")
    print(f"{'workers':>8} {'env steps/s':>12} {'learner updates/s':>18} {'window (s)':>11}")
    for row in rows:
        print(
            f"{row['workers']:>8} {row['env_steps_per_s']:>12.1f} {row['learner_updates_per_s']:>18.2f} "
            f"{row['window_s']:>11.0f}"
        )
    write_figures(args.out, {"task": args.task, "method": args.method, "rows": rows})
    return 0
