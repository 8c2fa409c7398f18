"""Data contracts shared by the model, replay, cache and learner.

Dimension legend: B batch, V views, N anchors per view, P patches per view, K proposals,
H horizon, A action dim, L prefix layers, T prefix tokens, d width, H_kv key/value heads, hd head dim.
"""

from __future__ import annotations

from collections.abc import Hashable
from dataclasses import dataclass, field, fields

import numpy as np
import torch
from torch import Tensor

# A replay frame is named by (episode id, step index). Live observations have no key.
FrameKey = Hashable


@dataclass
class ObsBatch:
    """Policy input for B observations, already tokenised and on the model's device."""

    images: dict[str, Tensor]  # view -> (B, H_img, W_img, 3) uint8
    state: Tensor  # (B, 8) float32: ee position (3), quaternion wxyz (4), gripper opening (1)
    text_tokens: Tensor  # (B, T_text) int64
    text_mask: Tensor  # (B, T_text) bool, True where a real token

    @property
    def batch_size(self) -> int:
        return self.state.shape[0]


@dataclass
class PrefixOutput:
    """What the frozen prefix gives the trainable pathway, per observation (cacheable)."""

    view_tokens: dict[str, Tensor]  # view -> (B, P_v, d) final-layer tokens X^v
    context: Tensor  # (B, d) pooled context c
    keys: list[Tensor]  # L x (B, H_kv, T, hd)
    values: list[Tensor]  # L x (B, H_kv, T, hd)
    pad_mask: Tensor  # (B, T) bool, True where a real prefix token

    def to_tensors(self) -> dict[str, Tensor]:
        """Flat name -> tensor map with the batch first: the form the cache stores."""
        out: dict[str, Tensor] = {f"view/{v}": x for v, x in self.view_tokens.items()}
        out["context"] = self.context
        out.update({f"k/{i}": k for i, k in enumerate(self.keys)})
        out.update({f"v/{i}": v for i, v in enumerate(self.values)})
        out["pad_mask"] = self.pad_mask
        return out

    @classmethod
    def from_tensors(cls, tensors: dict[str, Tensor]) -> PrefixOutput:
        num_layers = sum(1 for name in tensors if name.startswith("k/"))
        return cls(
            view_tokens={n.split("/", 1)[1]: x for n, x in tensors.items() if n.startswith("view/")},
            context=tensors["context"],
            keys=[tensors[f"k/{i}"] for i in range(num_layers)],
            values=[tensors[f"v/{i}"] for i in range(num_layers)],
            pad_mask=tensors["pad_mask"],
        )

    def repeat_interleave(self, repeats: int) -> PrefixOutput:
        """Every row `repeats` times in a row (B -> B * repeats): one prefix pass shared by several samples."""
        return PrefixOutput.from_tensors({n: x.repeat_interleave(repeats, dim=0) for n, x in self.to_tensors().items()})

    def to(self, dtype: torch.dtype) -> PrefixOutput:
        """Cast the floating tensors (the mask stays bool)."""
        return PrefixOutput.from_tensors(
            {n: (x if x.dtype == torch.bool else x.to(dtype)) for n, x in self.to_tensors().items()}
        )


@dataclass
class ProposalMasks:
    """Training-only region proposals for one frame: per view, up to K patch-aligned masks."""

    masks: np.ndarray  # (V, K, P) float32 in [0, 1], views in config order
    valid: np.ndarray  # (V, K) bool

    @property
    def any_valid(self) -> bool:
        return bool(self.valid.any())


@dataclass
class EpisodeRecord:
    """One finished episode: T executed steps and T + 1 observations.

    observations[t] is s_t (the observation contract: images, instruction, state); actions[t] is
    the action executed from s_t (the policy's, or the person's where interventions[t]).
    """

    episode_id: str
    observations: list[dict]  # T + 1 entries
    actions: np.ndarray  # (T, A) float32 in [-1, 1]
    rewards: np.ndarray  # (T,) float32
    interventions: np.ndarray  # (T,) bool, h_t
    terminated: bool  # ended in a terminal state (success or an unrecoverable failure): no bootstrap
    truncated: bool  # cut by the time limit: the last observation can still be bootstrapped from
    is_demonstration: bool = False  # a recorded demonstration (every window goes to the demo buffer)
    proposals: dict[int, ProposalMasks] = field(default_factory=dict)  # step index -> masks
    success: bool = False
    info: dict = field(default_factory=dict)  # failure mode, policy version, ...
    # (T, A) the scripted expert's noiseless action at each s_t, where the executed actions carry
    # injected noise (DART demonstrations); behaviour cloning clones these, replay keeps `actions`.
    expert_actions: np.ndarray | None = None
    # The actor's prefix pass of each observation, shipped so the learner need not run it again:
    # `PrefixOutput.to_tensors()` names -> (T + 1, ...) tensors (floating ones bfloat16). None: not shipped.
    prefix: dict[str, Tensor] | None = None

    @property
    def length(self) -> int:
        return int(self.actions.shape[0])


@dataclass
class Window:
    """omega_j = (s_j, a^exec_{j:j+H-1}, R_j, s_{j+H}, m_j) as replay stores it."""

    obs_key: FrameKey  # s_j
    next_obs_key: FrameKey  # s_{j+H} (or the terminal observation)
    actions: np.ndarray  # (H, A) executed actions
    ret: float  # R_j
    bootstrap: float  # m_j: 1 if s_{j+H} may be bootstrapped from, else 0
    has_intervention: bool  # any h_t = 1 inside the window
    proposal_key: FrameKey | None  # frame whose proposal masks supervise s_j (None: no valid proposal)
    mc_return: float = 0.0  # G_j: discounted Monte-Carlo return-to-go from s_j, gamma once per window


@dataclass
class WindowBatch:
    """A sampled batch of windows; frames are fetched (or cached) by key."""

    obs_keys: list[FrameKey]  # B keys of s
    next_obs_keys: list[FrameKey]  # B keys of s'
    actions: Tensor  # (B, H, A) float32
    returns: Tensor  # (B,) float32
    bootstrap: Tensor  # (B,) float32
    from_demo: Tensor  # (B,) bool: drawn from the demo buffer
    masks: Tensor  # (B, V, K, P) float32 proposal masks of s (zeros where none)
    mask_valid: Tensor  # (B, V, K) bool
    mc_returns: Tensor | None = None  # (B,) float32 Monte-Carlo return-to-go G of each window

    def __len__(self) -> int:
        return len(self.obs_keys)

    def select(self, index: Tensor) -> WindowBatch:
        """Rows `index` (1-D long tensor) of this batch."""
        idx = index.tolist()
        kwargs = {}
        for f in fields(self):
            value = getattr(self, f.name)
            if value is None:
                kwargs[f.name] = None
            else:
                kwargs[f.name] = [value[i] for i in idx] if isinstance(value, list) else value[index]
        return WindowBatch(**kwargs)
