"""MCAP episode logs: one file per episode, the durable record from which replay can be rebuilt.

Files open in Foxglove. Topics and encodings (log time is the step clock: observation and step t
at t * step_period_s, 100 ms at 10 Hz, counted from 0; every JSON record also has "wall_time",
unix seconds when written):

- `/camera/<view>`  foxglove.CompressedImage (protobuf), one per observation s_0..s_T; png by
  default (lossless: frames are rebuilt bit-exact), jpeg/webp as a writer option.
- `/tf`             foxglove.FrameTransform (protobuf), "world" -> "ee" from state[0:3] and the
  state's wxyz quaternion state[3:7] (reordered to Foxglove's x, y, z, w).
- `/observation`    JSON {t, time_s, wall_time, instruction, state[8]} per observation.
- `/step`           JSON {t, time_s, wall_time, action[7], state[8], reward, intervention,
  success, failure_mode, policy_version, info} per executed step t = 0..T-1; a noisy scripted
  demonstration keeps the expert's noiseless action under info.expert_action (the DART label).
- `/proposals`      JSON {t, views, shape [V, K, P], masks, valid [V][K]} per annotated frame;
  masks is base64 of the (V, K, P) float32 little-endian array in C order (exact, and zstd
  compresses the mostly-0/1 values well).
- `/episode`        JSON, logged once at close (log time 0): the writer's meta dict (episode_id,
  task, method, is_demonstration, seed, instruction, ...) plus format, version, views,
  image_format, step_period_ns, action_dim, length, terminated, truncated, success,
  failure_mode, interventions, return, proposal_frames, info (EpisodeRecord.info) and the
  wall-clock start and close times. The same JSON is the MCAP metadata record "episode"
  (key "json"), which `read_episode_summary` reads without touching any message.

Crash safety: a writer streams into `<name>.mcap.partial` and renames it to `<name>.mcap` only in
`close`; `load_episodes` reads only `*.mcap` and `list_unfinished` reports the `.partial` files.
JSON turns numpy values into lists/numbers, tuples into lists and dict keys into strings, so info
and meta dicts round-trip exactly when they are made of JSON types.

Writing: `EpisodeLogWriter(path, meta)` (streaming) or `write_episode(path, record, meta)`.
Reading: `read_episode(path) -> LoadedEpisode(path, record, meta, steps)`,
`read_episode_summary(path) -> EpisodeSummary`, `read_proposals(path)`, `read_steps(path) -> (meta, steps)`,
`load_episodes(directory) -> (records, errors)`. Editing: `update_proposals(path, proposals)` (one save of a
log at a time; `proposals_revision` counts them, a stale one raises `StaleProposals`).
"""

from graft_core.episode_log.directory import list_episode_logs, list_unfinished, load_episodes, load_summaries
from graft_core.episode_log.edit import StaleProposals, proposals_lock, proposals_revision, update_proposals
from graft_core.episode_log.errors import EpisodeLogError
from graft_core.episode_log.format import EXPERT_ACTION_KEY, EpisodeLogConfig, camera_topic, episode_log_path
from graft_core.episode_log.reader import (
    EpisodeSummary,
    LoadedEpisode,
    read_episode,
    read_episode_summary,
    read_proposals,
    read_steps,
)
from graft_core.episode_log.writer import EpisodeLogWriter, write_episode

__all__ = [
    "EXPERT_ACTION_KEY",
    "EpisodeLogConfig",
    "EpisodeLogError",
    "EpisodeLogWriter",
    "EpisodeSummary",
    "LoadedEpisode",
    "camera_topic",
    "episode_log_path",
    "list_episode_logs",
    "list_unfinished",
    "load_episodes",
    "load_summaries",
    "read_episode",
    "read_episode_summary",
    "read_proposals",
    "read_steps",
    "update_proposals",
    "StaleProposals",
    "proposals_lock",
    "proposals_revision",
    "write_episode",
]
