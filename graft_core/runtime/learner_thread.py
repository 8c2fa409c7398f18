"""Runs learner iterations in a background thread once replay is ready, until stopped."""

from __future__ import annotations

import threading
import time

import torch

from graft_core.learner import Learner, LearnerStats


class LearnerThread(threading.Thread):
    """Calls `learner.step()` in a loop; pausable; keeps the latest stats for the console and metrics."""

    def __init__(self, learner: Learner, num_threads: int = 1) -> None:
        super().__init__(name="graft-learner", daemon=True)
        self.learner, self.num_threads = learner, num_threads
        self._stop_event, self._running = threading.Event(), threading.Event()
        self._running.set()
        self._lock = threading.Lock()
        self.latest: LearnerStats | None = None
        self.error: BaseException | None = None
        self._window: list[float] = []  # recent iteration times, for steps/s

    def run(self) -> None:
        torch.set_num_threads(self.num_threads)
        try:
            while not self._stop_event.is_set():
                if not self._running.is_set() or not self.learner.ready():
                    time.sleep(0.02)
                    continue
                stats = self.learner.step()
                with self._lock:
                    self.latest = stats
                    self._window = (self._window + [stats.seconds])[-20:]
        except BaseException as err:  # surfaced to the runtime, which stops the run with it
            self.error = err

    def stats(self) -> dict[str, float]:
        with self._lock:
            latest, window = self.latest, list(self._window)
        if latest is None:
            return {"iteration": 0.0}
        return {
            "iteration": float(latest.iteration),
            "steps_per_s": len(window) / sum(window),
            **latest.metrics,
        }

    def pause(self) -> None:
        self._running.clear()

    def resume(self) -> None:
        self._running.set()

    def stop(self, timeout: float = 30.0) -> None:
        self._stop_event.set()
        if self.is_alive():
            self.join(timeout)
