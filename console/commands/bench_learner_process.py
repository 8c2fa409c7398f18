"""`graft bench learner-process`: the learner beside a 10 Hz control loop, in its own process or in a thread.

A headless run on a sim task (the shipped prior, the simulated human, the loop held at a robot's 10 Hz)
runs for `--seconds` once learning has started and the learner's prefix cache holds 95 % of replay's
frames (its steady state: each later frame is computed once, as it arrives). The command prints the
loop's rate and p99 step period, the learner's updates/s beside it, and the same learner update measured
alone afterwards in this process (built from the run's own logs, its cache filled first), so the ratio
says how much of its own speed the learner keeps beside the loop (target: at least 90 %). With the process
learner it also prints the boundary's costs: weight publication (the learner's publish -> the actor's
side holds it), episode shipping (packing a finished episode into shared memory and queueing it, done by
a shipper thread: the loop itself only enqueues the record) and, after the measured window, one kill -9
of the learner and the seconds until a restarted one is learning again.
"""

from __future__ import annotations

import argparse
import os
import signal
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

TARGET_RATIO = 0.9
TARGET_HZ = 10.0
TARGET_P99_MS = 120.0


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--task", default="centrifuge_tube_load")
    parser.add_argument("--method", default="graft")
    parser.add_argument("--learner", choices=("process", "thread"), default="process")
    parser.add_argument("--seconds", type=float, default=60.0, help="measured window once learning has started")
    parser.add_argument("--standalone-steps", type=int, default=30, help="timed learner steps alone afterwards")
    parser.add_argument("--demos", type=Path, default=None, help="demonstrations folder (default: record 10)")
    parser.add_argument("--prior", type=Path, default=None)
    parser.add_argument("--no-kill", action="store_true", help="skip the kill -9 and restart measurement")
    parser.add_argument(
        "--warm-timeout", type=float, default=300.0, help="at most this long waiting for the learner's cache to warm"
    )
    parser.add_argument("--out", type=Path, default=None, help="write the figures as JSON")


class _TimedEnv:
    """The run's environment with every step's start time kept (the loop's period is their difference)."""

    def __init__(self, env) -> None:
        self.env, self.starts = env, []

    def step(self, action):
        self.starts.append(time.monotonic())
        return self.env.step(action)

    def __getattr__(self, name):
        return getattr(self.env, name)


def _percentile(values, q: float) -> float:
    return float(np.percentile(np.asarray(values, np.float64), q)) if len(values) else float("nan")


def measure(args: argparse.Namespace) -> dict:
    from console.bench.standalone import standalone_updates_per_s, wait_for_warm_cache
    from console.bench.success import machine_summary
    from console.run.factory import RunSpec, build_run
    from graft_core.checkpoint import DEFAULT_PRIOR_DIR

    scratch = Path(tempfile.mkdtemp(prefix="graft-bench-learner-process-"))
    spec = RunSpec(
        task=args.task,
        method=args.method,
        prior_dir=str(args.prior or DEFAULT_PRIOR_DIR),
        demos_dir=None if args.demos is None else str(args.demos),
        realtime_hz=TARGET_HZ,
        learner=args.learner,
    )
    budget_steps = int((args.seconds + 600) * TARGET_HZ)
    run = build_run(spec, scratch / "run", budget_steps=budget_steps)
    runtime, link = run.runtime, run.runtime.learner
    timed = runtime.env = _TimedEnv(run.env)
    loop = threading.Thread(target=runtime.run, kwargs={"max_env_steps": budget_steps}, daemon=True)
    loop.start()
    print(f"waiting for learning to start ({args.learner} learner) ...", flush=True)
    while link.iteration < 3:
        if not loop.is_alive():
            raise RuntimeError(f"the run ended before learning started: {link.error}")
        time.sleep(0.5)
    warm = wait_for_warm_cache(link, args.warm_timeout)
    first_step, iteration0, t0 = len(timed.starts), link.iteration, time.monotonic()
    time.sleep(args.seconds)
    elapsed, updates = time.monotonic() - t0, link.iteration - iteration0
    periods_ms = np.diff(np.asarray(timed.starts[first_step:])) * 1e3
    figures = {
        "task": args.task,
        "method": args.method,
        "learner": args.learner,
        "seconds": elapsed,
        "machine": machine_summary(),
        "control": {
            "rate_hz": float(1e3 / periods_ms.mean()) if periods_ms.size else 0.0,
            "p50_ms": _percentile(periods_ms, 50),
            "p99_ms": _percentile(periods_ms, 99),
        },
        "learner_updates_per_s": updates / elapsed,
        "updates_per_env_step": updates / max(len(periods_ms), 1),
        "cache_warm": warm,
    }
    if args.learner == "process":
        figures["publish_ms"] = {"p50": _percentile(link.publish_ms, 50), "p99": _percentile(link.publish_ms, 99)}
        figures["ship_ms"] = {"p50": _percentile(link.ship_ms, 50), "max": max(link.ship_ms, default=float("nan"))}
        if not args.no_kill:
            killed_at = time.monotonic()
            os.kill(link.pid, signal.SIGKILL)
            while link.restarts == 0:
                time.sleep(0.01)
            noticed = time.monotonic() - killed_at
            before = link.iteration
            while link.iteration <= before and time.monotonic() - killed_at < 600:
                time.sleep(0.05)
            figures["restart"] = {
                "noticed_s": noticed,
                "running_s": link.restart_seconds[0] if link.restart_seconds else float("nan"),
                "learning_again_s": time.monotonic() - killed_at,
                "replay_frames": link.stats().get("replay/frames"),
            }
    runtime.stop()
    loop.join(120)
    print("timing the same update alone ...", flush=True)
    figures["standalone_updates_per_s"] = standalone_updates_per_s(scratch / "run", args.standalone_steps, budget_steps)
    figures["ratio_to_standalone"] = figures["learner_updates_per_s"] / figures["standalone_updates_per_s"]
    figures["episodes"] = runtime.episode_index
    return figures


def run(args: argparse.Namespace) -> int:
    from console.commands.bench import print_figures, write_figures

    figures = measure(args)
    control = figures["control"]
    rows = [
        ("control loop rate (Hz)", control["rate_hz"], f">= {TARGET_HZ:g}"),
        ("control step period p99 (ms)", control["p99_ms"], f"< {TARGET_P99_MS:g}"),
        ("learner updates/s beside the loop", figures["learner_updates_per_s"], ""),
        ("the same update alone (updates/s)", figures["standalone_updates_per_s"], ""),
        ("beside the loop / alone", figures["ratio_to_standalone"], f">= {TARGET_RATIO:g}"),
        ("learner updates per env step", figures["updates_per_env_step"], ""),
    ]
    if "publish_ms" in figures:
        rows += [
            ("weight publication p50 (ms)", figures["publish_ms"]["p50"], ""),
            ("weight publication p99 (ms)", figures["publish_ms"]["p99"], ""),
            ("episode shipping p50 (ms per episode)", figures["ship_ms"]["p50"], ""),
            ("episode shipping max (ms per episode)", figures["ship_ms"]["max"], ""),
        ]
    if "restart" in figures:
        restart = figures["restart"]
        rows += [
            ("kill -9 -> noticed (s)", restart["noticed_s"], "< 1"),
            ("kill -9 -> restarted learner running (s)", restart["running_s"], ""),
            ("kill -9 -> learning again (s)", restart["learning_again_s"], ""),
        ]
    print(
        f"graft bench learner-process: {figures['task']}, {figures['method']}, {figures['learner']} learner, "
        f"{figures['seconds']:.0f} s measured, {figures['episodes']} episodes"
    )
    print_figures(rows, decimals=3, target_width=8)
    write_figures(args.out, figures)
    return 0
