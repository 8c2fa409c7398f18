"""Names, schemas and clock of the episode log format: what a reader may rely on.

One MCAP file per episode. Topics (log time = step clock, see `step_time_ns`):

| topic             | encoding                         | one message per      |
|-------------------|----------------------------------|----------------------|
| /camera/<view>    | protobuf foxglove.CompressedImage | observation s_0..s_T |
| /tf               | protobuf foxglove.FrameTransform  | observation s_0..s_T |
| /observation      | json graft.Observation            | observation s_0..s_T |
| /step             | json graft.Step                   | step t = 0..T-1      |
| /proposals        | json graft.Proposals              | annotated frame      |
| /episode          | json graft.Episode                | episode (at close)   |

The /episode record is also stored as the MCAP metadata record "episode" (key "json"), which a
reader finds through the summary section without reading any message: that is the fast path for
listing episodes.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Literal

FORMAT_NAME = "graft.episode_log"
FORMAT_VERSION = 1

CAMERA_TOPIC_PREFIX = "/camera/"
TF_TOPIC = "/tf"
OBSERVATION_TOPIC = "/observation"
STEP_TOPIC = "/step"
PROPOSALS_TOPIC = "/proposals"
EPISODE_TOPIC = "/episode"
EPISODE_METADATA_NAME = "episode"  # MCAP metadata record holding the /episode JSON under "json"

WORLD_FRAME = "world"
EE_FRAME = "ee"

LOG_SUFFIX = ".mcap"
PARTIAL_SUFFIX = ".partial"  # an episode still being written, or abandoned by a killed process
REWRITE_SUFFIX = ".tmp"  # a finished log being rewritten (proposal edits); never a whole episode

ACTION_DIM = 7  # the action contract, used only to shape the actions of a zero-step episode
# Step-info key of the noiseless expert action at s_t in a noisy scripted demonstration: the label
# pretraining clones (DART); "action" stays the action that was executed.
EXPERT_ACTION_KEY = "expert_action"


@dataclass(frozen=True)
class EpisodeLogConfig:
    """How episode logs are written."""

    image_format: Literal["png", "jpeg", "webp"] = "png"  # png is lossless: replay rebuilds frames from it
    png_compress_level: int = 1  # zlib level; at 128 px 4-19% larger than 6 but 1.3-2.6x faster
    jpeg_quality: int = 95  # only for the lossy formats (preview logs)
    step_period_s: float = 0.1  # the step clock: observation t is logged at t * step_period_s (10 Hz)


def camera_topic(view: str) -> str:
    return f"{CAMERA_TOPIC_PREFIX}{view}"


def step_time_ns(t: int, step_period_ns: int) -> int:
    """Log time of step/observation t on the step clock (nanoseconds from 0, not wall time)."""
    return t * step_period_ns


def step_period_ns(config: EpisodeLogConfig) -> int:
    return round(config.step_period_s * 1e9)


def partial_path(path: Path) -> Path:
    """`<name>.mcap` -> `<name>.mcap.partial`, where the writer streams until close."""
    return path.with_name(path.name + PARTIAL_SUFFIX)


def rewrite_path(path: Path) -> Path:
    return path.with_name(path.name + REWRITE_SUFFIX)


def episode_log_path(directory: str | Path, index: int, prefix: str = "episode") -> Path:
    """Conventional name of episode `index` in a run folder; zero-padded so names sort by index."""
    return Path(directory) / f"{prefix}_{index:06d}{LOG_SUFFIX}"


# JSON schemas of the JSON topics (jsonschema encoding: Foxglove uses them for plots and panels).
_FLOATS = {"type": "array", "items": {"type": "number"}}

OBSERVATION_SCHEMA = {
    "title": "graft.Observation",
    "type": "object",
    "properties": {
        "t": {"type": "integer", "description": "observation index (s_t)"},
        "time_s": {"type": "number", "description": "step clock: t * step period"},
        "wall_time": {"type": "number", "description": "unix seconds when written"},
        "instruction": {"type": "string"},
        "state": {**_FLOATS, "description": "ee position (3), quaternion wxyz (4), gripper opening (1)"},
    },
}

STEP_SCHEMA = {
    "title": "graft.Step",
    "type": "object",
    "properties": {
        "t": {"type": "integer", "description": "step index: action executed from s_t"},
        "time_s": {"type": "number", "description": "step clock: t * step period"},
        "wall_time": {"type": "number", "description": "unix seconds when written"},
        "action": {**_FLOATS, "description": "executed action (7) in [-1, 1]"},
        "state": {**_FLOATS, "description": "state of s_t (8)"},
        "reward": {"type": "number"},
        "intervention": {"type": "boolean", "description": "h_t: the person's action was executed"},
        "success": {"type": "boolean"},
        "failure_mode": {"type": ["string", "null"]},
        "policy_version": {"type": ["integer", "string", "null"]},
        "info": {"type": "object", "description": "the rest of the step info"},
    },
}

PROPOSALS_SCHEMA = {
    "title": "graft.Proposals",
    "type": "object",
    "properties": {
        "t": {"type": "integer", "description": "observation index the masks belong to"},
        "views": {"type": "array", "items": {"type": "string"}},
        "shape": {"type": "array", "items": {"type": "integer"}, "description": "[V, K, P]"},
        "masks": {
            "type": "string",
            "contentEncoding": "base64",
            "description": "(V, K, P) float32 little-endian, C order",
        },
        "valid": {"type": "array", "items": {"type": "array", "items": {"type": "boolean"}}},
    },
}

EPISODE_SCHEMA = {
    "title": "graft.Episode",
    "type": "object",
    "description": "the writer's meta dict plus the outcome; see graft_core.episode_log",
    "properties": {
        "episode_id": {"type": "string"},
        "task": {"type": "string"},
        "method": {"type": "string"},
        "instruction": {"type": "string"},
        "is_demonstration": {"type": "boolean"},
        "length": {"type": "integer"},
        "terminated": {"type": "boolean"},
        "truncated": {"type": "boolean"},
        "success": {"type": "boolean"},
        "failure_mode": {"type": ["string", "null"]},
        "interventions": {"type": "integer"},
        "return": {"type": "number"},
        "proposal_frames": {"type": "array", "items": {"type": "integer"}},
        "info": {"type": "object"},
    },
}

# Keys the writer fills in; a caller's meta dict may not set them.
RESERVED_META_KEYS = frozenset(
    {
        "format",
        "version",
        "views",
        "image_format",
        "step_period_ns",
        "action_dim",
        "length",
        "terminated",
        "truncated",
        "success",
        "failure_mode",
        "interventions",
        "return",
        "proposal_frames",
        "info",
        "started_wall_time",
        "closed_wall_time",
    }
)
