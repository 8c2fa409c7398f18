"""The online and demonstration window buffers, sharing one frame store.

Routing follows Algorithm 1: every valid window of an online episode enters online replay and the
windows that cross a human correction also enter the demonstration buffer; every window of a
recorded demonstration enters the demonstration buffer. With `ReplayConfig.holdout_every` N > 0 (not the
paper) every N-th online episode enters neither: its windows form a held-out slice that training never
samples, on which the learner checks whether its critics rank windows by their return. An actor thread
adds episodes while the learner thread samples, so each buffer holds a lock only for list appends and
index draws.
"""

from __future__ import annotations

import dataclasses
import threading
from collections.abc import Iterable

import numpy as np
import torch

from graft_core.config import ReplayConfig, RunConfig
from graft_core.replay.frames import FrameStore
from graft_core.replay.windows import episode_windows
from graft_core.types import EpisodeRecord, FrameKey, ProposalMasks, Window

Generator = torch.Generator | np.random.Generator


def draw_indices(generator: Generator, high: int, size: int) -> list[int]:
    """`size` uniform draws from 0 .. high-1 with replacement, from a torch or numpy generator."""
    if isinstance(generator, np.random.Generator):
        return generator.integers(0, high, size=size).tolist()
    return torch.randint(high, (size,), generator=generator).tolist()


class WindowBuffer:
    """A growing list of windows with uniform sampling; also indexes its proposal-valid windows."""

    def __init__(self) -> None:
        self._windows: list[Window] = []
        self._by_obs: dict[FrameKey, list[int]] = {}
        self._proposal_idx: list[int] = []
        self._recorded_idx: list[int] = []  # windows of recorded demonstrations (not a person's corrections)
        self._lock = threading.Lock()

    def __len__(self) -> int:
        return len(self._windows)

    def windows(self) -> list[Window]:
        """A snapshot of every window, in the order added (for checks and inspection; sampling never copies)."""
        with self._lock:
            return list(self._windows)

    @property
    def proposal_valid_count(self) -> int:
        return len(self._proposal_idx)

    @property
    def recorded_count(self) -> int:
        return len(self._recorded_idx)

    def add(self, windows: Iterable[Window], recorded: bool = False) -> None:
        """`recorded`: the windows come from a recorded demonstration."""
        with self._lock:
            for w in windows:
                i = len(self._windows)
                self._windows.append(w)
                self._by_obs.setdefault(w.obs_key, []).append(i)
                if w.proposal_key is not None:
                    self._proposal_idx.append(i)
                if recorded:
                    self._recorded_idx.append(i)

    def sample(
        self, n: int, generator: Generator, proposal_only: bool = False, recorded_only: bool = False
    ) -> list[Window]:
        """`n` windows drawn uniformly with replacement (from the proposal-valid ones, or the recorded
        demonstrations' ones, if asked)."""
        if proposal_only and recorded_only:
            raise ValueError("sample from the proposal-valid or the recorded windows, not both")
        with self._lock:
            pool = self._proposal_idx if proposal_only else self._recorded_idx if recorded_only else None
            high = len(pool) if pool is not None else len(self._windows)
            if high == 0:
                raise ValueError("cannot sample from an empty buffer")
            idx = draw_indices(generator, high, n)
            return [self._windows[pool[i] if pool is not None else i] for i in idx]

    def set_proposal_key(self, obs_key: FrameKey, proposal_key: FrameKey | None) -> None:
        """Point the windows that start at `obs_key` at new masks (None: no valid masks)."""
        with self._lock:
            indices = self._by_obs.get(obs_key, [])
            if not indices:
                return
            for i in indices:
                # Windows are replaced, not mutated, so a batch already drawn stays consistent.
                self._windows[i] = dataclasses.replace(self._windows[i], proposal_key=proposal_key)
            self._proposal_idx = [i for i, w in enumerate(self._windows) if w.proposal_key is not None]


class ReplayBuffers:
    """One frame store, an online and a demonstration window buffer (see the module docstring)."""

    def __init__(
        self,
        config: ReplayConfig | None = None,
        *,
        num_views: int = 2,
        max_proposals: int = 4,
        num_patches: int = 64,
    ) -> None:
        self.config = config if config is not None else ReplayConfig()
        self.num_views = num_views  # V, K, P: the shape of the mask tensors handed to the learner
        self.max_proposals = max_proposals
        self.num_patches = num_patches
        self.frames = FrameStore()
        self.online = WindowBuffer()
        self.demo = WindowBuffer()
        self.heldout = WindowBuffer()  # every `holdout_every`-th online episode's windows, never sampled
        self._online_episodes = 0
        self._count_lock = threading.Lock()

    @classmethod
    def from_run_config(cls, run: RunConfig) -> ReplayBuffers:
        prefix = run.model.prefix
        return cls(
            run.replay,
            num_views=len(prefix.views),
            max_proposals=run.grounding.max_proposals,
            num_patches=prefix.patches_per_view,
        )

    def _windows(self, episode: EpisodeRecord) -> list[Window]:
        cfg = self.config
        return episode_windows(
            episode,
            cfg.horizon,
            cfg.takeover_ends_attempt,
            cfg.gamma,
            truncation_ends_attempt=cfg.truncation_ends_attempt,
        )

    def add_demonstration(self, episode: EpisodeRecord) -> int:
        """Every window of a recorded demonstration goes to the demo buffer; returns their number."""
        windows = self._windows(episode)
        self.frames.add_episode(episode)  # frames first: a sampled window always finds its frames
        self.demo.add(windows, recorded=True)
        return len(windows)

    def add_online_episode(self, episode: EpisodeRecord) -> int:
        """All valid windows go online, the intervention windows also to demo; returns the number. A held-out
        episode (see the module docstring) goes to the held-out slice alone."""
        if episode.is_demonstration:
            raise ValueError(f"episode {episode.episode_id!r} is a demonstration: use add_demonstration")
        windows = self._windows(episode)
        every = self.config.holdout_every
        with self._count_lock:
            index = self._online_episodes
            self._online_episodes += 1
        if every > 0 and index % every == every - 1:
            self.frames.add_episode(episode)
            self.heldout.add(windows)
            return len(windows)
        demo_windows = [w for w in windows if self._is_demo_window(w, episode)]  # before any buffer changes
        self.frames.add_episode(episode)
        self.online.add(windows)
        self.demo.add(demo_windows)
        return len(windows)

    def _is_demo_window(self, window: Window, episode: EpisodeRecord) -> bool:
        """An intervention window (any h = 1 step, the paper); with `demo_windows` "human_start" only one that
        starts on a person's step, so no window of the policy's own steps before a takeover is cloned. With
        `successes_to_demo` every window of an autonomous success (no h = 1 step) is one too."""
        if self.config.successes_to_demo and episode.success and not episode.interventions.any():
            return True
        mode = self.config.demo_windows
        if mode == "any_step":
            return window.has_intervention
        if mode == "human_start":
            return bool(episode.interventions[window.obs_key[1]])
        raise ValueError(f'replay.demo_windows must be "any_step" or "human_start", got {mode!r}')

    def add_episode(self, episode: EpisodeRecord) -> int:
        """Route by `episode.is_demonstration` (e.g. when rebuilding replay from episode logs)."""
        if episode.is_demonstration:
            return self.add_demonstration(episode)
        return self.add_online_episode(episode)

    def set_proposals(self, key: FrameKey, masks: ProposalMasks) -> None:
        """Save annotated masks for frame `key` and refresh which windows are proposal-valid."""
        self.frames.set_proposals(key, masks)
        proposal_key = key if masks.any_valid else None
        self.online.set_proposal_key(key, proposal_key)
        self.demo.set_proposal_key(key, proposal_key)

    def ready(self, min_online: int | None = None) -> bool:
        """Whether learning may start: online replay holds at least `min_online` windows (default:
        the config's 100). An empty demo buffer is not checked here; sampling reports it."""
        need = self.config.min_online_windows if min_online is None else min_online
        return len(self.online) >= need

    @property
    def num_online(self) -> int:
        return len(self.online)

    @property
    def num_demo(self) -> int:
        return len(self.demo)

    @property
    def proposal_valid_demo_count(self) -> int:
        return self.demo.proposal_valid_count

    def sizes(self) -> dict[str, int]:
        return {
            "online": self.num_online,
            "demo": self.num_demo,
            "proposal_valid_demo": self.proposal_valid_demo_count,
            "heldout": len(self.heldout),
            "frames": len(self.frames),
        }
