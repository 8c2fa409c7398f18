"""The learner in a child process that the actor's process supervises (a `LearnerLink`).

In one CPython process a learner thread waits for the GIL behind the control loop's Python (IK,
rendering, logging, the console): measured 0.26 updates/s beside a 10 Hz loop against 5-7 alone. As in
the paper (and HIL-SERL, LeRobot, RLinf), the learner runs in its own process:

    actor's process                               learner process (spawned)
      finished episode ──► commands queue ──────►  replay (copied out of shared memory)
      proposal masks   ──►                          Algorithm 1 iterations, checkpoints
      publisher ◄── supervisor thread ◄── events ◄─ weights every P iterations, stats, errors

Episodes and weights cross as tensors in shared memory (`shipping`). The supervisor notices a dead
learner within `poll_s`, and starts a new one from the latest checkpoint with replay rebuilt by
`build` from the run's logs: the finished episodes up to the restart come from disk, later ones from
the new queue, so none is lost or counted twice. The child dies with its parent (PR_SET_PDEATHSIG,
and a parent check each loop), so even kill -9 of the parent leaves no learner behind.
"""

from __future__ import annotations

import collections
import ctypes
import os
import queue
import signal
import threading
import time
import traceback
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import torch.multiprocessing as mp

from graft_core.learner import Learner
from graft_core.publisher import WeightPublisher
from graft_core.runtime.learner_link import restore_learner, write_checkpoint
from graft_core.runtime.shipping import pack_episode, shared_state, unpack_episode
from graft_core.types import EpisodeRecord, FrameKey, ProposalMasks

STATS_PERIOD_S = 0.25  # how often the child reports its figures
START_TIMEOUT_S = 300.0  # how long a resumed run waits for its learner's restored weights
MAX_FAILED_STARTS = 3  # learners in a row that died before their first update: the run fails
# Events in a row that cannot be read (snapshots of an exited learner) before a drain gives up: bounds the loop
# should the queue's pipe itself fail with OSError on every read.
MAX_UNREADABLE_EVENTS = 1000


@dataclass(frozen=True)
class LearnerStart:
    """What a (re)started learner process is built from."""

    episodes: int  # the run's finished online episodes whose logs rebuild replay (the first `episodes`)
    version_floor: int  # publish under versions above this one (the newest the actor's side has seen)


LearnerBuilder = Callable[[LearnerStart], Learner]  # picklable: a module-level function or a partial of one


class LearnerProcess:
    """Starts, supervises, restarts and stops the learner process; the actor's side of `LearnerLink`."""

    def __init__(
        self,
        build: LearnerBuilder,
        checkpoint_path: Path,
        episodes: int = 0,
        num_threads: int = 1,
        version_floor: int = 0,
        poll_s: float = 0.1,
    ) -> None:
        self.build, self.checkpoint_path, self.num_threads = build, Path(checkpoint_path), num_threads
        self.poll_s = poll_s
        self.publisher = WeightPublisher()
        self._ctx = mp.get_context("spawn")
        self._iteration = self._ctx.Value("q", 0)
        self._ready = self._ctx.Value("b", 0)
        self._lock = threading.Lock()  # orders shipping against a restart's choice of `episodes`
        self._episodes, self._version_floor = episodes, version_floor
        self._process = None
        self._commands = self._events = None
        self._supervisor: threading.Thread | None = None
        self._stopping = threading.Event()
        self._started = threading.Event()  # the first learner has restored and published
        self._paused = False
        self._stats: dict = {}
        self._started_at: float | None = None
        self.state = "idle"  # idle, starting, running, restarting, failed, stopped
        self.restarts = 0
        self.restart_seconds: list[float] = []  # death noticed -> new learner built and running
        # Measured costs of the boundary (recent values): the actor's side packing and queueing a finished
        # episode, and a weight snapshot's trip from the learner's publish to this side's publisher.
        self.ship_ms: collections.deque[float] = collections.deque(maxlen=1000)
        self._outbox: queue.Queue = queue.Queue()  # finished episodes waiting for the shipper thread
        self._shipper = threading.Thread(target=self._ship, name="graft-episode-shipper", daemon=True)
        self.publish_ms: collections.deque[float] = collections.deque(maxlen=1000)
        self.last_error: str | None = None
        self._error: BaseException | None = None
        self._failed_starts = 0
        self._restart_began = 0.0

    # ----- LearnerLink ---------------------------------------------------------------------------------
    @property
    def iteration(self) -> int:
        return int(self._iteration.value)

    @property
    def error(self) -> BaseException | None:
        return self._error

    @property
    def pid(self) -> int | None:
        process = self._process
        return None if process is None else process.pid

    def ready(self) -> bool:
        return bool(self._ready.value)

    def is_alive(self) -> bool:
        process = self._process
        return process is not None and process.is_alive()

    def start(self) -> None:
        if self._supervisor is not None:
            return
        self.state = "starting"
        # The supervisor spawns every learner: PR_SET_PDEATHSIG fires when the spawning *thread* ends.
        self._supervisor = threading.Thread(target=self._supervise, name="graft-learner-supervisor", daemon=True)
        with self._lock:
            self._spawn_locked()
        self._supervisor.start()
        self._shipper.start()
        if self.checkpoint_path.exists():  # a resumed run's actor starts from the checkpoint's weights
            self._started.wait(START_TIMEOUT_S)

    def stop(self, save: bool = True, timeout: float = 60.0) -> None:
        if self._stopping.is_set():
            return
        self._stopping.set()
        if self._shipper.is_alive():  # every finished episode reaches the learner before it stops
            self._outbox.put(None)
            self._shipper.join(timeout)
        with self._lock:
            if self._commands is not None and self.is_alive():
                self._commands.put(("stop", save and self._error is None))
        process = self._process
        if process is not None:
            process.join(timeout)
            if process.is_alive():
                process.kill()
                process.join(5.0)
        if self._supervisor is not None:
            self._supervisor.join(5.0)
        self._drain(0.0)
        if self.state != "failed":
            self.state = "stopped"

    def pause(self) -> None:
        self._send(("pause",))
        self._paused = True

    def resume(self) -> None:
        self._send(("resume",))
        self._paused = False

    def add_episode(self, index: int, record: EpisodeRecord) -> None:
        """Queued for the shipper thread, which packs and sends it: the control loop does not wait."""
        self._outbox.put(("episode", index, record))

    def _ship(self) -> None:
        """The shipper thread: finished episodes (each packed into shared memory) and the checkpoint requests
        that follow them, to the learner in order."""
        while True:
            item = self._outbox.get()
            if item is None:
                return
            if item[0] != "episode":
                self._send(item)
                continue
            _, index, record = item
            start = time.perf_counter()
            packed = pack_episode(record)
            with self._lock:
                self._episodes = max(self._episodes, index + 1)
                if self._commands is not None:
                    self._commands.put(("episode", index, packed))
            self.ship_ms.append((time.perf_counter() - start) * 1e3)

    def set_proposals(self, updates: dict[FrameKey, ProposalMasks]) -> None:
        self._send(("proposals", {k: (np.asarray(m.masks), np.asarray(m.valid)) for k, m in updates.items()}))

    def checkpoint(self) -> None:
        self._outbox.put(("checkpoint",))  # behind the episodes waiting to be shipped

    def stats(self) -> dict:
        stats = dict(self._stats)
        stats.setdefault("iteration", float(self.iteration))
        stats.update(state=self.state, restarts=self.restarts, pid=self.pid)
        if self.last_error is not None:
            stats["last_error"] = self.last_error
        return stats

    # ----- supervision ---------------------------------------------------------------------------------
    def _send(self, command: tuple) -> None:
        with self._lock:
            if self._commands is not None:
                self._commands.put(command)

    def _spawn_locked(self) -> None:
        self._commands, self._events = self._ctx.Queue(), self._ctx.Queue()
        floor = self._version_floor
        latest = self.publisher.latest()
        if latest is not None:
            floor = max(floor, latest.version)
        start = LearnerStart(episodes=self._episodes, version_floor=floor)
        self._process = self._ctx.Process(
            target=learner_main,
            args=(
                self.build,
                start,
                self._commands,
                self._events,
                self._iteration,
                self._ready,
                self.num_threads,
                self.checkpoint_path,
                os.getpid(),
                self._paused,
            ),
            name="graft-learner",
            daemon=True,
        )
        self._process.start()
        self._started_at = time.monotonic()

    def _supervise(self) -> None:
        while True:
            self._drain(self.poll_s)
            if self.is_alive():
                continue
            self._drain(0.0)  # the dead learner's last words (an error, its final checkpoint)
            if self._stopping.is_set():
                return
            if self._on_death():
                return

    def _on_death(self) -> bool:
        """A learner died while the run goes on: start another, or fail the run. True: supervision ends."""
        died_at = time.monotonic()
        code = self._process.exitcode
        if self.state in ("starting", "restarting"):
            self._failed_starts += 1
        if self._failed_starts >= MAX_FAILED_STARTS:
            self.state = "failed"
            message = self.last_error or f"the learner process exited with code {code}"
            self._error = RuntimeError(f"the learner process failed {self._failed_starts} times in a row: {message}")
            self._started.set()
            return True
        self.last_error = self.last_error or f"the learner process exited with code {code}"
        self.state = "restarting"
        self._restart_began = died_at
        with self._lock:
            self._spawn_locked()
        self.restarts += 1
        return False

    def _drain(self, timeout: float) -> None:
        """Handle the events waiting now (after waiting up to `timeout` for the first). A weight snapshot read
        after its learner exited cannot be rebuilt (its shared memory went with the process: OSError); it is
        skipped and reading goes on, so the figures and words queued behind it still arrive."""
        events = self._events
        if events is None:
            return
        wait, unreadable = timeout, 0
        while unreadable < MAX_UNREADABLE_EVENTS:
            try:
                event = events.get(timeout=wait) if wait > 0 else events.get_nowait()
            except (queue.Empty, EOFError, ValueError):  # nothing waiting, or the queue is closed or broken
                return
            except OSError:
                wait, unreadable = 0.0, unreadable + 1
                continue
            wait, unreadable = 0.0, 0
            self._handle(event)

    def _handle(self, event: tuple) -> None:
        kind = event[0]
        if kind == "weights":
            _, version, state, sent_at, critic, critics_ready = event
            self.publisher.publish(state, version, critic, critics_ready)
            self.publish_ms.append((time.monotonic() - sent_at) * 1e3)
        elif kind == "stats":
            self._stats = event[1]
        elif kind == "started":
            if self.state == "restarting":
                self.restart_seconds.append(time.monotonic() - self._restart_began)
            self.state = "running"
            self._failed_starts = 0
            self._started.set()
        elif kind == "error":
            self.last_error = event[1]


class _QueuePublisher:
    """The learner process's publisher: each snapshot goes to the actor's side through shared memory."""

    def __init__(self, events) -> None:
        self.events = events

    def publish(self, state: dict, version: int, critic: dict | None = None, critics_ready: bool = False) -> None:
        sent_at = time.monotonic()  # CLOCK_MONOTONIC is one clock for every process of the machine
        critic = None if critic is None else shared_state(critic)
        self.events.put(("weights", version, shared_state(state), sent_at, critic, critics_ready))

    def latest(self, newer_than: int = -1):
        return None


def _die_with_parent() -> None:
    """Ask Linux to kill this process when its parent goes, kill -9 included (a no-op elsewhere)."""
    try:
        libc = ctypes.CDLL("libc.so.6", use_errno=True)
        libc.prctl(1, signal.SIGKILL)  # PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        pass


def learner_main(
    build: LearnerBuilder,
    start: LearnerStart,
    commands,
    events,
    iteration,
    ready,
    num_threads: int,
    checkpoint_path: Path,
    parent_pid: int,
    paused: bool,
) -> None:
    """The learner process: build, restore, then iterate while serving the actor's commands."""
    _die_with_parent()
    if os.getppid() != parent_pid:  # the parent went before the death signal was armed
        return
    torch.set_num_threads(num_threads)
    try:
        learner = build(start)
        learner.publisher = _QueuePublisher(events)
        restore_learner(learner, checkpoint_path, start.version_floor)
        iteration.value = learner.iteration
        events.put(("started", learner.iteration))
        _serve(learner, start.episodes, commands, events, iteration, ready, checkpoint_path, parent_pid, paused)
    except BaseException:
        events.put(("error", traceback.format_exc(limit=8)))
        events.close()
        events.join_thread()
        raise SystemExit(1) from None


def _serve(learner, episodes, commands, events, iteration, ready, checkpoint_path, parent_pid, paused) -> None:
    running, window, last_report, latest = not paused, collections.deque(maxlen=20), 0.0, None
    # Seconds of this process's life by what it did: the part a learner bench alone times is "update".
    spent = dict.fromkeys(("update", "ingest", "checkpoint", "waiting", "other"), 0.0)
    clock = time.perf_counter()
    while os.getppid() == parent_pid:
        idle = not (running and learner.ready())
        for command in _commands(commands, 0.05 if idle else 0.0):
            clock = _count(spent, "waiting" if idle else "other", clock)
            kind = command[0]
            if kind == "episode":
                index, packed = command[1], command[2]
                if index >= episodes:  # below: already rebuilt from its log
                    learner.add_online_episode(_own_copy(unpack_episode(packed)))
                    episodes = index + 1
            elif kind == "proposals":
                for key, (masks, valid) in command[1].items():
                    if key in learner.buffers.frames:
                        learner.buffers.set_proposals(key, ProposalMasks(masks=masks, valid=valid))
            elif kind == "checkpoint":
                write_checkpoint(checkpoint_path, learner.state_dict(), episodes)
            elif kind in ("pause", "resume"):
                running = kind == "resume"
            elif kind == "stop":
                if command[1]:
                    write_checkpoint(checkpoint_path, learner.state_dict(), episodes)
                events.put(("stats", _figures(learner, episodes, window, latest, spent)))
                events.put(("stopped", learner.iteration))
                events.close()
                events.join_thread()
                return
            clock = _count(spent, _COMMAND_KINDS.get(kind, "other"), clock)
        clock = _count(spent, "waiting" if idle else "other", clock)
        ready.value = int(learner.ready())
        if running and ready.value:
            latest = learner.step()
            iteration.value = learner.iteration
            window.append(latest.seconds)
            clock = _count(spent, "update", clock)
        now = time.monotonic()
        if now - last_report >= STATS_PERIOD_S:
            last_report = now
            events.put(("stats", _figures(learner, episodes, window, latest, spent)))
        clock = _count(spent, "other", clock)


_COMMAND_KINDS = {"episode": "ingest", "proposals": "ingest", "checkpoint": "checkpoint"}


def _count(spent: dict[str, float], what: str, since: float) -> float:
    """Add the time since `since` to `spent[what]`; returns now, the start of the next stretch."""
    now = time.perf_counter()
    spent[what] += now - since
    return now


def _figures(learner: Learner, episodes: int, window, latest, spent: dict[str, float] | None = None) -> dict:
    """The learner's figures as the actor's side shows them: counters, speed, losses, replay sizes, and the
    process's seconds so far by what it did (`learner_time/update`, `/ingest`, `/checkpoint`, ...)."""
    figures = {"iteration": float(learner.iteration), "episodes": float(episodes)}
    if window:
        figures["steps_per_s"] = len(window) / sum(window)
    replay = {f"replay/{k}": float(v) for k, v in learner.buffers.sizes().items()}
    times = {f"learner_time/{k}": v for k, v in (spent or {}).items()}
    return {**figures, **(latest.metrics if latest else {}), **replay, **times}


def _commands(commands, timeout: float):
    """The commands waiting now (after waiting up to `timeout` for the first)."""
    try:
        command = commands.get(timeout=timeout) if timeout > 0 else commands.get_nowait()
    except queue.Empty:
        return
    while True:
        yield command
        try:
            command = commands.get_nowait()
        except queue.Empty:
            return


def _own_copy(record: EpisodeRecord) -> EpisodeRecord:
    """The record's frames copied out of shared memory, so replay holds no segment handle per episode."""
    for obs in record.observations:
        obs["images"] = {v: np.array(img) for v, img in obs["images"].items()}
        obs["state"] = np.array(obs["state"])
    return record
