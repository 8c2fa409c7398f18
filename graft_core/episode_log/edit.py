"""Rewriting the proposal masks of a finished episode log, atomically (temp file + rename)."""

from __future__ import annotations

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


def update_proposals(path: str | Path, proposals: dict[int, ProposalMasks]) -> None:
    """Make `proposals` the episode's proposal masks: frames left out lose theirs.

    Every other record is copied unchanged; the /episode record (and its metadata copy) gets the
    new `proposal_frames`. The new file is written beside the log as `<name>.mcap.tmp` and renamed
    over it, so readers see either the old log or the new one, never a mix.
    """
    path = Path(path)
    tmp = fmt.rewrite_path(path)
    with open_log(path) as (reader, summary, meta):
        length, views, period = int(meta["length"]), list(meta["views"]), int(meta["step_period_ns"])
        for t in proposals:
            if not 0 <= t <= length:
                raise ValueError(f"proposals for frame {t}, but {path} has frames 0..{length}")
        encoded = {t: dumps(encode_proposals(t, proposals[t], views)) for t in sorted(proposals)}
        meta = {**meta, "proposal_frames": sorted(proposals)}
        try:
            with open(tmp, "wb") as out:
                _copy_with(reader, summary, out, meta, encoded, period)
            publish(tmp, path)
        except (OSError, EpisodeLogError):
            raise
        except Exception as e:
            raise EpisodeLogError(path, f"corrupt MCAP data while rewriting ({type(e).__name__}: {e})") from e
        finally:
            tmp.unlink(missing_ok=True)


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
