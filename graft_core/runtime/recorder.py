"""Collects one episode's steps into an EpisodeRecord and streams them to its MCAP log as they happen."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from graft_core.episode_log import EpisodeLogWriter
from graft_core.types import EpisodeRecord, ProposalMasks


class EpisodeRecorder:
    """Step t's record is (s_t, a_t, r_t, h_t); `finish` adds s_T, closes the log and returns the record.

    The log is written while the episode runs and only renamed to its final name at `finish`, so a
    crash mid-episode loses that episode alone and never leaves a log that looks complete.
    """

    def __init__(
        self, episode_id: str, first_obs: dict, log_path: Path | None, meta: dict, demonstration: bool = False
    ):
        self.episode_id, self.demonstration = episode_id, demonstration
        self.observations = [first_obs]
        self.actions: list[np.ndarray] = []
        self.rewards: list[float] = []
        self.interventions: list[bool] = []
        self.proposals: dict[int, ProposalMasks] = {}
        meta = {"episode_id": episode_id, "is_demonstration": demonstration, **meta}
        self.writer = EpisodeLogWriter(log_path, meta) if log_path is not None else None

    @property
    def length(self) -> int:
        return len(self.actions)

    def add_proposals(self, masks: ProposalMasks) -> None:
        """Proposal masks of the current observation s_t (recorded with it)."""
        self.proposals[self.length] = masks

    def step(self, action: np.ndarray, reward: float, intervention: bool, next_obs: dict, info: dict) -> None:
        t = self.length
        if self.writer is not None:
            self.writer.write_step(t, self.observations[t], action, reward, intervention, info)
            if t in self.proposals:
                self.writer.write_proposals(t, self.proposals[t])
        self.actions.append(np.asarray(action, dtype=np.float32))
        self.rewards.append(float(reward))
        self.interventions.append(bool(intervention))
        self.observations.append(next_obs)

    def finish(
        self, terminated: bool, truncated: bool, success: bool, failure_mode: str | None, info: dict
    ) -> EpisodeRecord:
        info = {**info, "failure_mode": failure_mode}
        if self.writer is not None:
            self.writer.write_final_observation(self.observations[-1])
            self.writer.close(terminated, truncated, success, failure_mode, info)
        return EpisodeRecord(
            episode_id=self.episode_id,
            observations=self.observations,
            actions=np.stack(self.actions) if self.actions else np.zeros((0, 7), np.float32),
            rewards=np.asarray(self.rewards, dtype=np.float32),
            interventions=np.asarray(self.interventions, dtype=bool),
            terminated=terminated,
            truncated=truncated,
            is_demonstration=self.demonstration,
            proposals=dict(self.proposals),
            success=success,
            info=info,
        )

    def discard(self) -> None:
        if self.writer is not None:
            self.writer.discard()
