"""Reading an episode log back: the exact EpisodeRecord, its proposals alone, or a summary for listing."""

from __future__ import annotations

import json
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
from mcap.reader import McapReader, make_reader
from mcap.summary import Summary

from graft_core.episode_log import format as fmt
from graft_core.episode_log.codec import decode_image, decode_proposals
from graft_core.episode_log.errors import EpisodeLogError
from graft_core.types import EpisodeRecord, ProposalMasks

MCAP_MAGIC = b"\x89MCAP0\r\n"
_IMAGE_SCHEMA = "foxglove.CompressedImage"


@dataclass
class LoadedEpisode:
    """What `read_episode` returns."""

    path: Path
    record: EpisodeRecord  # exactly the episode that was written (images bit-exact for png)
    meta: dict  # the /episode record: the writer's meta plus the outcome (format.EPISODE_SCHEMA)
    steps: list[dict]  # the /step records for t = 0..T-1 (wall time, policy version, step info)


@dataclass
class EpisodeSummary:
    """An episode's outcome, read from the metadata record alone (no message is decoded)."""

    path: Path
    episode_id: str
    task: str | None
    method: str | None
    is_demonstration: bool
    length: int
    success: bool
    terminated: bool
    truncated: bool
    failure_mode: str | None
    interventions: int
    proposal_frames: list[int]
    meta: dict


@contextmanager
def open_log(path: str | Path) -> Iterator[tuple[McapReader, Summary, dict]]:
    """Open a finished log: (mcap reader, summary section, episode meta), or EpisodeLogError."""
    path = Path(path)
    try:
        f = open(path, "rb")
    except OSError as e:
        raise EpisodeLogError(path, f"cannot open: {e}") from e
    with f:
        head = f.read(len(MCAP_MAGIC))
        if not head:
            raise EpisodeLogError(path, "empty file")
        if head != MCAP_MAGIC:
            raise EpisodeLogError(path, "not an MCAP file (bad leading magic)")
        f.seek(0, 2)
        if f.tell() < 2 * len(MCAP_MAGIC):
            raise EpisodeLogError(path, "truncated MCAP file (no end magic)")
        f.seek(-len(MCAP_MAGIC), 2)
        if f.read(len(MCAP_MAGIC)) != MCAP_MAGIC:
            raise EpisodeLogError(path, "truncated MCAP file (no end magic: cut short, or its writer never finished)")
        f.seek(0)
        try:
            reader = make_reader(f, validate_crcs=True)
            summary = reader.get_summary()
            if summary is None:
                raise EpisodeLogError(path, "MCAP file has no summary section")
            found = [m for m in reader.iter_metadata() if m.name == fmt.EPISODE_METADATA_NAME]
        except EpisodeLogError:
            raise
        except Exception as e:
            raise EpisodeLogError(path, f"corrupt MCAP file ({type(e).__name__}: {e})") from e
        if not found:
            raise EpisodeLogError(path, "no episode metadata record (not an episode log, or never closed)")
        try:
            meta = json.loads(found[-1].metadata["json"])
        except (KeyError, ValueError) as e:
            raise EpisodeLogError(path, f"unreadable episode metadata ({type(e).__name__}: {e})") from e
        if not isinstance(meta, dict):
            raise EpisodeLogError(path, f"episode metadata is a {type(meta).__name__}, not a JSON object")
        if meta.get("format") != fmt.FORMAT_NAME:
            raise EpisodeLogError(path, f"not a {fmt.FORMAT_NAME} file (format {meta.get('format')!r})")
        if meta.get("version") != fmt.FORMAT_VERSION:
            raise EpisodeLogError(path, f"unsupported log version {meta.get('version')!r}")
        yield reader, summary, meta


def read_episode_summary(path: str | Path) -> EpisodeSummary:
    """Fast: the outcome, length and intervention count, from the footer and metadata record."""
    path = Path(path)
    with open_log(path) as (_, _, meta):
        try:
            return EpisodeSummary(
                path=path,
                episode_id=meta["episode_id"],
                task=meta.get("task"),
                method=meta.get("method"),
                is_demonstration=bool(meta["is_demonstration"]),
                length=int(meta["length"]),
                success=bool(meta["success"]),
                terminated=bool(meta["terminated"]),
                truncated=bool(meta["truncated"]),
                failure_mode=meta["failure_mode"],
                interventions=int(meta["interventions"]),
                proposal_frames=list(meta["proposal_frames"]),
                meta=meta,
            )
        except KeyError as e:
            raise EpisodeLogError(path, f"episode metadata lacks {e}") from e


def read_proposals(path: str | Path) -> dict[int, ProposalMasks]:
    """Only the proposal masks (no image is decoded): frame index -> masks."""
    path = Path(path)
    with open_log(path) as (reader, _, _):
        proposals: dict[int, ProposalMasks] = {}
        try:
            for _, _, message in reader.iter_messages(topics=[fmt.PROPOSALS_TOPIC], log_time_order=False):
                t, masks = decode_proposals(json.loads(message.data))
                proposals[t] = masks  # file order: a later write for a frame replaces an earlier one
        except Exception as e:
            raise EpisodeLogError(path, f"unreadable proposals ({type(e).__name__}: {e})") from e
        return dict(sorted(proposals.items()))


def read_steps(path: str | Path) -> tuple[dict, list[dict]]:
    """Only the episode meta and its /step records, t = 0..T-1, in step order (no image is decoded)."""
    path = Path(path)
    with open_log(path) as (reader, _, meta):
        try:
            steps = [json.loads(m.data) for _, _, m in reader.iter_messages(topics=[fmt.STEP_TOPIC])]
        except Exception as e:
            raise EpisodeLogError(path, f"unreadable steps ({type(e).__name__}: {e})") from e
        steps.sort(key=lambda step: step["t"])
        if [step["t"] for step in steps] != list(range(int(meta["length"]))):
            raise EpisodeLogError(path, f"steps do not cover t = 0..{int(meta['length']) - 1}")
        return meta, steps


def read_episode(path: str | Path) -> LoadedEpisode:
    """Rebuild the exact EpisodeRecord (T + 1 observations, actions, ..., proposals) and its meta."""
    path = Path(path)
    with open_log(path) as (reader, _, meta):
        try:
            length = int(meta["length"])
            views = list(meta["views"])
            period = int(meta["step_period_ns"])
            action_dim = int(meta["action_dim"])
        except (KeyError, TypeError, ValueError) as e:
            raise EpisodeLogError(path, f"episode metadata lacks or garbles {e}") from e
        frames = _Frames(path, length, views, period)
        try:
            for schema, channel, message in reader.iter_messages(log_time_order=False):
                frames.add(schema.name if schema else "", channel.topic, message.log_time, message.data)
        except EpisodeLogError:
            raise
        except Exception as e:
            raise EpisodeLogError(path, f"corrupt message data ({type(e).__name__}: {e})") from e
        return frames.build(meta, action_dim)


class _Frames:
    """Collects decoded messages by step index and checks that the episode is complete."""

    def __init__(self, path: Path, length: int, views: list[str], period_ns: int) -> None:
        self.path, self.length, self.views, self.period_ns = path, length, views, period_ns
        self.images: list[dict[str, np.ndarray]] = [{} for _ in range(length + 1)]
        self.observations: list[dict | None] = [None] * (length + 1)
        self.steps: list[dict | None] = [None] * length
        self.proposals: dict[int, ProposalMasks] = {}

    def _index(self, t: int, limit: int, what: str) -> int:
        if not 0 <= t < limit:
            raise EpisodeLogError(self.path, f"{what} at t={t}, outside 0..{limit - 1}")
        return t

    def add(self, schema_name: str, topic: str, log_time: int, data: bytes) -> None:
        if topic.startswith(fmt.CAMERA_TOPIC_PREFIX):
            view = topic[len(fmt.CAMERA_TOPIC_PREFIX) :]
            if view not in self.views or schema_name != _IMAGE_SCHEMA:
                raise EpisodeLogError(self.path, f"unexpected camera topic {topic} ({schema_name})")
            if log_time % self.period_ns:
                raise EpisodeLogError(self.path, f"{topic} frame at {log_time} ns is off the step clock")
            t = self._index(log_time // self.period_ns, self.length + 1, f"{topic} frame")
            if view in self.images[t]:
                raise EpisodeLogError(self.path, f"two {topic} frames at t={t}")
            message = CompressedImage()
            message.ParseFromString(data)
            self.images[t][view] = decode_image(message.data)
        elif topic == fmt.OBSERVATION_TOPIC:
            record = json.loads(data)
            t = self._index(record["t"], self.length + 1, "observation")
            if self.observations[t] is not None:
                raise EpisodeLogError(self.path, f"two observations at t={t}")
            self.observations[t] = record
        elif topic == fmt.STEP_TOPIC:
            record = json.loads(data)
            t = self._index(record["t"], self.length, "step")
            if self.steps[t] is not None:
                raise EpisodeLogError(self.path, f"two steps at t={t}")
            self.steps[t] = record
        elif topic == fmt.PROPOSALS_TOPIC:
            t, masks = decode_proposals(json.loads(data))
            self.proposals[self._index(t, self.length + 1, "proposals")] = masks

    def build(self, meta: dict, action_dim: int) -> LoadedEpisode:
        missing = [f"{v} t={t}" for t, got in enumerate(self.images) for v in self.views if v not in got]
        missing += [f"observation t={t}" for t, o in enumerate(self.observations) if o is None]
        missing += [f"step t={t}" for t, s in enumerate(self.steps) if s is None]
        if missing:
            more = f" and {len(missing) - 5} more" if len(missing) > 5 else ""
            raise EpisodeLogError(self.path, f"incomplete episode, missing {', '.join(missing[:5])}{more}")
        if sorted(self.proposals) != list(meta.get("proposal_frames", [])):
            raise EpisodeLogError(self.path, "proposal frames in the metadata disagree with /proposals")
        observations = [
            {
                "images": {v: self.images[t][v] for v in self.views},
                "instruction": obs["instruction"],
                "state": np.asarray(obs["state"], dtype=np.float32),
            }
            for t, obs in enumerate(self.observations)
        ]
        steps: list[dict] = self.steps  # type: ignore[assignment]  (all present, checked above)
        try:
            record = EpisodeRecord(
                episode_id=meta["episode_id"],
                observations=observations,
                actions=np.asarray([s["action"] for s in steps], dtype=np.float32).reshape(self.length, action_dim),
                rewards=np.asarray([s["reward"] for s in steps], dtype=np.float32).reshape(self.length),
                interventions=np.asarray([s["intervention"] for s in steps], dtype=bool).reshape(self.length),
                terminated=bool(meta["terminated"]),
                truncated=bool(meta["truncated"]),
                is_demonstration=bool(meta["is_demonstration"]),
                proposals=dict(sorted(self.proposals.items())),
                success=bool(meta["success"]),
                info=dict(meta["info"]),
                expert_actions=_expert_actions(steps, self.length, action_dim),
            )
        except (KeyError, ValueError, TypeError) as e:
            raise EpisodeLogError(self.path, f"malformed episode ({type(e).__name__}: {e})") from e
        return LoadedEpisode(path=self.path, record=record, meta=meta, steps=steps)


def _expert_actions(steps: list[dict], length: int, action_dim: int) -> np.ndarray | None:
    """(T, A) the expert's noiseless actions when every step records one, else None."""
    labels = [step.get("info", {}).get(fmt.EXPERT_ACTION_KEY) for step in steps]
    if not labels or any(label is None for label in labels):
        return None
    return np.asarray(labels, dtype=np.float32).reshape(length, action_dim)
