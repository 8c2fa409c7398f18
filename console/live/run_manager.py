"""The console's one run manager: owns the running adaptation run, its threads and its environment.

The runtime's episode loop runs in its own thread (`graft-episodes`) and the learner in a child process
the runtime supervises, so web requests and the viser stream never wait on either, and the loop's
Python never starves the learner. Everything the browser
does to the robot goes through here: start, pause, resume, stop; take over, drive, hand back; mark
the episode a success or a failure; reset it. A person's verdict is applied by the `LiveEnv` wrapper
(it ends the episode at the next step and becomes its outcome) and appended to `verdicts.jsonl` once
its fate is known: with the episode it judged, and `applied` false when the episode ended another way
first (a reset, a stop).
The learner writes its checkpoint after every episode and when it stops, so a console run exports and
resumes like a `graft train` run.
"""

from __future__ import annotations

import dataclasses
import json
import re
import threading
import time
import traceback
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

import sim
from console.live.grounding_meter import GroundingMeter
from console.live.live_env import EpisodeEnded, LiveEnv, LiveFrame, Verdict
from console.live.ray_workers import RayWorkers, worker_summary
from console.live.teleop import Teleop
from console.run.factory import DEFAULT_TASK, Run, RunSpec, build_run
from graft_core.checkpoint import DEFAULT_PRIOR_DIR, EVALUATION_FILE, prior_frozen_success, prior_identity
from graft_core.config import METHODS
from graft_core.recipes import DEFAULT_RECIPE, RECIPES
from graft_core.runtime.interventions import OverrideChannel

RUN_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,63}$")
MAX_BUDGET_MIN = 24 * 60


class RunError(Exception):
    """A request the manager refuses; `status` is the HTTP status the API answers with."""

    def __init__(self, message: str, status: int = 409) -> None:
        super().__init__(message)
        self.status = status


@dataclass(frozen=True)
class ManagerConfig:
    """How the console builds runs (tests shrink these)."""

    runs_dir: Path = Path("runs")
    prior_dir: str = str(DEFAULT_PRIOR_DIR)
    demos_dir: str | None = None  # shared demonstrations; None: each run records its own
    num_demos: int = 10
    realtime_hz: float = 10.0  # console mode: the control loop runs in real time
    # The loop waits whenever the learner has made fewer updates per env step than this (None: it never waits).
    # `graft console` holds it to console_cmd.CONSOLE_UPDATES_PER_ENV_STEP.
    updates_per_env_step: float | None = None
    max_episode_steps: int | None = None  # None: the task's default
    overrides: dict = field(default_factory=dict)  # run-config tweaks passed to RunSpec.overrides
    learner: str = "process"  # RunSpec.learner: "thread" keeps it in this process (tests that look inside)
    backbone_path: str = ""  # RunSpec.backbone_path: where the prior's pretrained backbone is ("": as it says)
    device: str = "cpu"  # RunSpec.device
    # "ray": the learner and workers 1..N-1 in Ray actors (console.live.ray_workers), this console's own robot
    # worker 0; "local": one worker, the learner as `learner` says.
    backend: str = "local"
    workers: int = 1
    ray_address: str | None = None  # join this Ray cluster (None: a loopback node of this machine)


@dataclass
class StartRequest:
    task: str = DEFAULT_TASK
    method: str = "graft"
    recipe: str = DEFAULT_RECIPE
    budget_minutes: float = 45.0
    simulated_human: bool = False
    name: str | None = None
    seed: int = 0


class RunManager:
    """At most one live run at a time; every public method is safe to call from any thread."""

    def __init__(self, config: ManagerConfig) -> None:
        self.config = config
        self.config.runs_dir.mkdir(parents=True, exist_ok=True)
        self._lock = threading.RLock()
        self.state = "idle"  # idle, starting, running, paused, stopping, finished, failed
        self.error: str | None = None
        self.run: Run | None = None
        self.live: LiveEnv | None = None
        self.teleop: Teleop | None = None
        self.grounding: GroundingMeter | None = None  # the live run's anchors on the task's regions
        self.ray_workers: RayWorkers | None = None  # a Ray run's learner and remote workers
        self.name: str | None = None
        self.request: StartRequest | None = None
        self.started_at: float | None = None
        self._thread: threading.Thread | None = None
        self._stop_requested = threading.Event()
        self.listeners: list[Any] = []  # callables(event: str) told about state changes
        # The live run's prior fingerprints, taken once: `status`, polled every second, only reads the small
        # evaluation.json against them. The run acts with the weights it loaded, whatever the folder holds later.
        self._run_prior: tuple[Run, dict[str, str]] | None = None

    # ----- lifecycle -------------------------------------------------------------------------------------
    def start(self, request: StartRequest) -> dict:
        self._check_request(request)
        name = request.name or f"{request.task}-{request.method}-{time.strftime('%Y%m%d-%H%M%S')}"
        if not RUN_NAME.fullmatch(name):
            raise RunError(f"run name {name!r}: use 1-64 letters, digits, '_', '.' or '-'", 422)
        with self._lock:
            if self.state in ("starting", "running", "paused", "stopping"):
                raise RunError(f"run {self.name!r} is {self.state}; stop it before starting another")
            self.name, self.request, self.state, self.error = name, request, "starting", None
            self.run = self.live = self.teleop = self.grounding = self.ray_workers = None
            self._stop_requested.clear()
            self._thread = threading.Thread(target=self._main, name="graft-episodes", daemon=True)
            self._thread.start()
        self._notify("state")
        return self.status()

    def stop(self, wait: float = 30.0) -> dict:
        with self._lock:
            if self.state not in ("starting", "running", "paused"):
                raise RunError(f"no run to stop (state {self.state})")
            self.state = "stopping"
            self._stop_requested.set()
            run, live = self.run, self.live
        if run is not None:
            run.runtime.stop()
        if live is not None:
            live.release()
        self._notify("state")
        thread = self._thread
        if thread is not None and wait > 0:
            thread.join(wait)
        return self.status()

    def pause(self) -> dict:
        with self._lock:
            if self.state != "running":
                raise RunError(f"only a running run can pause (state {self.state})")
            self.live.pause()
            self.run.runtime.learner.pause()
            if self.ray_workers is not None:
                self.ray_workers.pause()
            self.state = "paused"
        self._notify("state")
        return self.status()

    def resume(self) -> dict:
        with self._lock:
            if self.state != "paused":
                raise RunError(f"only a paused run can resume (state {self.state})")
            self.run.runtime.learner.resume()
            if self.ray_workers is not None:
                self.ray_workers.resume()
            self.live.resume()
            self.state = "running"
        self._notify("state")
        return self.status()

    def _check_request(self, request: StartRequest) -> None:
        if request.task not in sim.TASKS:
            raise RunError(f"unknown task {request.task!r}; expected one of {sorted(sim.TASKS)}", 422)
        if request.method not in METHODS:
            raise RunError(f"unknown method {request.method!r}; expected one of {sorted(METHODS)}", 422)
        if request.recipe not in RECIPES:
            raise RunError(f"unknown recipe {request.recipe!r}; expected one of {sorted(RECIPES)}", 422)
        if not 0 < request.budget_minutes <= MAX_BUDGET_MIN:
            raise RunError(f"budget_minutes must lie in (0, {MAX_BUDGET_MIN}], got {request.budget_minutes}", 422)
        if not Path(self.config.prior_dir, "config.json").is_file():
            raise RunError(f"no pretrained prior at {self.config.prior_dir}: run `graft pretrain` first", 503)

    def _main(self) -> None:
        request = self.request
        try:
            run = self._build(request)
            with self._lock:
                if self._stop_requested.is_set():
                    self.state = "finished"
                    return
                self.run = run
                self.state = "running"
                self.started_at = time.monotonic()
            self._notify("state")

            def on_episode(row: dict) -> None:
                self._notify("episode")

            run.runtime.run(max_seconds=request.budget_minutes * 60, on_episode=on_episode)
            with self._lock:
                self.state = "finished"
        except Exception as err:  # the browser shows it; the console process keeps serving
            with self._lock:
                self.state, self.error = "failed", f"{type(err).__name__}: {err}"
            traceback.print_exc()
        finally:
            if self.live is not None:
                self.live.close()
            if self.ray_workers is not None:
                try:
                    self.ray_workers.stop()
                except Exception:  # the run has ended; what its workers logged is on disk
                    traceback.print_exc()
            self._notify("state")

    def _build(self, request: StartRequest) -> Run:
        cfg = self.config
        run_dir = cfg.runs_dir / self.name
        spec = RunSpec(
            task=request.task,
            method=request.method,
            recipe=request.recipe,
            seed=request.seed,
            prior_dir=cfg.prior_dir,
            demos_dir=cfg.demos_dir,
            num_demos=cfg.num_demos,
            simulated_human=request.simulated_human,
            realtime_hz=cfg.realtime_hz,
            updates_per_env_step=cfg.updates_per_env_step,
            learner=cfg.learner,
            overrides=cfg.overrides,
            backbone_path=cfg.backbone_path,
            device=cfg.device,
        )
        period = 1.0 / cfg.realtime_hz if cfg.realtime_hz else None
        made: dict[str, LiveEnv] = {}

        def live_env(task: sim.LabTask, first_episode: int) -> LiveEnv:
            if cfg.max_episode_steps is not None:
                task.max_steps = cfg.max_episode_steps
            made["live"] = LiveEnv(
                task,
                period,
                first_episode=first_episode,
                on_verdict=lambda episode, verdict, applied: self._record_verdict(run_dir, episode, verdict, applied),
            )
            return made["live"]

        teleop = Teleop(
            OverrideChannel(), gripper_now=lambda: made["live"].gripper_command, on_expired=self._lease_expired
        )
        # A name that was run before goes on from its learner checkpoint.
        budget_steps = int(request.budget_minutes * 60 * (cfg.realtime_hz or 10.0))
        if cfg.backend == "ray":
            budget_s = request.budget_minutes * 60
            workers = RayWorkers(
                spec,
                run_dir,
                cfg.workers,
                budget_steps,
                budget_s,
                cfg.realtime_hz,
                cfg.max_episode_steps,
                cfg.ray_address,
            )
            with self._lock:
                self.ray_workers = workers  # stopped by _main whatever happens next
            local_spec, local_dir = workers.local_spec(spec), workers.local_dir()
            run = build_run(
                local_spec, local_dir, budget_steps, wrap_env=live_env, person=teleop, learner=workers.local_link()
            )
        else:
            run = build_run(spec, run_dir, budget_steps, wrap_env=live_env, person=teleop)
        live = made["live"]
        grounding = GroundingMeter(live, list(run.config.model.prefix.views))
        run.runtime.actor.chunk_listeners.append(grounding.observe)
        with self._lock:
            self.live, self.teleop, self.grounding = live, teleop, grounding
        return run

    # ----- intervention ----------------------------------------------------------------------------------
    def _live_run(self) -> tuple[Run, LiveEnv, Teleop]:
        with self._lock:
            if self.state not in ("running", "paused") or self.run is None:
                raise RunError(f"no live run (state {self.state})")
            return self.run, self.live, self.teleop

    def take_over(self, owner: str, lease_s: float | None = None) -> dict:
        """The person drives from the next step; the gripper holds the command the robot last executed.

        With `lease_s`, control returns to the policy once the driver sends nothing (no drive command,
        no heartbeat) for that long (the web dashboard's tabs take over so)."""
        _, live, teleop = self._live_run()
        gripper = live.gripper_command
        self._guard(teleop.take_over, owner, gripper, lease_s)
        self._notify("driver")
        return {**self.driver(), "gripper": gripper}

    def heartbeat(self, owner: str) -> dict:
        _, _, teleop = self._live_run()
        self._guard(teleop.heartbeat, owner)
        return self.driver()

    def _lease_expired(self, owner: str) -> None:
        self._notify("driver")

    def hand_back(self, owner: str) -> dict:
        _, _, teleop = self._live_run()
        self._guard(teleop.hand_back, owner)
        self._notify("driver")
        return self.driver()

    def command(self, owner: str, action: np.ndarray) -> dict:
        _, _, teleop = self._live_run()
        self._guard(teleop.command, owner, action)
        return self.driver()

    def set_goal(self, owner: str, pos: np.ndarray, quat_wxyz: np.ndarray | None) -> dict:
        _, _, teleop = self._live_run()
        self._guard(teleop.set_goal, owner, pos, quat_wxyz)
        return self.driver()

    def set_gripper(self, owner: str, value: float) -> dict:
        _, _, teleop = self._live_run()
        self._guard(teleop.set_gripper, owner, value)
        return self.driver()

    def mark(self, owner: str, success: bool) -> dict:
        run, live, teleop = self._live_run()
        if teleop.owner not in (None, owner):
            raise RunError(f"{teleop.owner} is driving the robot; only they can judge this episode")
        try:
            episode = live.set_verdict(Verdict(bool(success), owner))
        except EpisodeEnded as err:
            raise RunError(str(err), 409) from err
        return {"episode": episode, "success": bool(success), "by": owner}

    def _record_verdict(self, run_dir: Path, episode: int, verdict: Verdict, applied: bool) -> None:
        """Called by the environment's thread once the verdict was applied, or dropped with its episode."""
        record = {
            "episode": episode,
            "success": verdict.success,
            "by": verdict.owner,
            "applied": applied,
            "wall_time": time.time(),
        }
        try:
            with (Path(run_dir) / "verdicts.jsonl").open("a") as f:
                f.write(json.dumps(record) + "\n")
        except OSError:  # the episode's own log records the verdict (judged_by); the run goes on
            traceback.print_exc()
        self._notify("verdict")

    def reset_episode(self, owner: str) -> dict:
        run, live, teleop = self._live_run()
        if teleop.owner not in (None, owner):
            raise RunError(f"{teleop.owner} is driving the robot; only they can reset the episode")
        run.runtime.request_reset()
        live.wake()  # a paused run resets now, and stays paused at the next episode's start
        return {"episode": run.runtime.episode_index, "reset": True, "paused": live.paused}

    def driver(self) -> dict:
        teleop = self.teleop
        return {"owner": None if teleop is None else teleop.owner}

    # ----- workers (a Ray run has several; worker 0 is this console's own robot) ----------------------------
    def workers(self) -> list[dict]:
        """Every worker's summary: episodes, rolling success, policy version, who drives it."""
        with self._lock:
            run, live, teleop, remote = self.run, self.live, self.teleop, self.ray_workers
        if run is None or live is None:
            return []
        return [worker_summary(0, run, live, teleop), *([] if remote is None else remote.summaries())]

    def worker_history(self, worker: int) -> list[dict]:
        """A worker's finished episodes (the metrics rows the console plots)."""
        if worker == 0:
            self._live_run()
            return self.history()
        return self._remote_call(worker, "history", 0)

    def worker_control(self, worker: int, verb: str, owner: str, value: Any = None) -> dict:
        """Take over, drive, renew or hand back any worker: `verb` one of CONTROL_VERBS, `value` the lease
        (take_over) or the action (command)."""
        if worker == 0:
            local = {"take_over": self.take_over, "hand_back": self.hand_back, "heartbeat": self.heartbeat}
            if verb == "command":
                return self.command(owner, np.asarray(value, dtype=np.float64))
            return local[verb](owner, value) if verb == "take_over" else local[verb](owner)
        answer = self._remote_call(worker, "control", verb, owner, value)
        if "error" in answer:
            raise RunError(answer["error"], int(answer["status"]))
        if verb in ("take_over", "hand_back"):
            self._notify("driver")
        return answer

    def worker_camera(self, worker: int, view: str) -> np.ndarray:
        """A worker's latest camera image of `view` (H, W, 3) uint8."""
        if worker == 0:
            frame = self.frame
            image = None if frame is None else frame.obs["images"].get(view)
        else:
            image = self._remote_call(worker, "camera", view)
        if image is None:
            raise RunError(f"worker {worker} has no {view!r} image (views: the run's status lists them)", 404)
        return image

    def _remote_call(self, worker: int, method: str, *args: Any) -> Any:
        self._live_run()
        remote = self.ray_workers
        if remote is None or worker not in remote.remote:
            count = 1 if remote is None else remote.count
            raise RunError(f"no worker {worker}: this run has {count} (0 to {count - 1})", 404)
        try:
            return remote.call(worker, method, *args)
        except ConnectionError as err:
            raise RunError(str(err), 409) from err

    @staticmethod
    def _guard(fn: Any, *args: Any) -> None:
        try:
            fn(*args)
        except PermissionError as err:
            raise RunError(str(err), 409) from err
        except ValueError as err:
            raise RunError(str(err), 422) from err

    # ----- reading -----------------------------------------------------------------------------------------
    @property
    def frame(self) -> LiveFrame | None:
        live = self.live
        return None if live is None else live.frame

    def _prior_success(self, run: Run) -> float | None:
        """The frozen success of the run's method on its task from its prior (None where not measured)."""
        if not Path(run.spec.prior_dir, EVALUATION_FILE).is_file():
            return None  # nothing to check the fingerprints against: no hashing
        if self._run_prior is None or self._run_prior[0] is not run:
            self._run_prior = (run, prior_identity(run.spec.prior_dir))
        return prior_frozen_success(run.spec.prior_dir, run.spec.method, self._run_prior[1]).get(run.spec.task)

    def status(self) -> dict:
        with self._lock:
            run, live, state, request, teleop = self.run, self.live, self.state, self.request, self.teleop
        if teleop is not None:
            teleop.expire_lease()  # also while paused, when no step asks
        status: dict[str, Any] = {
            "state": state,
            "run": self.name,
            "error": self.error,
            "request": None if request is None else dataclasses.asdict(request),
            "driver": self.driver()["owner"],
        }
        if run is not None:
            runtime = run.runtime
            learner = runtime.learner.stats()
            status["prior_success"] = self._prior_success(run)
            status.update(
                episode=runtime.episode_index,
                env_steps=runtime.env_steps,
                wall_s=runtime.wall_s,
                policy_version=runtime.actor.policy_version,
                # The critics' value of the chunk in use (None until the actor holds their weights).
                chunk_value=None if runtime.actor.last_chunk is None else runtime.actor.last_chunk.value,
                # How many samples the critics chose it from (1: the policy's one sample; ActorConfig.candidates).
                chunk_candidates=1 if runtime.actor.last_chunk is None else runtime.actor.last_chunk.candidates,
                # The ratio of learner updates to env steps the loop keeps, and how long it waited for it.
                pacing=runtime.pacing(),
                rolling=runtime.metrics.rolling(),
                learner=learner,
                replay={k.removeprefix("replay/"): int(v) for k, v in learner.items() if k.startswith("replay/")},
                views=list(run.config.model.prefix.views),
                patch_grid=run.config.model.prefix.image_size // run.config.model.prefix.patch_size,
            )
        if self.grounding is not None:
            status["grounding"] = self.grounding.figures()
        if self.ray_workers is not None:
            status["workers"] = self.workers()
        if live is not None:
            frame = live.frame
            status["episode_step"] = None if frame is None else frame.episode_step
            status["control"] = control_figures(live)
            status["gripper"] = live.gripper_command  # the gripper command the robot last executed
        return status

    def history(self) -> list[dict]:
        run = self.run
        return [] if run is None else list(run.runtime.metrics.history)

    def list_runs(self) -> list[dict]:
        runs = []
        for spec_path in sorted(self.config.runs_dir.glob("*/run.json")):
            name = spec_path.parent.name
            if not RUN_NAME.fullmatch(name):
                continue  # a folder the API could not open by name
            try:
                spec = json.loads(spec_path.read_text())
            except (OSError, ValueError):
                continue
            if not isinstance(spec, dict):
                continue
            episodes = spec_path.parent / "episodes"
            count = len(list(episodes.glob("*.mcap"))) if episodes.is_dir() else 0
            live = self.state if name == self.name else "stopped"
            runs.append(
                {"name": name, "task": spec.get("task"), "method": spec.get("method"), "episodes": count, "state": live}
            )
        return runs

    def run_dir(self, name: str) -> Path:
        if not RUN_NAME.fullmatch(name):
            raise RunError(f"bad run name {name!r}", 422)
        path = self.config.runs_dir / name
        if not (path / "run.json").is_file():
            raise RunError(f"unknown run {name!r}", 404)
        return path

    def live_learner(self, name: str) -> Any:
        """The learner of `name` if it is the live run (masks sent to it reach its replay), else None."""
        with self._lock:
            if self.run is not None and self.name == name and self.state in ("running", "paused"):
                return self.run.runtime.learner
        return None

    def _notify(self, event: str) -> None:
        for listener in list(self.listeners):
            try:
                listener(event)
            except Exception:  # a broken viewer must not stop the run
                traceback.print_exc()


def control_figures(live: LiveEnv) -> dict[str, float]:
    """Achieved control rate and step-period percentiles over the recent steps (ms)."""
    periods = np.asarray(live.step_periods, dtype=np.float64)
    if periods.size == 0:
        return {"rate_hz": 0.0, "p50_ms": 0.0, "p99_ms": 0.0, "samples": 0}
    return {
        "rate_hz": float(1.0 / periods.mean()),
        "p50_ms": float(np.percentile(periods, 50) * 1e3),
        "p99_ms": float(np.percentile(periods, 99) * 1e3),
        "samples": int(periods.size),
    }
