"""The learner in a thread of the actor's process (a `LearnerLink`): tests and probes use it; runs use
`LearnerProcess`, since in one CPython process the control loop's Python starves this thread.

Snapshots of the learner's state (for checkpoints) are served by this thread between iterations: a
caller taking the learner's lock itself would wait out a whole iteration (seconds for RL-FM) and, as
Python's locks are not fair, could keep losing the lock to the next iteration.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from pathlib import Path

import torch

from graft_core.learner import Learner, LearnerStats
from graft_core.publisher import WeightPublisher
from graft_core.runtime.learner_link import write_checkpoint
from graft_core.types import EpisodeRecord, FrameKey, ProposalMasks


class LearnerThread(threading.Thread):
    """Calls `learner.step()` in a loop; pausable; keeps the latest stats for the console and metrics."""

    def __init__(
        self, learner: Learner, num_threads: int = 1, checkpoint_path: Path | None = None, episodes: int = 0
    ) -> None:
        super().__init__(name="graft-learner", daemon=True)
        self.learner, self.num_threads, self.checkpoint_path = learner, num_threads, checkpoint_path
        self.episodes = episodes  # finished online episodes in replay (recorded in checkpoints)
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
            return {"iteration": 0.0, "state": "running"}
        return {
            "iteration": float(latest.iteration),
            "steps_per_s": len(window) / sum(window),
            "state": "running",
            **latest.metrics,
        }

    # ----- LearnerLink --------------------------------------------------------------------------------
    @property
    def publisher(self) -> WeightPublisher:
        return self.learner.publisher

    @property
    def iteration(self) -> int:
        return self.learner.iteration

    def ready(self) -> bool:
        return self.learner.ready()

    def add_episode(self, index: int, record: EpisodeRecord) -> None:
        self.learner.add_online_episode(record)
        self.episodes = index + 1

    def set_proposals(self, updates: dict[FrameKey, ProposalMasks]) -> None:
        for key, masks in updates.items():
            if key in self.learner.buffers.frames:
                self.learner.buffers.set_proposals(key, masks)

    def checkpoint(self) -> None:
        if self.checkpoint_path is not None:
            path, episodes = self.checkpoint_path, self.episodes
            self.snapshot(lambda state: write_checkpoint(path, state, episodes))

    def start(self) -> None:
        if not self.is_alive() and not self._stop_event.is_set():
            super().start()

    def pause(self) -> None:
        self._running.clear()

    def resume(self) -> None:
        self._running.set()

    def stop(self, save: bool = True, timeout: float = 60.0) -> None:
        was_stopped = self._stop_event.is_set()
        self._stop_event.set()
        if self.is_alive():
            self.join(timeout)
        if save and not was_stopped and self.error is None and self.checkpoint_path is not None:
            write_checkpoint(self.checkpoint_path, self.learner.state_dict(), self.episodes)
