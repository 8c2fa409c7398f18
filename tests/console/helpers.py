"""Shared set-up of the console tests: a tiny random-weight prior and a manager whose episodes last seconds."""

from __future__ import annotations

import sys
import threading
import time
from pathlib import Path

from console.live.live_env import LiveEnv
from console.live.run_manager import ManagerConfig, RunManager
from graft_core.checkpoint import PriorModel, save_prior
from tests.tiny_config import tiny_run_config

LOOPBACK = "http://127.0.0.1:8000"  # the address a local browser uses; TestClient's default host is refused

EPISODE_STEPS = 25
# Learning starts after two short episodes, publishes often and runs the grounding update every other iteration.
OVERRIDES = {
    "replay": {"batch_size": 8, "min_online_windows": 10},
    "learner": {"publish_period": 2},
    "grounding": {"period": 2},
}


def tiny_prior(directory: Path) -> Path:
    if not (directory / "config.json").is_file():
        save_prior(directory, PriorModel(tiny_run_config().model))
    return directory


def tiny_manager(
    root: Path,
    realtime_hz: float = 10.0,
    max_episode_steps: int = EPISODE_STEPS,
    learner: str = "process",
    updates_per_env_step: float | None = None,
) -> RunManager:
    """`learner` "thread" keeps the learner in this process, for tests that look into its replay."""
    prior = tiny_prior(root / "prior")
    return RunManager(
        ManagerConfig(
            runs_dir=root / "runs",
            prior_dir=str(prior),
            num_demos=2,
            realtime_hz=realtime_hz,
            max_episode_steps=max_episode_steps,
            overrides=OVERRIDES,
            learner=learner,
            updates_per_env_step=updates_per_env_step,
        )
    )


def wait_for(predicate, timeout: float = 60.0, period: float = 0.05):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        value = predicate()
        if value:
            return value
        time.sleep(period)
    raise TimeoutError("condition not met in time")


def wait_running(manager: RunManager, timeout: float = 120.0) -> None:
    wait_for(lambda: manager.state in ("running", "failed") and manager.frame is not None, timeout)
    assert manager.state == "running", manager.error


def blocked_in_hold(thread: threading.Thread | None) -> bool:
    """Whether `thread` is waiting inside `LiveEnv.hold()` right now (not just passing through it)."""
    frame = sys._current_frames().get(thread.ident) if thread is not None and thread.is_alive() else None
    if frame is None or frame.f_code.co_name != "wait":  # innermost: an Event/Condition wait
        return False
    while frame is not None:
        if frame.f_code is LiveEnv.hold.__code__:
            return True
        frame = frame.f_back
    return False
