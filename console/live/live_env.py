"""The environment as the console sees it: a snapshot after every step, pausing, pacing and a person's verdict.

The runtime steps the environment in its own thread; viewers and API handlers never touch MuJoCo
themselves but read the latest `LiveFrame`, so a browser cannot stall or tear the control loop.

A pause holds the runtime in `hold()`, which it calls before it chooses each step's action: so an
action is never picked before a pause and executed after it (a person who takes over while paused
drives the very next step). A reset requested while paused (`wake()`) or a verdict ends the hold.

A verdict judges the running episode and is applied at its next step. Between an episode's last step and
the next reset there is no episode to judge: a verdict then is refused (`EpisodeEnded`), rather than
kept for an episode that has already ended or handed to the next one. A verdict accepted while the
runtime ends the episode another way (a reset request, a stop) is dropped. Either way `on_verdict`
learns its fate, with the index of the episode it judged.
"""

from __future__ import annotations

import collections
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import mujoco
import numpy as np

from sim import GeomPose

# MuJoCo cameras look along their -z with +y up; viser frustums look along +z with +y down.
_MJ_TO_VISER_CAMERA = np.diag([1.0, -1.0, -1.0])


@dataclass(frozen=True)
class CameraPose:
    pos_world: np.ndarray  # (3,)
    quat_wxyz: np.ndarray  # (4,) in viser's camera convention (looks along +z, +y down)
    fovy_rad: float


@dataclass(frozen=True)
class LiveFrame:
    """What the console shows of one control step (or the reset that began an episode)."""

    seq: int  # grows by one per published frame
    episode_step: int  # steps taken in the current episode
    obs: dict  # observation contract: images, instruction, state
    geoms: list[GeomPose]
    cameras: dict[str, CameraPose]
    target_pos: np.ndarray  # (3,) where the TCP is being driven
    episode: int = 0  # grows by one per episode reset (LiveEnv.episodes)
    wall_time: float = field(default_factory=time.time)

    @property
    def tcp_pos(self) -> np.ndarray:
        return np.asarray(self.obs["state"][:3], dtype=np.float64)

    @property
    def tcp_quat_wxyz(self) -> np.ndarray:
        return np.asarray(self.obs["state"][3:7], dtype=np.float64)


@dataclass(frozen=True)
class Verdict:
    """A person's judgement of the running episode: it ends the episode at the next step."""

    success: bool
    owner: str


class EpisodeEnded(Exception):
    """A verdict given when no episode is running (after an episode's last step, before the next reset)."""


# on_verdict(episode index, verdict, applied): applied is False when the episode ended another way first.
VerdictHook = Callable[[int, Verdict, bool], None]


class LiveEnv:
    """Wraps a LabTask for the runtime: publishes frames, holds while paused, paces, applies verdicts."""

    def __init__(
        self, env: Any, period_s: float | None, first_episode: int = 0, on_verdict: VerdictHook | None = None
    ) -> None:
        """`first_episode`: the runtime's index of the episode the first reset begins (a resumed run's)."""
        self.env, self.period_s = env, period_s
        self.first_episode, self.on_verdict = first_episode, on_verdict
        self._lock = threading.Lock()
        self._frame: LiveFrame | None = None
        self._seq = 0
        self._new_frame = threading.Condition(self._lock)
        self._running = threading.Event()
        self._running.set()
        self._release = threading.Event()
        self._wake = threading.Event()
        self._last_gripper: float | None = None  # the gripper command of the last executed action
        self._verdict: Verdict | None = None
        self._ended = True  # no episode to judge: before the first reset, and from an episode's last step on
        self.episodes = 0
        self._next_tick: float | None = None
        self._last_step_start: float | None = None
        self.step_periods: collections.deque[float] = collections.deque(maxlen=600)  # s between step starts
        # Beside each period, the step's index in its episode (0: its first step): where late steps fall.
        self.step_positions: collections.deque[int] = collections.deque(maxlen=600)
        self._episode_step = 0
        self.step_log: collections.deque[tuple[float, int]] = collections.deque(maxlen=50)  # (monotonic, seq)

    def __getattr__(self, name: str) -> Any:
        # Everything else (cameras, max_steps, recoverable, proposal_masks, ...) is the task's own.
        return getattr(self.env, name)

    # ----- control from the console ----------------------------------------------------------------------
    def pause(self) -> None:
        self._running.clear()

    def resume(self) -> None:
        self._running.set()

    @property
    def paused(self) -> bool:
        return not self._running.is_set()

    def release(self) -> None:
        """Unblock a paused step for good (the run is stopping)."""
        self._release.set()
        self._running.set()

    def wake(self) -> None:
        """End a pause's hold once, without resuming (the runtime has something to do: a reset)."""
        self._wake.set()

    @property
    def episode(self) -> int:
        """The runtime's index of the current (or, once ended, the last) episode."""
        return self.first_episode + max(self.episodes - 1, 0)

    def set_verdict(self, verdict: Verdict) -> int:
        """Judge the running episode at its next step; returns its index. Raises EpisodeEnded when none runs."""
        with self._lock:
            if self._ended:
                which = f"episode {self.episode} has ended" if self.episodes else "no episode has started"
                raise EpisodeEnded(f"{which}; judge the next episode once it is running")
            self._verdict = verdict
            return self.episode

    @property
    def gripper_command(self) -> float:
        """The gripper command the robot last executed (after a reset: the task's, open by default)."""
        last = self._last_gripper
        return float(getattr(self.env, "gripper_command", 1.0)) if last is None else last

    # ----- reading -----------------------------------------------------------------------------------------
    @property
    def frame(self) -> LiveFrame | None:
        return self._frame

    def wait_frame(self, after_seq: int, timeout: float) -> LiveFrame | None:
        """The first frame newer than `after_seq`, or None after `timeout` seconds."""
        with self._new_frame:
            self._new_frame.wait_for(lambda: self._seq > after_seq, timeout)
            return self._frame if self._seq > after_seq else None

    # ----- the gymnasium API the runtime calls -------------------------------------------------------------
    def reset(self, **kwargs: Any) -> tuple[dict, dict]:
        self._drop_pending_verdict()  # the runtime ended the episode before the verdict's step
        obs, info = self.env.reset(**kwargs)
        with self._lock:
            self.episodes += 1
            self._ended = False
        self._last_step_start = None
        self._last_gripper = None
        self._episode_step = 0
        self._publish(obs)
        return obs, info

    def hold(self) -> None:
        """Called by the runtime before it chooses an action: blocks while paused."""
        self._hold_while_paused()

    def step(self, action: np.ndarray) -> tuple[dict, float, bool, bool, dict]:
        self._pace()
        now = time.monotonic()
        if self._last_step_start is not None:
            self.step_periods.append(now - self._last_step_start)
            self.step_positions.append(self._episode_step)
        self._last_step_start = now
        self._episode_step += 1
        obs, reward, terminated, truncated, info = self.env.step(action)
        self._last_gripper = float(np.asarray(action, dtype=np.float64).reshape(-1)[6])
        with self._lock:
            verdict, self._verdict = self._verdict, None
            # From the episode's last step on, a verdict has nothing to judge (one set now could not apply).
            self._ended = verdict is not None or bool(terminated or truncated)
        if verdict is not None:
            # A person's verdict is the episode's outcome: success counts as the task's success signal.
            info = {**info, "success": verdict.success, "judged_by": verdict.owner}
            info["failure_mode"] = None if verdict.success else "judged failure"
            reward = 1.0 if verdict.success else float(reward)
            terminated, truncated = True, False
            self._report(verdict, applied=True)
        self._publish(obs)
        self.step_log.append((time.monotonic(), self._seq))
        return obs, reward, terminated, truncated, info

    def close(self) -> None:
        try:
            self._drop_pending_verdict()  # the run stopped before the verdict's step
        finally:
            self.on_verdict = None  # it refers to the run, which refers to this environment
            self.env.close()

    # ----- internals ---------------------------------------------------------------------------------------
    def _drop_pending_verdict(self) -> None:
        with self._lock:
            verdict, self._verdict = self._verdict, None
            self._ended = True
        if verdict is not None:
            self._report(verdict, applied=False)

    def _report(self, verdict: Verdict, applied: bool) -> None:
        if self.on_verdict is not None:
            self.on_verdict(self.episode, verdict, applied)

    def _hold_while_paused(self) -> None:
        if self._running.is_set():
            self._wake.clear()
            return
        while not self._running.wait(0.05):
            with self._lock:
                if self._verdict is not None or self._release.is_set() or self._wake.is_set():
                    break
        self._wake.clear()
        self._next_tick = None  # after a pause the schedule restarts: no burst of catch-up steps
        self._last_step_start = None

    def _pace(self) -> None:
        """Steps start on a fixed schedule; a late step moves the schedule instead of bursting to catch up."""
        if self.period_s is None:
            return
        now = time.monotonic()
        if self._next_tick is None or now - self._next_tick > self.period_s:
            self._next_tick = now
        elif self._next_tick > now:
            time.sleep(self._next_tick - now)
        self._next_tick += self.period_s

    def _publish(self, obs: dict) -> None:
        env = self.env
        frame_cameras = camera_poses(env)
        geoms = env.scene_geoms()
        target = np.asarray(getattr(env, "target_pos", obs["state"][:3]), dtype=np.float64).copy()
        with self._new_frame:
            self._seq += 1
            self._frame = LiveFrame(
                self._seq, int(getattr(env, "steps", 0)), obs, geoms, frame_cameras, target, episode=self.episodes
            )
            self._new_frame.notify_all()


def camera_poses(env: Any) -> dict[str, CameraPose]:
    """World pose and vertical field of view of each named camera, for drawing frustums."""
    model, data = env.model, env.data
    poses = {}
    quat = np.zeros(4)
    for cam_id in range(model.ncam):
        rot = data.cam_xmat[cam_id].reshape(3, 3) @ _MJ_TO_VISER_CAMERA
        mujoco.mju_mat2Quat(quat, rot.reshape(-1))
        poses[model.camera(cam_id).name] = CameraPose(
            data.cam_xpos[cam_id].copy(), quat.copy(), float(np.radians(model.cam_fovy[cam_id]))
        )
    return poses
