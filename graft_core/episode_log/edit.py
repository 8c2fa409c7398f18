"""Rewriting the proposal masks of a finished episode log, atomically (temp file + rename), one save at a time.

Each rewrite bumps the log's `proposals_revision` (in its /episode record; 0 before any edit). A
caller that passes the revision its edit started from gets `StaleProposals` instead of overwriting
a newer save.
"""

from __future__ import annotations

import os
import tempfile
import threading
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import BinaryIO

from mcap.reader import McapReader
from mcap.summary import Summary
from mcap.writer import CompressionType, Writer

from graft_core.episode_log import format as fmt
from graft_core.episode_log.codec import dumps, encode_proposals
from graft_core.episode_log.errors import EpisodeLogError
from graft_core.episode_log.reader import open_log
from graft_core.episode_log.writer import publish
from graft_core.types import ProposalMasks

REVISION_KEY = "proposals_revision"

_locks_guard = threading.Lock()
_locks: dict[str, threading.RLock] = {}


class StaleProposals(Exception):
    """The log's masks were saved again since the edit being saved was loaded."""

    def __init__(self, path: Path, expected: int, current: int) -> None:
        self.path, self.expected, self.current = path, expected, current
        super().__init__(
            f"{path.name}: the masks were saved by someone else since they were loaded "
            f"(revision {current}, the edit started from {expected}); reload and redo the edit"
        )


def proposals_revision(meta: dict) -> int:
    """The revision of an episode's masks from its /episode record (0: never edited)."""
    return int(meta.get(REVISION_KEY, 0))


@contextmanager
def proposals_lock(path: str | Path) -> Iterator[None]:
    """Held while one episode's masks are saved: saves of the same log in this process run one at a time."""
    key = os.path.realpath(path)
    with _locks_guard:
        lock = _locks.setdefault(key, threading.RLock())
    with lock:
        yield


def update_proposals(
    path: str | Path, proposals: dict[int, ProposalMasks], expected_revision: int | None = None
) -> int:
    """Make `proposals` the episode's proposal masks: frames left out lose theirs; returns the new revision.

    Every other record is copied unchanged; the /episode record (and its metadata copy) gets the
    new `proposal_frames` and the next `proposals_revision`. The new file is written beside the log
    as a uniquely named `<name>.mcap.<random>.tmp` and renamed over it, so readers see either the
    old log or the new one, never a mix; saves of the same log are serialised (`proposals_lock`).
    With `expected_revision`, a log whose revision differs raises `StaleProposals` and is left alone.
    """
    path = Path(path)
    with proposals_lock(path), open_log(path) as (reader, summary, meta):
        length, views, period = int(meta["length"]), list(meta["views"]), int(meta["step_period_ns"])
        revision = proposals_revision(meta)
        if expected_revision is not None and expected_revision != revision:
            raise StaleProposals(path, expected_revision, revision)
        for t in proposals:
            if not 0 <= t <= length:
                raise ValueError(f"proposals for frame {t}, but {path} has frames 0..{length}")
        encoded = {t: dumps(encode_proposals(t, proposals[t], views)) for t in sorted(proposals)}
        meta = {**meta, "proposal_frames": sorted(proposals), REVISION_KEY: revision + 1}
        fd, name = tempfile.mkstemp(prefix=path.name + ".", suffix=fmt.REWRITE_SUFFIX, dir=path.parent)
        tmp = Path(name)
        try:
            with os.fdopen(fd, "wb") as out:
                _copy_with(reader, summary, out, meta, encoded, period)
            publish(tmp, path)
        except (OSError, EpisodeLogError):
            raise
        except Exception as e:
            raise EpisodeLogError(path, f"corrupt MCAP data while rewriting ({type(e).__name__}: {e})") from e
        finally:
            tmp.unlink(missing_ok=True)
    return revision + 1


def _copy_with(
    reader: McapReader, summary: Summary, out: BinaryIO, meta: dict, encoded: dict[int, bytes], period_ns: int
) -> None:
    """Copy every record of `reader` to `out`, with new /episode and /proposals messages."""
    header = reader.get_header()
    writer = Writer(out, compression=CompressionType.ZSTD)
    writer.start(profile=header.profile, library=header.library)
    schema_ids = {sid: writer.register_schema(s.name, s.encoding, s.data) for sid, s in summary.schemas.items()}
    channel_ids: dict[int, int] = {}
    topic_ids: dict[str, int] = {}
    for cid, c in summary.channels.items():
        channel_ids[cid] = writer.register_channel(
            c.topic, c.message_encoding, schema_ids.get(c.schema_id, 0), c.metadata
        )
        topic_ids[c.topic] = channel_ids[cid]
    for topic, schema in (
        (fmt.PROPOSALS_TOPIC, fmt.PROPOSALS_SCHEMA),
        (fmt.EPISODE_TOPIC, fmt.EPISODE_SCHEMA),
    ):
        if topic not in topic_ids:
            schema_id = writer.register_schema(schema["title"], "jsonschema", dumps(schema))
            topic_ids[topic] = writer.register_channel(topic, "json", schema_id)

    for _, channel, message in reader.iter_messages(log_time_order=False):
        if channel.topic in (fmt.PROPOSALS_TOPIC, fmt.EPISODE_TOPIC):
            continue
        writer.add_message(
            channel_ids[channel.id], message.log_time, message.data, message.publish_time, message.sequence
        )
    data = dumps(meta)
    writer.add_message(topic_ids[fmt.EPISODE_TOPIC], 0, data, 0)
    for t, record in encoded.items():
        time_ns = fmt.step_time_ns(t, period_ns)
        writer.add_message(topic_ids[fmt.PROPOSALS_TOPIC], time_ns, record, time_ns)
    for metadata in reader.iter_metadata():
        if metadata.name == fmt.EPISODE_METADATA_NAME:
            writer.add_metadata(metadata.name, {"json": data.decode("utf-8")})
        else:
            writer.add_metadata(metadata.name, metadata.metadata)
    writer.finish()
