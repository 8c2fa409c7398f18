"""The one error a reader raises for a log it cannot use."""

from __future__ import annotations

from pathlib import Path


class EpisodeLogError(Exception):
    """An episode log that is corrupt, truncated, unfinished or not an episode log at all."""

    def __init__(self, path: str | Path, reason: str) -> None:
        self.path = Path(path)
        self.reason = reason
        super().__init__(f"{self.path}: {reason}")
