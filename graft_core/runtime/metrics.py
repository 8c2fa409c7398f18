"""Online-adaptation curves: rolling success, intervention rate and episode length, as JSONL rows."""

from __future__ import annotations

import collections
import json
import threading
from dataclasses import asdict, dataclass
from pathlib import Path

ROLLING_EPISODES = 10  # the paper's rolling window and its "final 10 episodes"


@dataclass
class EpisodeOutcome:
    episode: int  # index within the run
    episode_id: str
    env_steps: int  # total env steps of the run when this episode ended
    wall_s: float  # seconds since the run started (resumed runs continue the clock)
    length: int
    success: bool  # the task's success criterion
    autonomous_success: bool  # success with no intervention: the figure the paper counts
    intervened: bool
    intervention_steps: int
    failure_mode: str | None
    policy_version: int
    seed: int


class RunMetrics:
    """Keeps the rolling figures and appends one JSON row per episode (and per learner report)."""

    def __init__(self, path: Path | None) -> None:
        self.path = path
        self.window: collections.deque[EpisodeOutcome] = collections.deque(maxlen=ROLLING_EPISODES)
        self.history: list[dict] = []
        self._lock = threading.Lock()

    def rolling(self) -> dict[str, float]:
        with self._lock:
            recent = list(self.window)
        if not recent:
            return {"rolling_success": 0.0, "intervention_rate": 0.0, "episode_length": 0.0, "episodes": 0}
        n = len(recent)
        return {
            "rolling_success": sum(o.autonomous_success for o in recent) / n,
            "intervention_rate": sum(o.intervened for o in recent) / n,
            "episode_length": sum(o.length for o in recent) / n,
            "episodes": n,
        }

    def add_episode(self, outcome: EpisodeOutcome, learner: dict[str, float] | None = None, write: bool = True) -> dict:
        with self._lock:
            self.window.append(outcome)
        row = {"kind": "episode", **asdict(outcome), **self.rolling(), "learner": learner or {}}
        with self._lock:
            self.history.append(row)
        if write and self.path is not None:
            with self.path.open("a") as f:
                f.write(json.dumps(row) + "\n")
        return row


def read_metrics(path: Path) -> list[dict]:
    """The episode rows of a metrics file; a torn last line (a crash mid-write) is skipped."""
    rows = []
    for line in path.read_text().splitlines():
        try:
            rows.append(json.loads(line))
        except json.JSONDecodeError:
            continue
    return [r for r in rows if r.get("kind") == "episode"]
