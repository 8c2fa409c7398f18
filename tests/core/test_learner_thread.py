"""The learner thread serves checkpoint snapshots between iterations, never making the caller wait on one."""

from __future__ import annotations

import threading
import time

from graft_core.learner import LearnerStats
from graft_core.runtime.learner_thread import LearnerThread


class SlowLearner:
    """Stands in for Learner: each iteration holds its lock for `seconds`, as a long RL-FM update does."""

    def __init__(self, seconds: float) -> None:
        self.seconds, self.iteration = seconds, 0
        self._lock = threading.Lock()

    def ready(self) -> bool:
        return True

    def step(self) -> LearnerStats:
        with self._lock:
            time.sleep(self.seconds)
            self.iteration += 1
            return LearnerStats(self.iteration, self.seconds)

    def state_dict(self) -> dict:
        with self._lock:
            return {"iteration": self.iteration}


def test_snapshot_returns_at_once_and_is_served_between_iterations():
    learner = SlowLearner(0.3)
    thread = LearnerThread(learner)
    thread.start()
    try:
        time.sleep(0.05)  # an iteration is under way
        got: list[tuple[dict, str]] = []
        start = time.perf_counter()
        thread.snapshot(lambda state: got.append((state, threading.current_thread().name)))
        assert time.perf_counter() - start < 0.1  # the caller did not wait out the iteration
        deadline = time.monotonic() + 5.0
        while not got and time.monotonic() < deadline:
            time.sleep(0.01)
        assert got and got[0][1] == "graft-learner"
        assert got[0][0]["iteration"] >= 1  # taken after the running iteration finished
    finally:
        thread.stop()


def test_snapshot_without_a_running_thread_is_served_by_the_caller():
    learner = SlowLearner(0.0)
    thread = LearnerThread(learner)
    got: list[str] = []
    thread.snapshot(lambda state: got.append(threading.current_thread().name))
    assert got == [threading.current_thread().name]


def test_requests_pending_at_stop_are_still_served():
    learner = SlowLearner(0.2)
    thread = LearnerThread(learner)
    thread.start()
    time.sleep(0.05)
    got: list[dict] = []
    thread.snapshot(got.append)
    thread.stop()
    assert len(got) == 1
