"""Actor and learner on Ray: several env workers (sim processes now, robots later) feeding one learner that
may sit on another machine (a GPU node), the same boundary as the local learner process.

    driver (graft train --backend ray)
      LearnerServer actor      replay from every worker's logs, Algorithm 1 iterations, checkpoints
        ^ add_episode(worker, index, record)   | latest_weights(newer_than) every P iterations
      EnvWorker actor x N      its own sim, actor, simulated human and episode logs (workers/wK/)

Each worker is a run folder of its own (`run_dir/workers/wK`, the run's seed + 1000 K) sharing the run's
demonstrations; the learner's checkpoint is the run's (`run_dir/checkpoints/learner.pt`). A worker that
dies mid-episode loses only that episode (it never reached a finished log); every finished one was
shipped at its boundary and is on disk. Ray is an optional extra (`pip install -e '.[ray]'`). Loopback
only unless an address is given (RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER=0 keeps a local node's servers on
127.0.0.1), and no dashboard.
"""

from __future__ import annotations

import dataclasses
import json
import os
import threading
import time
import traceback
from pathlib import Path

from console.run.factory import (
    LEARNER_CHECKPOINT,
    RunSpec,
    build_run,
    demonstrations,
    expected_frames,
    replay_from_logs,
    run_config_for,
    run_policy,
    sized_cache,
)
from graft_core.episode_log import load_episodes
from graft_core.learner import Learner
from graft_core.publisher import WeightPublisher
from graft_core.runtime.learner_link import restore_learner
from graft_core.runtime.learner_thread import LearnerThread
from graft_core.runtime.metrics import read_metrics
from graft_core.types import EpisodeRecord, FrameKey, ProposalMasks

WORKER_SEED_STRIDE = 1_000  # worker K runs the run's seed + 1000 K, so workers see different layouts
POLL_S = 0.5  # how often a worker asks the learner for figures and newer weights
RAY_ENV = {"RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER": "0"}  # a local node's servers on 127.0.0.1, not all interfaces
OBJECT_STORE_BYTES = 500 * 2**20


def worker_dir(run_dir: Path, worker: int) -> Path:
    return Path(run_dir) / "workers" / f"w{worker}"


def worker_spec(spec: RunSpec, run_dir: Path, worker: int) -> RunSpec:
    """Worker K's run: the run's settings, its own seed, the run's shared demonstrations."""
    demos = spec.demos_dir or str(Path(run_dir) / "demos")
    return dataclasses.replace(spec, seed=spec.seed + WORKER_SEED_STRIDE * worker, demos_dir=demos, learner="ray")


def init_ray(address: str | None = None, num_cpus: int | None = None) -> None:
    """Start a loopback Ray node for this run (or join the cluster at `address`), with no dashboard."""
    import ray

    os.environ.update(RAY_ENV)
    if address is None:
        ray.init(
            address="local",
            num_cpus=num_cpus,
            include_dashboard=False,
            object_store_memory=OBJECT_STORE_BYTES,
            configure_logging=False,
            log_to_driver=False,
        )
    else:
        ray.init(address=address, log_to_driver=False)


class LearnerServer:
    """The learner as a Ray actor: replay rebuilt from every worker's logs, learning in its own thread."""

    def __init__(self, spec: RunSpec, run_dir: str, workers: int, budget_steps: int | None) -> None:
        run_dir = Path(run_dir)
        policy = run_policy(spec)
        cfg = run_config_for(spec, policy.cfg)
        buffers = replay_from_logs(worker_spec(spec, run_dir, 0), run_dir, cfg, [])
        self.seen: set[tuple[int, int]] = set()  # (worker, episode index) in replay
        logged = 0
        for w in range(workers):
            folder = worker_dir(run_dir, w)
            records, errors = load_episodes(folder / "episodes") if (folder / "episodes").exists() else ([], [])
            if errors:
                raise RuntimeError("unreadable episode logs: " + "; ".join(str(e) for e in errors))
            for index, record in enumerate(records):
                buffers.add_online_episode(record)
                self.seen.add((w, index))
            rows = read_metrics(folder / "metrics.jsonl") if (folder / "metrics.jsonl").exists() else []
            logged = max([logged] + [int(r["policy_version"]) for r in rows])
        cfg = sized_cache(cfg, expected_frames(spec, budget_steps, len(buffers.frames)))
        learner = Learner(policy, buffers, cfg, device=spec.device)
        checkpoint = run_dir / LEARNER_CHECKPOINT
        restore_learner(learner, checkpoint, logged)
        self.link = LearnerThread(learner, spec.learner_threads, checkpoint, episodes=len(self.seen))
        self.link.start()

    def add_episode(self, worker: int, index: int, record: EpisodeRecord) -> bool:
        """A worker's finished episode; False if replay holds it already (a call repeated or rebuilt)."""
        if (worker, index) in self.seen:
            return False
        self.seen.add((worker, index))
        self.link.add_episode(len(self.seen) - 1, record)
        return True

    def set_proposals(self, updates: dict[FrameKey, ProposalMasks]) -> None:
        self.link.set_proposals(updates)

    def latest_weights(self, newer_than: int):
        snapshot = self.link.publisher.latest(newer_than)
        return None if snapshot is None else (snapshot.version, snapshot.state)

    def stats(self) -> dict:
        figures = dict(self.link.stats())
        sizes = {f"replay/{k}": float(v) for k, v in self.link.learner.buffers.sizes().items()}
        error = self.link.error
        return {
            **figures,
            **sizes,
            "ready": self.link.ready(),
            "episodes": float(len(self.seen)),
            "error": error and str(error),
        }

    def checkpoint(self) -> None:
        self.link.checkpoint()

    def stop(self, save: bool = True) -> dict:
        self.link.stop(save=save)
        return self.stats()


class RayLearnerLink:
    """An env worker's side of the shared learner (a `LearnerLink`): episodes go out at their boundary,
    figures and newer weights come back from a polling thread, so the control loop never waits on Ray."""

    def __init__(self, learner, worker: int) -> None:
        self.learner, self.worker = learner, worker
        self.publisher = WeightPublisher()
        self._stats: dict = {}
        self._error: BaseException | None = None
        self._stop = threading.Event()
        self._poller = threading.Thread(target=self._poll, name="graft-ray-poller", daemon=True)

    @property
    def iteration(self) -> int:
        return int(self._stats.get("iteration", 0))

    @property
    def error(self) -> BaseException | None:
        return self._error

    def ready(self) -> bool:
        return bool(self._stats.get("ready", False))

    def start(self) -> None:
        if not self._poller.is_alive() and not self._stop.is_set():
            self._poller.start()

    def stop(self, save: bool = True, timeout: float = 60.0) -> None:
        self._stop.set()  # the shared learner is the driver's to stop

    def pause(self) -> None:
        pass

    def resume(self) -> None:
        pass

    def add_episode(self, index: int, record: EpisodeRecord) -> None:
        self.learner.add_episode.remote(self.worker, index, record)

    def set_proposals(self, updates: dict[FrameKey, ProposalMasks]) -> None:
        self.learner.set_proposals.remote(updates)

    def checkpoint(self) -> None:
        self.learner.checkpoint.remote()

    def stats(self) -> dict:
        return {**self._stats, "state": "running" if self._error is None else "failed", "worker": self.worker}

    def _poll(self) -> None:
        import ray

        while not self._stop.is_set():
            try:
                self._stats = ray.get(self.learner.stats.remote(), timeout=30)
                latest = self.publisher.latest()
                got = ray.get(self.learner.latest_weights.remote(-1 if latest is None else latest.version), timeout=30)
                if got is not None:
                    self.publisher.publish(got[1], got[0])
            except ray.exceptions.RayActorError as err:  # the learner is gone: the worker's run stops with it
                self._error = err
                return
            except Exception:
                traceback.print_exc()
            self._stop.wait(POLL_S)


class EnvWorker:
    """One env worker as a Ray actor: its own sim task, actor, simulated human and episode logs."""

    def __init__(self, spec: RunSpec, run_dir: str, worker: int, learner, budget_steps: int | None) -> None:
        self.worker = worker
        self.link = RayLearnerLink(learner, worker)
        self.run = build_run(
            worker_spec(spec, Path(run_dir), worker), worker_dir(Path(run_dir), worker), budget_steps, learner=self.link
        )

    def run_episodes(self, max_env_steps: int) -> dict:
        rows = self.run.runtime.run(max_env_steps=max_env_steps)
        return {"worker": self.worker, "episodes": len(rows), "env_steps": self.run.runtime.env_steps}

    def progress(self) -> dict:
        runtime = self.run.runtime
        return {"worker": self.worker, "episodes": runtime.episode_index, "env_steps": runtime.env_steps}

    def stop(self) -> None:
        self.run.runtime.stop()


def train_on_ray(
    spec: RunSpec,
    run_dir: Path,
    budget_steps: int,
    workers: int,
    address: str | None = None,
    on_progress=None,
) -> dict:
    """Adapt with `workers` env workers feeding one learner until every worker has spent its share of the
    budget (or died). Returns the learner's final figures and each worker's outcome."""
    import ray

    run_dir = Path(run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    (run_dir / "ray.json").write_text(json.dumps({"spec": dataclasses.asdict(spec), "workers": workers}, indent=2))
    cfg = run_config_for(spec)
    # Recorded under run_dir/demos unless the run names its own, where every worker then reads them.
    demonstrations(spec, run_dir, cfg.model.prefix.image_size, cfg.model.prefix.patch_size)
    init_ray(address, num_cpus=None if address else max(os.cpu_count() or 1, workers + 1))
    try:
        learner = (
            ray.remote(max_concurrency=4)(LearnerServer)
            .options(num_cpus=1)
            .remote(spec, str(run_dir), workers, budget_steps)
        )
        actors = [
            # Two concurrent calls: progress() answers while run_episodes() runs.
            ray.remote(max_concurrency=2)(EnvWorker)
            .options(num_cpus=1)
            .remote(spec, str(run_dir), w, learner, budget_steps)
            for w in range(workers)
        ]
        share = -(-budget_steps // workers)
        pending = {a.run_episodes.remote(share): w for w, a in enumerate(actors)}
        outcomes: dict[int, dict] = {}
        while pending:
            done, _ = ray.wait(list(pending), num_returns=1, timeout=1.0)
            for ref in done:
                w = pending.pop(ref)
                try:
                    outcomes[w] = ray.get(ref)
                except ray.exceptions.RayError as err:  # a dead worker: the others and the learner go on
                    outcomes[w] = {"worker": w, "died": f"{type(err).__name__}: {str(err)[:300]}"}
            if on_progress is not None:
                on_progress(ray.get(learner.stats.remote()), outcomes, actors)
        final = ray.get(learner.stop.remote(True))
        return {"learner": final, "workers": [outcomes[w] for w in sorted(outcomes)], "started_at": time.time()}
    finally:
        ray.shutdown()
