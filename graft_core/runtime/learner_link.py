"""What the actor's side of a run sees of its learner, wherever the learner runs.

Two implementations: `LearnerThread` (the learner in a thread of the actor's process: tests, probes) and
`LearnerProcess` (the learner in a child process the actor's process supervises: the product, as the
paper's asynchronous actor and learner processes). The actor ships each finished episode at its
boundary and loads the newest published weights at each episode start; everything else (checkpoints,
stats) is asked for without waiting on an update.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Protocol

import torch

from graft_core.publisher import WeightPublisher
from graft_core.types import EpisodeRecord, FrameKey, ProposalMasks


class LearnerLink(Protocol):
    publisher: WeightPublisher  # the newest weights the learner published, on the actor's side

    @property
    def iteration(self) -> int:
        """Learner iterations so far (a resumed learner starts at its checkpoint's)."""

    @property
    def error(self) -> BaseException | None:
        """Set once the learner has failed for good; the run stops with it."""

    def ready(self) -> bool:
        """Whether replay holds enough online windows for the learner to update."""

    def start(self) -> None: ...

    def stop(self, save: bool = True, timeout: float = 60.0) -> None:
        """Stop learning; with `save`, the learner checkpoint is written as it stops (unless it failed).
        Stopping twice is harmless."""

    def pause(self) -> None: ...

    def resume(self) -> None: ...

    def add_episode(self, index: int, record: EpisodeRecord) -> None:
        """Ship the run's finished online episode number `index` (its log is already complete)."""

    def set_proposals(self, updates: dict[FrameKey, ProposalMasks]) -> None:
        """New proposal masks for frames already in replay (a person annotated them)."""

    def checkpoint(self) -> None:
        """Write the learner checkpoint at the next iteration boundary (with the episodes shipped so far);
        returns at once."""

    def stats(self) -> dict:
        """The learner's latest figures: iteration, steps/s, losses, replay sizes, state."""


def write_checkpoint(path: Path, state: dict, episodes: int) -> None:
    """A learner state as `path`, atomically (a crash leaves the previous checkpoint whole)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    state["episodes"] = episodes
    tmp = path.with_suffix(".tmp")
    torch.save(state, tmp)
    os.replace(tmp, path)


def restore_learner(learner, path: Path | None, version_floor: int) -> bool:
    """Go on from the checkpoint at `path` if there is one, publishing from versions above `version_floor`
    (the highest a logged episode or the actor used), so a version names one set of weights. Returns whether
    a checkpoint was found; if so its weights are published at once, for the actor's next episode."""
    found = path is not None and Path(path).exists()
    if found:
        learner.load_state_dict(torch.load(path, weights_only=False, map_location=learner.device))
    learner.version_above(version_floor)
    if found:
        learner.publish()
    return found
