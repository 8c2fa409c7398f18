"""A folder of episode logs: finished ones in a stable order, unfinished ones apart, bad ones reported."""

from __future__ import annotations

import re
from pathlib import Path

from graft_core.episode_log import format as fmt
from graft_core.episode_log.errors import EpisodeLogError
from graft_core.episode_log.reader import EpisodeSummary, read_episode, read_episode_summary
from graft_core.types import EpisodeRecord


def _natural_key(path: Path) -> tuple:
    # re.split with a group alternates text and digits, so element types line up between names.
    return tuple(int(part) if i % 2 else part for i, part in enumerate(re.split(r"(\d+)", path.name)))


def list_episode_logs(directory: str | Path) -> list[Path]:
    """Finished logs (`*.mcap`) sorted by name, numbers compared as numbers (episode_9 < episode_10)."""
    paths = [p for p in Path(directory).iterdir() if p.name.endswith(fmt.LOG_SUFFIX) and p.is_file()]
    return sorted(paths, key=_natural_key)


def list_unfinished(directory: str | Path) -> list[Path]:
    """`*.mcap.partial` files: episodes still being written, or left by a killed process."""
    suffix = fmt.LOG_SUFFIX + fmt.PARTIAL_SUFFIX
    paths = [p for p in Path(directory).iterdir() if p.name.endswith(suffix) and p.is_file()]
    return sorted(paths, key=_natural_key)


def load_episodes(directory: str | Path) -> tuple[list[EpisodeRecord], list[EpisodeLogError]]:
    """Every finished episode in the folder, in `list_episode_logs` order, and one error per bad file.

    A corrupt or truncated log does not stop the others from loading. Unfinished (`.partial`)
    files are not read: see `list_unfinished`.
    """
    records: list[EpisodeRecord] = []
    errors: list[EpisodeLogError] = []
    for path in list_episode_logs(directory):
        try:
            records.append(read_episode(path).record)
        except EpisodeLogError as e:
            errors.append(e)
    return records, errors


def load_summaries(directory: str | Path) -> tuple[list[EpisodeSummary], list[EpisodeLogError]]:
    """`read_episode_summary` of every finished log in the folder (for a log browser), and the errors."""
    summaries: list[EpisodeSummary] = []
    errors: list[EpisodeLogError] = []
    for path in list_episode_logs(directory):
        try:
            summaries.append(read_episode_summary(path))
        except EpisodeLogError as e:
            errors.append(e)
    return summaries, errors
