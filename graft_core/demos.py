"""Demonstration episodes as a behaviour-cloning dataset: every (s_j, a_{j:j+H-1}) window as tensors.

Each window's start frame is stacked once into uint8 tensors (row w of every tensor is window w), so a
batch is an index lookup, not a walk over dicts.
Windows follow the replay rules (`episode_windows`): a terminated demonstration contributes a window
at every step, the tail padded with its last action, so the policy also learns to hold still at
the goal.
The chunk labels are the executed actions, or with `expert_labels` the expert's noiseless action at
each state that noisy scripted demonstrations record (`EpisodeRecord.expert_actions`, DART): the
states the noise led to then come with the correction back to the expert's path.
Dimension legend: W windows, B batch, H horizon, A action dim, T_text text tokens.
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor

from graft_core.config import PrefixConfig
from graft_core.model.tokenizer import tokenize
from graft_core.replay.windows import episode_windows
from graft_core.types import EpisodeRecord, ObsBatch


@dataclass
class DemoDataset:
    images: dict[str, Tensor]  # view -> (W, H_img, W_img, 3) uint8
    states: Tensor  # (W, 8) float32
    text_tokens: Tensor  # (W, T_text) int64
    text_mask: Tensor  # (W, T_text) bool
    chunks: Tensor  # (W, H, A) float32 action labels a_{j:j+H-1} (executed, or the expert's clean ones)
    num_episodes: int
    # (W, S_l, 2) float32, metres: for each of the S_l offsets in `lookahead_steps`, the TCP's (x, y)
    # that many steps after the window's start frame (the episode's last frame if it ends sooner) minus
    # its (x, y) at the start frame. None when the dataset was built without lookahead steps.
    lookahead: Tensor | None = None
    # (W, G, 2) float32, metres: the planar offset the episode's seed gave each of its task's G randomised
    # object groups (the layout, constant over an episode; tasks with fewer groups padded with zeros), and
    # (W, G) bool which slots hold one. None when the dataset was built without layouts.
    layout: Tensor | None = None
    layout_mask: Tensor | None = None

    @property
    def num_windows(self) -> int:
        return int(self.chunks.shape[0])

    @functools.cached_property
    def lookahead_scale(self) -> Tensor:
        """(S_l, 2) standard deviation of `lookahead` over the windows (floor 1 mm; 1 m for a single
        window): the lookahead objective's units, computed once (the dataset does not change)."""
        return self.lookahead.std(dim=0).nan_to_num(1.0).clamp_min(1e-3)

    @functools.cached_property
    def layout_scale(self) -> Tensor:
        """(G, 2) standard deviation of `layout` over the windows that hold each slot (floor 1 mm): the layout
        objective's units, computed once."""
        weight = self.layout_mask.float()[..., None]  # (W, G, 1)
        count = weight.sum(0).clamp_min(1.0)  # (G, 1)
        mean = (self.layout * weight).sum(0) / count
        variance = ((self.layout - mean).pow(2) * weight).sum(0) / count
        return variance.sqrt().clamp_min(1e-3)

    def batch(self, windows: Tensor) -> tuple[ObsBatch, Tensor]:
        """Observations (B rows) and action chunks (B, H, A) of window indices (B,)."""
        obs = ObsBatch(
            images={v: x[windows] for v, x in self.images.items()},
            state=self.states[windows],
            text_tokens=self.text_tokens[windows],
            text_mask=self.text_mask[windows],
        )
        return obs, self.chunks[windows]


def frames_dataset(
    frames: Sequence[tuple[str, dict]],
    chunks: Sequence[np.ndarray],
    cfg: PrefixConfig,
    num_episodes: int,
    lookahead: Tensor | None = None,
    layout: tuple[Tensor, Tensor] | None = None,
) -> DemoDataset:
    """Stack frames, each (episode id, observation), with their chunk labels (H, A) into a DemoDataset
    (images must match cfg.image_size; a mismatch names the episode)."""
    size = cfg.image_size
    images: dict[str, list[np.ndarray]] = {v: [] for v in cfg.views}
    for episode_id, obs in frames:
        for view in cfg.views:
            image = np.asarray(obs["images"][view])
            if image.shape != (size, size, 3):
                raise ValueError(
                    f"episode {episode_id!r}: {view} images are {image.shape}, the model expects ({size}, {size}, 3)"
                )
            images[view].append(image)
    instructions = [str(obs["instruction"]) for _, obs in frames]
    tokens, mask = tokenize(instructions, cfg.vocab_size, cfg.max_text_tokens)
    return DemoDataset(
        images={v: torch.from_numpy(np.stack(x)) for v, x in images.items()},
        states=torch.from_numpy(np.stack([np.asarray(obs["state"], dtype=np.float32) for _, obs in frames])),
        text_tokens=tokens,
        text_mask=mask,
        chunks=torch.from_numpy(np.stack(chunks).astype(np.float32)),
        num_episodes=num_episodes,
        lookahead=lookahead,
        layout=None if layout is None else layout[0],
        layout_mask=None if layout is None else layout[1],
    )


def episode_layout(record: EpisodeRecord) -> list[list[float]]:
    """The planar offsets (metres) the episode's seed gave its object groups, in the task's group order, as
    the demonstration recorder keeps them (`info["layout"]`: group -> [dx, dy])."""
    layout = record.info.get("layout")
    if not isinstance(layout, dict):
        raise ValueError(
            f"episode {record.episode_id!r} records no object layout (recorded before layouts were kept?): "
            "record the demonstrations again (a new --out) for the layout objective"
        )
    return [[float(v) for v in offset] for offset in layout.values()]


def demo_dataset(
    records: Sequence[EpisodeRecord],
    cfg: PrefixConfig,
    horizon: int,
    expert_labels: bool = False,
    lookahead_steps: Sequence[int] = (),
    layout: bool = False,
) -> DemoDataset:
    """Stack the start frame and chunk of every window of `records` (images must match cfg.image_size);
    `expert_labels`: chunks of the expert's noiseless actions instead of the executed ones;
    `lookahead_steps`: also where the TCP is that many steps later (`DemoDataset.lookahead`);
    `layout`: also each window's episode layout (`DemoDataset.layout`; every record must carry one)."""
    if not records:
        raise ValueError("pretraining needs at least one demonstration episode")
    layouts = [episode_layout(r) for r in records] if layout else []
    groups = max((len(x) for x in layouts), default=0)
    frames, chunks, lookahead, window_episodes = [], [], [], []
    for index, record in enumerate(records):
        if expert_labels:
            if record.expert_actions is None:
                raise ValueError(f"episode {record.episode_id!r} has no expert action labels (not a scripted demo?)")
            record = dataclasses.replace(record, actions=record.expert_actions)  # clone the clean labels
        windows = episode_windows(record, horizon)
        tcp_xy = np.stack([np.asarray(o["state"], dtype=np.float32)[:2] for o in record.observations])  # (T + 1, 2)
        for window in windows:
            _, step = window.obs_key
            frames.append((record.episode_id, record.observations[step]))
            chunks.append(window.actions)
            ahead = [tcp_xy[min(step + k, len(tcp_xy) - 1)] - tcp_xy[step] for k in lookahead_steps]
            lookahead.append(np.asarray(ahead, dtype=np.float32).reshape(len(lookahead_steps), 2))
            window_episodes.append(index)
    if not chunks:
        raise ValueError(f"no {horizon}-step windows in {len(records)} episodes (all shorter than the horizon?)")
    ahead = torch.from_numpy(np.stack(lookahead)) if lookahead_steps else None
    slots = None
    if layout:
        values = torch.zeros(len(records), groups, 2)  # (E, G, 2), padded where a task has fewer groups
        mask = torch.zeros(len(records), groups, dtype=torch.bool)  # (E, G)
        for e, episode_offsets in enumerate(layouts):
            values[e, : len(episode_offsets)] = torch.tensor(episode_offsets, dtype=torch.float32)
            mask[e, : len(episode_offsets)] = True
        episode_of_window = torch.tensor(window_episodes)  # (W,)
        slots = (values[episode_of_window], mask[episode_of_window])  # (W, G, 2), (W, G)
    return frames_dataset(frames, chunks, cfg, len(records), ahead, slots)
