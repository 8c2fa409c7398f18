"""A console run on Ray: the console's own worker and N - 1 remote env workers feeding one learner.

    console process (the Ray driver)
      worker 0             the live robot: LiveEnv, Teleop, 3D view and camera stream, as a local run
      RayWorkers           the learner (LearnerServer actor) and workers 1..N-1 (LiveWorker actors),
                           their summaries refreshed by a polling thread so the status never waits on Ray
    LiveWorker actor x N-1 its own sim task in a LiveEnv, a Teleop a person takes over from the console,
                           the simulated human if the run has one, its episode logs (workers/wK/)

The layout of the run folder is `graft train --backend ray`'s (ray.json, workers/wK/, the learner's
checkpoint at the top), so either command resumes the other's runs. A person reaches a remote worker by
Ray calls: take over, drive, heartbeat, hand back, and its latest camera frame to see what they drive. A
refusal (someone else drives, a bad action) comes back as an answer, not an exception, so it crosses Ray
with its message. A worker that dies is listed as dead; the others and the learner go on.
"""

from __future__ import annotations

import dataclasses
import json
import os
import threading
import traceback
from pathlib import Path
from typing import Any

import numpy as np

from console.live.live_env import LiveEnv
from console.live.teleop import Teleop
from console.run.factory import RunSpec, build_run, demonstrations, run_config_for
from console.run.ray_backend import LearnerServer, RayLearnerLink, init_ray, worker_dir, worker_spec
from graft_core.runtime.interventions import OverrideChannel

POLL_S = 0.5  # how often the driver refreshes the remote workers' summaries
CALL_TIMEOUT_S = 10.0  # a control call or a camera frame that takes longer is answered as a failure
CONTROL_VERBS = ("take_over", "hand_back", "heartbeat", "command")


class LiveWorker:
    """One remote env worker of a console run (a Ray actor with concurrent calls, so a person's calls are
    answered while `run_episodes` runs)."""

    def __init__(
        self,
        spec: RunSpec,
        run_dir: str,
        worker: int,
        learner: Any,
        budget_steps: int,
        realtime_hz: float | None,
        max_episode_steps: int | None = None,
    ) -> None:
        self.worker = worker
        period = 1.0 / realtime_hz if realtime_hz else None
        made: dict[str, LiveEnv] = {}

        def live_env(task: Any, first_episode: int) -> LiveEnv:
            if max_episode_steps is not None:
                task.max_steps = max_episode_steps
            made["live"] = LiveEnv(task, period, first_episode=first_episode)
            return made["live"]

        self.teleop = Teleop(OverrideChannel(), gripper_now=lambda: made["live"].gripper_command)
        self.run = build_run(
            worker_spec(spec, Path(run_dir), worker),
            worker_dir(Path(run_dir), worker),
            budget_steps,
            wrap_env=live_env,
            person=self.teleop,
            learner=RayLearnerLink(learner, worker),
        )
        self.live = made["live"]

    def run_episodes(self, max_seconds: float) -> dict:
        rows = self.run.runtime.run(max_seconds=max_seconds)
        return {"worker": self.worker, "episodes": len(rows), "env_steps": self.run.runtime.env_steps}

    def summary(self) -> dict:
        return worker_summary(self.worker, self.run, self.live, self.teleop)

    def history(self, since: int = 0) -> list[dict]:
        return list(self.run.runtime.metrics.history)[since:]

    def control(self, verb: str, owner: str, value: Any = None) -> dict:
        """`verb` (CONTROL_VERBS) on this worker's Teleop for `owner`: {"owner", "gripper"}, or {"error", "status"}."""
        try:
            if verb == "take_over":
                self.teleop.take_over(owner, self.live.gripper_command, value)
            elif verb == "hand_back":
                self.teleop.hand_back(owner)
            elif verb == "heartbeat":
                self.teleop.heartbeat(owner)
            elif verb == "command":
                self.teleop.command(owner, np.asarray(value, dtype=np.float64))
            else:
                return {"error": f"unknown control {verb!r}; expected one of {CONTROL_VERBS}", "status": 422}
        except PermissionError as err:
            return {"error": str(err), "status": 409}
        except ValueError as err:
            return {"error": str(err), "status": 422}
        return {"owner": self.teleop.owner, "gripper": self.live.gripper_command}

    def camera(self, view: str) -> np.ndarray | None:
        """The worker's latest image of `view` (H, W, 3) uint8, None before its first frame or for another view."""
        frame = self.live.frame
        return None if frame is None else frame.obs["images"].get(view)

    def pause(self) -> None:
        self.live.pause()

    def resume(self) -> None:
        self.live.resume()

    def stop(self) -> None:
        self.run.runtime.stop()
        self.live.release()


def worker_summary(worker: int, run: Any, live: LiveEnv, teleop: Teleop) -> dict:
    """What the console lists for a worker: its episodes, success, policy version and who drives it."""
    teleop.expire_lease()  # also while nothing steps
    runtime, frame = run.runtime, live.frame
    return {
        "worker": worker,
        "state": "paused" if live.paused else "running",
        "episodes": runtime.episode_index,
        "env_steps": runtime.env_steps,
        "policy_version": runtime.actor.policy_version,
        "rolling": runtime.metrics.rolling(),
        "driver": teleop.owner,
        "episode_step": None if frame is None else frame.episode_step,
    }


class RayWorkers:
    """The driver's side of a console run on Ray: the shared learner and the remote workers 1..N-1."""

    def __init__(
        self,
        spec: RunSpec,
        run_dir: Path,
        workers: int,
        budget_steps: int,
        budget_s: float,
        realtime_hz: float | None,
        max_episode_steps: int | None = None,
        address: str | None = None,
    ) -> None:
        import ray

        if workers < 1:
            raise ValueError(f"a run needs at least one worker, got {workers}")
        self.count, self.run_dir = workers, Path(run_dir)
        self.run_dir.mkdir(parents=True, exist_ok=True)
        meta = {"spec": dataclasses.asdict(spec), "workers": workers}
        (self.run_dir / "ray.json").write_text(json.dumps(meta, indent=2))
        cfg = run_config_for(spec)  # the learner reads the shared demonstrations: record them first
        demonstrations(spec, self.run_dir, cfg.model.prefix.image_size, cfg.model.prefix.patch_size)
        init_ray(address, num_cpus=None if address else max(os.cpu_count() or 1, workers + 1))
        self.learner = (
            ray.remote(max_concurrency=4)(LearnerServer)
            .options(num_cpus=1)
            .remote(spec, str(self.run_dir), workers, budget_steps)
        )
        self.remote = {
            w: ray.remote(max_concurrency=4)(LiveWorker)
            .options(num_cpus=1)
            .remote(spec, str(self.run_dir), w, self.learner, budget_steps, realtime_hz, max_episode_steps)
            for w in range(1, workers)
        }
        self._runs = {w: actor.run_episodes.remote(budget_s) for w, actor in self.remote.items()}
        self._lock = threading.Lock()
        self._summaries: dict[int, dict] = {w: {"worker": w, "state": "starting"} for w in self.remote}
        self._stop = threading.Event()
        self._poller = threading.Thread(target=self._poll, name="graft-ray-workers", daemon=True)
        self._poller.start()

    def local_spec(self, spec: RunSpec) -> RunSpec:
        """Worker 0's run (the console's own): the run's settings and the shared demonstrations."""
        return worker_spec(spec, self.run_dir, 0)

    def local_dir(self) -> Path:
        return worker_dir(self.run_dir, 0)

    def local_link(self) -> RayLearnerLink:
        return RayLearnerLink(self.learner, 0)

    def summaries(self) -> list[dict]:
        """The remote workers' latest summaries (worker 1 first)."""
        with self._lock:
            return [dict(self._summaries[w]) for w in sorted(self._summaries)]

    def learner_stats(self) -> dict:
        import ray

        return ray.get(self.learner.stats.remote(), timeout=CALL_TIMEOUT_S)

    def actor(self, worker: int) -> Any:
        """Remote worker `worker`'s actor; KeyError for a worker this run does not have."""
        return self.remote[worker]

    def call(self, worker: int, method: str, *args: Any) -> Any:
        """A remote worker's method, waited for; ConnectionError once the worker has died."""
        import ray

        try:
            return ray.get(getattr(self.actor(worker), method).remote(*args), timeout=CALL_TIMEOUT_S)
        except ray.exceptions.GetTimeoutError as err:
            raise ConnectionError(f"worker {worker} did not answer within {CALL_TIMEOUT_S:.0f} s") from err
        except ray.exceptions.RayError as err:
            raise ConnectionError(f"worker {worker} is gone ({type(err).__name__})") from err

    def pause(self) -> None:
        for actor in self.remote.values():
            actor.pause.remote()

    def resume(self) -> None:
        for actor in self.remote.values():
            actor.resume.remote()

    def stop(self, timeout: float = 60.0) -> dict:
        """Stop every remote worker after its current step, then the learner (which writes its checkpoint),
        then Ray. Returns the learner's final figures ({} if it was already gone)."""
        import ray

        self._stop.set()
        final: dict = {}
        try:
            for actor in self.remote.values():
                actor.stop.remote()
            if self._runs:
                ray.wait(list(self._runs.values()), num_returns=len(self._runs), timeout=timeout)
            try:
                final = ray.get(self.learner.stop.remote(True), timeout=timeout)
            except ray.exceptions.RayError:
                traceback.print_exc()
        finally:
            self._poller.join(5.0)
            ray.shutdown()
        return final

    def _poll(self) -> None:
        import ray

        while not self._stop.is_set():
            for w, actor in self.remote.items():
                summary = self._summary_of(ray, w, actor)
                with self._lock:
                    self._summaries[w] = summary
            self._stop.wait(POLL_S)

    def _summary_of(self, ray: Any, worker: int, actor: Any) -> dict:
        done, _ = ray.wait([self._runs[worker]], timeout=0)
        last = self._summaries[worker]
        try:
            if done:
                ray.get(done[0])  # raises if the worker died; else its budget is spent
            summary = ray.get(actor.summary.remote(), timeout=CALL_TIMEOUT_S)
        except ray.exceptions.GetTimeoutError:
            return {**last, "state": "not answering"}
        except ray.exceptions.RayError as err:
            return {**last, "state": "died", "error": f"{type(err).__name__}: {str(err)[:300]}"}
        return {**summary, "state": "finished"} if done else summary
