"""Streaming writer of one episode's MCAP log: `<name>.mcap.partial` while open, `<name>.mcap` once closed."""

from __future__ import annotations

import os
import time
from pathlib import Path

import foxglove
import numpy as np
from foxglove.channels import CompressedImageChannel, FrameTransformChannel
from foxglove.mcap import MCAPCompression, MCAPWriteOptions
from foxglove.messages import CompressedImage, FrameTransform, Quaternion, Timestamp, Vector3

from graft_core.episode_log import format as fmt
from graft_core.episode_log.codec import dumps, encode_image, encode_proposals, to_json_value
from graft_core.types import EpisodeRecord, ProposalMasks


def json_channel(topic: str, schema: dict, context: foxglove.Context) -> foxglove.Channel:
    """A JSON channel with a named jsonschema, so Foxglove can plot its fields."""
    return foxglove.Channel(
        topic,
        schema=foxglove.Schema(name=schema["title"], encoding="jsonschema", data=dumps(schema)),
        message_encoding="json",
        context=context,
    )


def _stamp(log_time_ns: int) -> Timestamp:
    return Timestamp(sec=log_time_ns // 1_000_000_000, nsec=log_time_ns % 1_000_000_000)


class EpisodeLogWriter:
    """Writes one episode while it runs.

    Call order: `write_step(t, ...)` for t = 0..T-1 (each logs observation s_t and the step taken
    from it), `write_final_observation(s_T)`, `write_proposals(t, masks)` any time after s_t has
    been written, then `close(...)`. Until `close` the file is `<name>.mcap.partial`; `close`
    fsyncs it and renames it to `<name>.mcap` in one atomic step, so a killed process leaves every
    finished episode readable and never a half file with a finished name.

    `meta` must hold "episode_id" and may hold anything JSON-able (task, method, is_demonstration,
    seed, ...); it comes back from the reader as part of the episode's meta dict. Each writer logs
    through its own foxglove Context, so writers never see each other's (or a live server's) channels.
    """

    def __init__(self, path: str | Path, meta: dict, config: fmt.EpisodeLogConfig | None = None) -> None:
        self.path = Path(path)
        if not self.path.name.endswith(fmt.LOG_SUFFIX):
            raise ValueError(f"an episode log path must end with {fmt.LOG_SUFFIX}: {self.path}")
        if self.path.exists():
            raise FileExistsError(f"episode log already exists: {self.path}")
        meta = to_json_value(dict(meta))
        if "episode_id" not in meta:
            raise ValueError("meta must contain 'episode_id'")
        clash = fmt.RESERVED_META_KEYS & meta.keys()
        if clash:
            raise ValueError(f"meta may not set keys the writer fills in: {sorted(clash)}")
        meta.setdefault("is_demonstration", False)
        self.config = config or fmt.EpisodeLogConfig()
        self.partial_path = fmt.partial_path(self.path)
        self._meta = meta
        self._period_ns = fmt.step_period_ns(self.config)
        self._started = time.time()

        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._context = foxglove.Context()
        self._mcap = foxglove.open_mcap(
            self.partial_path,
            allow_overwrite=True,  # a stale .partial is an abandoned attempt, never a finished episode
            context=self._context,
            # No compression threads: the actor shares the machine's cores with the learner and sim.
            writer_options=MCAPWriteOptions(compression=MCAPCompression.Zstd, compression_threads=0),
        )
        self._tf = FrameTransformChannel(fmt.TF_TOPIC, context=self._context)
        self._observation = json_channel(fmt.OBSERVATION_TOPIC, fmt.OBSERVATION_SCHEMA, self._context)
        self._step = json_channel(fmt.STEP_TOPIC, fmt.STEP_SCHEMA, self._context)
        self._proposals = json_channel(fmt.PROPOSALS_TOPIC, fmt.PROPOSALS_SCHEMA, self._context)
        self._episode = json_channel(fmt.EPISODE_TOPIC, fmt.EPISODE_SCHEMA, self._context)
        self._cameras: dict[str, CompressedImageChannel] = {}  # view -> channel, made at s_0

        self._num_steps = 0
        self._num_frames = 0
        self._final_written = False
        self._closed = False
        self._action_dim: int | None = None
        self._interventions = 0
        self._return = 0.0
        self._proposal_frames: set[int] = set()

    @property
    def num_steps(self) -> int:
        return self._num_steps

    def write_step(
        self,
        t: int,
        obs: dict,
        action: np.ndarray,
        reward: float,
        intervention: bool,
        info: dict | None = None,
    ) -> None:
        """Log observation s_t and the step taken from it.

        `info` keys "success", "failure_mode" and "policy_version" become fields of the step
        record; the rest is kept under "info" (the reader returns it in `LoadedEpisode.steps`).
        """
        self._check_open()
        if self._final_written:
            raise RuntimeError("write_step after write_final_observation")
        if t != self._num_steps:
            raise ValueError(f"steps must be written in order: expected t={self._num_steps}, got {t}")
        action = np.asarray(action, dtype=np.float32).reshape(-1)  # (A,)
        if self._action_dim is None:
            self._action_dim = action.shape[0]
        elif action.shape[0] != self._action_dim:
            raise ValueError(f"action has {action.shape[0]} values, earlier steps had {self._action_dim}")
        state = self._write_observation(t, obs)
        reward = float(np.float32(reward))
        info = dict(info or {})
        record = {
            "t": t,
            "time_s": fmt.step_time_ns(t, self._period_ns) / 1e9,
            "wall_time": time.time(),
            "action": action.tolist(),
            "state": state.tolist(),
            "reward": reward,
            "intervention": bool(intervention),
            "success": bool(info.pop("success", False)),
            "failure_mode": info.pop("failure_mode", None),
            "policy_version": info.pop("policy_version", None),
            "info": info,
        }
        self._step.log(dumps(record), log_time=fmt.step_time_ns(t, self._period_ns))
        self._num_steps += 1
        self._interventions += int(bool(intervention))
        self._return += reward

    def write_final_observation(self, obs: dict) -> None:
        """Log s_T, the observation after the last step (bootstrap target of a truncated episode)."""
        self._check_open()
        if self._final_written:
            raise RuntimeError("the final observation is already written")
        self._write_observation(self._num_steps, obs)
        self._final_written = True

    def write_proposals(self, t: int, proposals: ProposalMasks) -> None:
        """Log the proposal masks of frame t (already written); a later write for t replaces it."""
        self._check_open()
        if not 0 <= t < self._num_frames:
            raise ValueError(f"proposals for frame {t}, but only frames 0..{self._num_frames - 1} exist")
        record = encode_proposals(t, proposals, self._meta["views"])
        self._proposals.log(dumps(record), log_time=fmt.step_time_ns(t, self._period_ns))
        self._proposal_frames.add(t)

    def close(
        self,
        terminated: bool,
        truncated: bool,
        success: bool = False,
        failure_mode: str | None = None,
        info: dict | None = None,
    ) -> Path:
        """Write the outcome, finish the file and rename it to its final name; returns that path.

        `info` is the episode's info dict (EpisodeRecord.info); `failure_mode`, when given, is
        also stored in it under "failure_mode".
        """
        self._check_open()
        if not self._final_written:
            raise RuntimeError("write_final_observation(s_T) must come before close")
        info = to_json_value(dict(info or {}))
        if failure_mode is not None:
            info["failure_mode"] = failure_mode
        episode = {
            "format": fmt.FORMAT_NAME,
            "version": fmt.FORMAT_VERSION,
            **self._meta,
            "image_format": self.config.image_format,
            "step_period_ns": self._period_ns,
            "action_dim": self._action_dim or fmt.ACTION_DIM,
            "length": self._num_steps,
            "terminated": bool(terminated),
            "truncated": bool(truncated),
            "success": bool(success),
            "failure_mode": failure_mode,
            "interventions": self._interventions,
            "return": self._return,
            "proposal_frames": sorted(self._proposal_frames),
            "info": info,
            "started_wall_time": self._started,
            "closed_wall_time": time.time(),
        }
        data = dumps(episode)
        self._episode.log(data, log_time=0)  # at the start, where Foxglove shows it first
        self._mcap.write_metadata(fmt.EPISODE_METADATA_NAME, {"json": data.decode("utf-8")})
        self._mcap.close()
        self._closed = True
        if self.path.exists():
            raise FileExistsError(f"episode log appeared while writing: {self.path} (kept {self.partial_path})")
        publish(self.partial_path, self.path)
        return self.path

    def discard(self) -> None:
        """Abandon the episode: close and delete the `.partial` file."""
        if self._closed:
            return
        self._mcap.close()
        self._closed = True
        self.partial_path.unlink(missing_ok=True)

    def _check_open(self) -> None:
        if self._closed:
            raise RuntimeError(f"episode log writer for {self.path} is closed")

    def _write_observation(self, t: int, obs: dict) -> np.ndarray:
        images: dict[str, np.ndarray] = obs["images"]
        if not self._cameras:
            self._meta["views"] = list(images)
            self._meta.setdefault("instruction", str(obs["instruction"]))
            for view in images:
                self._cameras[view] = CompressedImageChannel(fmt.camera_topic(view), context=self._context)
        elif set(images) != set(self._cameras):
            raise ValueError(f"observation views {sorted(images)} differ from s_0's {sorted(self._cameras)}")
        state = np.asarray(obs["state"], dtype=np.float32).reshape(-1)  # (8,)
        if state.shape != (8,):
            raise ValueError(f"state must have 8 values, got {state.shape}")
        log_time = fmt.step_time_ns(t, self._period_ns)
        stamp = _stamp(log_time)
        for view, channel in self._cameras.items():
            data = encode_image(np.asarray(images[view]), self.config)
            message = CompressedImage(timestamp=stamp, frame_id=view, data=data, format=self.config.image_format)
            channel.log(message, log_time=log_time)
        ee_pos_world, quat_wxyz = state[0:3], state[3:7]
        self._tf.log(
            FrameTransform(
                timestamp=stamp,
                parent_frame_id=fmt.WORLD_FRAME,
                child_frame_id=fmt.EE_FRAME,
                translation=Vector3(x=float(ee_pos_world[0]), y=float(ee_pos_world[1]), z=float(ee_pos_world[2])),
                # Foxglove orders quaternions x, y, z, w; the state contract is w, x, y, z.
                rotation=Quaternion(
                    x=float(quat_wxyz[1]), y=float(quat_wxyz[2]), z=float(quat_wxyz[3]), w=float(quat_wxyz[0])
                ),
            ),
            log_time=log_time,
        )
        record = {
            "t": t,
            "time_s": log_time / 1e9,
            "wall_time": time.time(),
            "instruction": str(obs["instruction"]),
            "state": state.tolist(),
        }
        self._observation.log(dumps(record), log_time=log_time)
        self._num_frames = t + 1
        return state


def publish(tmp_path: Path, path: Path) -> None:
    """fsync `tmp_path`, rename it to `path` atomically and fsync the folder so the rename lasts."""
    with open(tmp_path, "rb+") as f:
        os.fsync(f.fileno())
    os.replace(tmp_path, path)
    try:
        dir_fd = os.open(path.parent, os.O_RDONLY)
    except OSError:  # platforms without directory handles
        return
    try:
        os.fsync(dir_fd)
    finally:
        os.close(dir_fd)


def write_episode(
    path: str | Path,
    record: EpisodeRecord,
    meta: dict | None = None,
    config: fmt.EpisodeLogConfig | None = None,
) -> Path:
    """Log a whole EpisodeRecord (episode_id and is_demonstration come from the record)."""
    meta = {**(meta or {}), "episode_id": record.episode_id, "is_demonstration": record.is_demonstration}
    writer = EpisodeLogWriter(path, meta, config)
    try:
        last = record.length - 1
        for t in range(record.length):
            step_info = (
                {"success": record.success, "failure_mode": record.info.get("failure_mode")} if t == last else {}
            )
            if record.expert_actions is not None:
                step_info[fmt.EXPERT_ACTION_KEY] = np.asarray(record.expert_actions[t], dtype=np.float32).tolist()
            writer.write_step(
                t,
                record.observations[t],
                record.actions[t],
                float(record.rewards[t]),
                bool(record.interventions[t]),
                step_info,
            )
        writer.write_final_observation(record.observations[record.length])
        for t in sorted(record.proposals):
            writer.write_proposals(t, record.proposals[t])
        return writer.close(
            record.terminated,
            record.truncated,
            success=record.success,
            failure_mode=record.info.get("failure_mode"),
            info=record.info,
        )
    except BaseException:
        writer.discard()
        raise
