"""Runs learner iterations in a background thread once replay is ready, until stopped.

Snapshots of the learner's state (for checkpoints) are served by this thread between iterations: a
caller taking the learner's lock itself would wait out a whole iteration (seconds for RL-FM) and, as
Python's locks are not fair, could keep losing the lock to the next iteration.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable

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
        self._requests: list[Callable[[dict], None]] = []  # snapshot consumers waiting for this thread
        self._accepting = False  # True while run() will still serve requests

    def run(self) -> None:
        torch.set_num_threads(self.num_threads)
        with self._lock:
            self._accepting = True
        try:
            while not self._stop_event.is_set():
                self._serve_snapshots()
                if not self._running.is_set() or not self.learner.ready():
                    time.sleep(0.02)
                    continue
                stats = self.learner.step()
                with self._lock:
                    self.latest = stats
                    self._window = (self._window + [stats.seconds])[-20:]
        except BaseException as err:  # surfaced to the runtime, which stops the run with it
            self.error = err
        finally:
            with self._lock:
                self._accepting = False
            self._serve_snapshots()

    def snapshot(self, consume: Callable[[dict], None]) -> None:
        """Call `consume(learner.state_dict())` at the next iteration boundary, without waiting for it.

        While this thread runs, it serves the request itself; otherwise the caller's thread does, now.
        """
        with self._lock:
            if self._accepting:
                self._requests.append(consume)
                return
        consume(self.learner.state_dict())

    def _serve_snapshots(self) -> None:
        with self._lock:
            requests, self._requests = self._requests, []
        for consume in requests:
            consume(self.learner.state_dict())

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
