"""A run's episode logs as the API sees them: validated names, summaries, cached decoded episodes, mask shapes."""

from __future__ import annotations

import collections
import json
import threading
from dataclasses import dataclass
from pathlib import Path

from console.run.factory import RunSpec, run_config_for
from graft_core.checkpoint import read_config
from graft_core.episode_log import LoadedEpisode, list_episode_logs, load_summaries, read_episode

KINDS = ("episodes", "demos")
CACHED_EPISODES = 4


class NotFound(Exception):
    pass


@dataclass(frozen=True)
class MaskShape:
    views: tuple[str, ...]
    proposals: int  # K
    image_size: int
    patch_size: int

    @property
    def grid(self) -> int:
        return self.image_size // self.patch_size

    @property
    def patches(self) -> int:
        return self.grid * self.grid


def run_spec(run_dir: Path) -> RunSpec:
    return RunSpec(**json.loads((run_dir / "run.json").read_text()))


def episode_dir(run_dir: Path, kind: str) -> Path:
    if kind not in KINDS:
        raise NotFound(f"unknown episode kind {kind!r}; expected one of {KINDS}")
    if kind == "demos":
        spec = run_spec(run_dir)
        return Path(spec.demos_dir) if spec.demos_dir else run_dir / "demos"
    return run_dir / "episodes"


def episode_path(run_dir: Path, kind: str, name: str) -> Path:
    """The log of episode `name` (its file stem); only names that are listed resolve, so no path escapes."""
    folder = episode_dir(run_dir, kind)
    if folder.is_dir():
        for path in list_episode_logs(folder):
            if path.name.removesuffix(".mcap") == name:
                return path
    raise NotFound(f"no episode {name!r} in {kind} of run {run_dir.name!r}")


def summaries(run_dir: Path, kind: str) -> tuple[list[dict], list[str]]:
    folder = episode_dir(run_dir, kind)
    if not folder.is_dir():
        return [], []
    found, errors = load_summaries(folder)
    rows = [
        {
            "name": s.path.name.removesuffix(".mcap"),
            "episode_id": s.episode_id,
            "length": s.length,
            "success": s.success,
            "failure_mode": s.failure_mode,
            "interventions": s.interventions,
            "is_demonstration": s.is_demonstration,
            "proposal_frames": len(s.proposal_frames),
            "judged_by": (s.meta.get("info") or {}).get("judged_by"),
            "bytes": s.path.stat().st_size,
        }
        for s in found
    ]
    return rows, [str(e) for e in errors]


def mask_shape(run_dir: Path, views: list[str]) -> MaskShape:
    spec = run_spec(run_dir)
    prefix = read_config(spec.prior_dir)["model"]["prefix"]
    k = run_config_for(spec).grounding.max_proposals
    return MaskShape(tuple(views), int(k), int(prefix["image_size"]), int(prefix["patch_size"]))


class EpisodeCache:
    """The last few decoded episodes (browsing frames decodes every PNG once, not once per request)."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._items: collections.OrderedDict[tuple[str, int], LoadedEpisode] = collections.OrderedDict()

    def get(self, path: Path) -> LoadedEpisode:
        key = (str(path), path.stat().st_mtime_ns)
        with self._lock:
            if key in self._items:
                self._items.move_to_end(key)
                return self._items[key]
        loaded = read_episode(path)
        with self._lock:
            self._items[key] = loaded
            while len(self._items) > CACHED_EPISODES:
                self._items.popitem(last=False)
        return loaded

    def forget(self, path: Path) -> None:
        with self._lock:
            for key in [k for k in self._items if k[0] == str(path)]:
                del self._items[key]
