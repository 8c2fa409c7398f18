"""The learner thread serves checkpoint snapshots between iterations, never making the caller wait on one."""

from __future__ import annotations

import threading

from graft_core.learner import LearnerStats
from graft_core.runtime.learner_thread import LearnerThread


class GatedLearner:
    """Stands in for Learner: an iteration holds its lock until the test opens `gate` (a long RL-FM update)."""

    def __init__(self) -> None:
        self.iteration = 0
        self.gate, self.in_step = threading.Event(), threading.Event()
        self._lock = threading.Lock()

    def ready(self) -> bool:
        return True

    def step(self) -> LearnerStats:
        with self._lock:
            self.in_step.set()
            self.gate.wait()
            self.iteration += 1
            return LearnerStats(self.iteration, 0.0)

    def state_dict(self) -> dict:
        with self._lock:
            return {"iteration": self.iteration}


def test_snapshot_returns_at_once_and_is_served_between_iterations():
    learner = GatedLearner()
    thread = LearnerThread(learner)
    thread.start()
    try:
        assert learner.in_step.wait(5.0)  # an iteration is under way, and cannot finish until the gate opens
        got: list[tuple[dict, str]] = []
        served = threading.Event()
        caller = threading.Thread(
            target=thread.snapshot,
            args=(lambda state: (got.append((state, threading.current_thread().name)), served.set()),),
        )
        caller.start()
        caller.join(5.0)
        # snapshot() returned while the iteration still holds the learner: the caller did not wait on it.
        assert not caller.is_alive() and not got
        learner.gate.set()
        assert served.wait(5.0)
        assert got[0][1] == "graft-learner"
        assert got[0][0]["iteration"] >= 1  # taken after the running iteration finished
    finally:
        learner.gate.set()
        thread.stop()


def test_snapshot_without_a_running_thread_is_served_by_the_caller():
    learner = GatedLearner()
    thread = LearnerThread(learner)
    got: list[str] = []
    thread.snapshot(lambda state: got.append(threading.current_thread().name))
    assert got == [threading.current_thread().name]


def test_requests_pending_at_stop_are_still_served():
    learner = GatedLearner()
    thread = LearnerThread(learner)
    thread.start()
    assert learner.in_step.wait(5.0)
    got: list[dict] = []
    thread.snapshot(got.append)
    learner.gate.set()
    thread.stop()
    assert len(got) == 1
