"""The actor's side of Algorithm 1: episodes in the caller's thread; the learner behind a `LearnerLink`
(its own process in runs, a thread in tests).

At each episode start the actor loads the newest published weights; each step an intervener (a person
through the console, or the simulated human) may override the policy's action, and those steps carry
h = 1; each finished episode is logged to MCAP, cut into windows and added to replay. An episode with
any intervention never counts as an autonomous success.

After each of the policy's steps the actor prepares the chunk its next step would sample (nothing
unless a replan is due), before the loop waits for the next control period: so a replan's compute
fills the wait instead of lengthening the period it starts, and the actions are the same as without.

An environment may define `hold()`: the runtime calls it before it chooses each step's action (the
console's pause blocks there, so no action is chosen before a pause and executed after it). A step
info's `judged_by` (who gave a verdict that ended the episode) is kept in the step's log record and
in the episode's info.
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from graft_core.episode_log import episode_log_path
from graft_core.learner import Learner
from graft_core.runtime.actor import ChunkActor
from graft_core.runtime.interventions import Intervener
from graft_core.runtime.learner_link import LearnerLink
from graft_core.runtime.learner_thread import LearnerThread
from graft_core.runtime.metrics import EpisodeOutcome, RunMetrics
from graft_core.runtime.recorder import EpisodeRecorder
from graft_core.runtime.schedule import RateSchedule


@dataclass(frozen=True)
class RuntimeConfig:
    updates_per_env_step: float | None = None  # pacing: the actor waits for the learner below this (None: free)
    learner_threads: int = 1  # torch threads of the learner (a Learner given to the runtime runs in a thread)
    actor_threads: int = 1  # torch threads of the actor (the caller's thread)
    realtime_hz: float | None = None  # hold the control loop to this rate (None: as fast as it steps)
    catch_up_s: float = 0.0  # lost time the loop may make up by stepping back to back (schedule.RateSchedule)
    # The learner's prefix-cache storage dtype ("bfloat16", "float32") when the actor ships each frame's prefix
    # pass with its episode, so no frame's prefix runs twice; None: the learner runs it for every frame itself.
    ship_prefix_dtype: str | None = None


class AdaptationRuntime:
    def __init__(
        self,
        env: Any,
        actor: ChunkActor,
        learner: LearnerLink | Learner,
        run_dir: Path,
        cfg: RuntimeConfig = RuntimeConfig(),
        intervener: Intervener | None = None,
        meta: dict | None = None,
        first_episode: int = 0,
        env_steps: int = 0,
        wall_offset_s: float = 0.0,
    ) -> None:
        if isinstance(learner, Learner):
            learner = LearnerThread(learner, cfg.learner_threads, episodes=first_episode)
        self.env, self.actor, self.learner, self.cfg = env, actor, learner, cfg
        self.intervener, self.meta = intervener, meta or {}
        self.run_dir = Path(run_dir)
        self.log_dir = self.run_dir / "episodes"
        self.log_dir.mkdir(parents=True, exist_ok=True)
        self.metrics = RunMetrics(self.run_dir / "metrics.jsonl")
        self.episode_index, self.env_steps = first_episode, env_steps
        self._start_time = time.monotonic() - wall_offset_s
        # (env steps, learner iteration) when pacing began; a resumed learner starts at its checkpoint's iteration.
        self._pacing_origin: tuple[int, int] | None = None
        self._pacing_started: float | None = None  # monotonic time pacing began
        self.pacing_held_s = 0.0  # how long the loop has waited for the learner since pacing began
        self._stop = threading.Event()
        self._reset_request = threading.Event()

    # ----- control -----------------------------------------------------------------------------------------
    def start(self) -> None:
        self.learner.start()

    def stop(self) -> None:
        """End the run after the current step (the running episode is discarded, not logged); `run` then
        stops the learner, which writes its checkpoint."""
        self._stop.set()

    def request_reset(self) -> None:
        """End the current episode now (also while the environment holds a pause); it is kept as truncated.

        An episode that has not taken a step yet is already a fresh one: the request is dropped."""
        self._reset_request.set()

    @property
    def wall_s(self) -> float:
        return time.monotonic() - self._start_time

    # ----- episodes ----------------------------------------------------------------------------------------
    def run(self, max_env_steps: int | None = None, max_seconds: float | None = None, on_episode=None) -> list[dict]:
        """Run episodes until a budget is spent (checked at episode boundaries) or `stop()`; the learner is
        stopped at the end, its checkpoint written."""
        torch.set_num_threads(self.cfg.actor_threads)
        self.start()
        rows = []
        try:
            while not self._stop.is_set():
                if max_env_steps is not None and self.env_steps >= max_env_steps:
                    break
                if max_seconds is not None and self.wall_s >= max_seconds:
                    break
                row = self.run_episode(seed=int(self.meta.get("seed", 0)) * 100_003 + self.episode_index)
                if row is None:
                    break
                rows.append(row)
                if on_episode is not None:
                    on_episode(row)
        finally:
            self.learner.stop(save=True)
        if self.learner.error is not None:
            raise RuntimeError("the learner failed") from self.learner.error
        return rows

    def run_episode(self, seed: int) -> dict | None:
        """One episode; returns its metrics row, or None if the run was stopped mid-episode."""
        self.actor.load_latest(self.learner.publisher)
        self.actor.reset()
        if self.intervener is not None:
            self.intervener.reset()
        self._reset_request.clear()
        obs, info = self.env.reset(seed=seed)
        prefixes: list[dict[str, torch.Tensor]] | None = [] if self.cfg.ship_prefix_dtype else None
        self._encode(obs, prefixes)
        episode_id = f"ep{self.episode_index:06d}"
        recorder = EpisodeRecorder(
            episode_id, obs, episode_log_path(self.log_dir, self.episode_index), {**self.meta, "seed": seed}
        )
        terminated = truncated = False
        schedule = None if self.cfg.realtime_hz is None else RateSchedule(self.cfg.realtime_hz, self.cfg.catch_up_s)
        judged_by = None
        while not (terminated or truncated):
            if self._stop.is_set() or self.learner.error is not None:
                recorder.discard()
                return None
            self._pace()
            self._hold()
            if self._stop.is_set() or self.learner.error is not None:
                recorder.discard()
                return None
            if self._reset_request.is_set():
                if recorder.length > 0:
                    truncated = True
                    break
                self._reset_request.clear()  # the episode is a fresh one already
                continue  # and a pause that woke for the reset must hold again before any action
            action, intervened = self._choose(obs)
            obs, reward, terminated, truncated, info = self.env.step(action)
            self.env_steps += 1
            step_info = {
                "policy_version": self.actor.policy_version,
                "success": bool(info.get("success", False)),
                "failure_mode": info.get("failure_mode"),
            }
            if info.get("judged_by") is not None:
                step_info["judged_by"] = judged_by = str(info["judged_by"])
            recorder.step(action, reward, intervened, obs, step_info)
            self._encode(obs, prefixes)  # in the wait for the next period, as the replan below
            if self._reset_request.is_set():
                truncated = True
            if not (intervened or terminated or truncated):
                self.actor.prepare(obs)  # a replan's chunk is computed here, in the wait for the next period
            if schedule is not None:
                schedule.wait()
        success = bool(info.get("success", False))
        failure = None if success else info.get("failure_mode") or ("reset" if self._reset_request.is_set() else None)
        episode_info: dict = {"policy_version": self.actor.policy_version}
        if judged_by is not None:
            episode_info["judged_by"] = judged_by
        record = recorder.finish(terminated, truncated, success, failure, episode_info)
        if prefixes:
            record.prefix = {name: torch.cat([p[name] for p in prefixes]) for name in prefixes[0]}  # (T + 1, ...)
        self.learner.add_episode(self.episode_index, record)
        self.learner.checkpoint()  # written by the learner at its next iteration boundary: the loop never waits
        outcome = EpisodeOutcome(
            episode=self.episode_index,
            episode_id=episode_id,
            env_steps=self.env_steps,
            wall_s=self.wall_s,
            length=record.length,
            success=success,
            autonomous_success=success and not record.interventions.any(),
            intervened=bool(record.interventions.any()),
            intervention_steps=int(record.interventions.sum()),
            failure_mode=failure,
            policy_version=self.actor.policy_version,
            seed=seed,
        )
        self.episode_index += 1
        return self.metrics.add_episode(outcome, self.learner.stats())

    def _encode(self, obs: dict, prefixes: list[dict[str, torch.Tensor]] | None) -> None:
        """The observation's prefix pass for the learner's cache, when the run ships them."""
        if prefixes is not None:
            prefixes.append(self.actor.encode(obs, getattr(torch, str(self.cfg.ship_prefix_dtype))))

    def _hold(self) -> None:
        hold = getattr(self.env, "hold", None)
        if callable(hold):
            hold()

    def _choose(self, obs: dict) -> tuple[np.ndarray, bool]:
        override = None if self.intervener is None else self.intervener.action(obs)
        if override is not None:
            self.actor.interrupt()
            return np.asarray(override, dtype=np.float32), True
        return self.actor.act(obs), False

    def _pace(self) -> None:
        """Keep a fixed ratio of learner updates to env steps once learning has started, so neither a fast sim
        nor a slow learner changes how much the policy learns per step. A reset request or a stop ends the wait
        (a paused run's learner makes no updates)."""
        ratio = self.cfg.updates_per_env_step
        if ratio is None or not self.learner.ready():
            return
        if self._pacing_origin is None:
            self._pacing_origin = (self.env_steps, self.learner.iteration)
            self._pacing_started = time.monotonic()
        start_steps, start_iteration = self._pacing_origin
        owed = start_iteration + ratio * (self.env_steps - start_steps)
        if self.learner.iteration >= owed:
            return
        waited_from = time.monotonic()
        while (
            self.learner.iteration < owed
            and not self._stop.is_set()
            and not self._reset_request.is_set()
            and self.learner.error is None
        ):
            time.sleep(0.001)
        self.pacing_held_s += time.monotonic() - waited_from

    def pacing(self) -> dict | None:
        """The pacing's figures for a status: the ratio kept, and the share of the time since pacing began that
        the loop waited for the learner (None when the run does not pace)."""
        ratio = self.cfg.updates_per_env_step
        if ratio is None:
            return None
        since = 0.0 if self._pacing_started is None else time.monotonic() - self._pacing_started
        return {
            "updates_per_env_step": ratio,
            "held_s": round(self.pacing_held_s, 3),
            "held_share": min(self.pacing_held_s / since, 1.0) if since > 0 else 0.0,
        }
