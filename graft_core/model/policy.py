"""GraftPolicy: the frozen prefix, the optional view anchors and the action head, with two verbs.

`encode` runs the frozen prefix (live observations always run it fresh); `act` samples a chunk from a
prefix output. Everything except the prefix is trainable and is what the learner publishes.
Dimension legend: B batch, V views, N anchors, P patches, H horizon, A action dim, T prefix tokens.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor, nn

from graft_core.config import ModelConfig, PrefixConfig
from graft_core.model.action_expert import ActionExpert
from graft_core.model.anchors import AnchorOutput, ViewAnchors
from graft_core.model.heads import ActionHead, make_head
from graft_core.model.prefix import PrefixEncoder, TinyVLMPrefix
from graft_core.model.weights import check_state_fits
from graft_core.types import ObsBatch, PrefixOutput


@dataclass
class PolicyOutput:
    actions: Tensor  # (B, H, A) in [-1, 1]
    raw_actions: Tensor  # (B, H, A) before clamping
    anchors: AnchorOutput | None  # raw anchor attention A^v lives here (graft, graft-union)
    action_attention: Tensor | None  # (B, H, T) final-layer action-token attention (when asked)


def build_prefix(cfg: PrefixConfig) -> PrefixEncoder:
    """The frozen prefix `cfg.backbone` names: the embedded one, or a PaliGemma/pi0 from a local folder."""
    if cfg.backbone == "embedded":
        return TinyVLMPrefix(cfg)
    if cfg.backbone == "paligemma":
        if not cfg.backbone_path:
            raise ValueError("the paligemma backbone needs prefix.backbone_path (a local PaliGemma or pi0 folder)")
        from graft_core.model.paligemma_prefix import load_backbone  # needs the optional transformers

        return load_backbone(cfg.backbone_path, cfg)
    raise ValueError(f"unknown prefix backbone {cfg.backbone!r}; expected 'embedded' or 'paligemma'")


class GraftPolicy(nn.Module):
    def __init__(self, cfg: ModelConfig, prefix: PrefixEncoder | None = None) -> None:
        super().__init__()
        self.cfg = cfg
        self.prefix = prefix if prefix is not None else build_prefix(cfg.prefix)
        grid = cfg.prefix.patches_per_view  # proposal masks and token-reading critics are sized by the config
        off = {v: self.prefix.patches_per_view(v) for v in self.prefix.views if self.prefix.patches_per_view(v) != grid}
        if off:
            raise ValueError(
                f"the prefix gives {off} patch tokens per view where the config's grid has {grid} "
                "((image_size / patch_size)^2): set prefix.image_size and prefix.patch_size to the backbone's"
            )
        self.anchors = (
            ViewAnchors(cfg.anchors, self.prefix.views, self.prefix.width, cfg.expert.width)
            if cfg.anchors.enabled
            else None
        )
        self.head: ActionHead = make_head(cfg.expert, ActionExpert(cfg.expert, self.prefix))
        self.freeze_prefix()

    def freeze_prefix(self) -> None:
        """The prefix is frozen during adaptation: no gradients, and never in training mode."""
        self.prefix.requires_grad_(False)
        self.prefix.eval()

    def train(self, mode: bool = True) -> GraftPolicy:
        super().train(mode)
        self.prefix.eval()
        return self

    @torch.no_grad()
    def encode(self, obs: ObsBatch) -> PrefixOutput:
        return self.prefix(obs)

    def condition(self, prefix: PrefixOutput) -> AnchorOutput | None:
        """Anchor tokens and raw attention for this prefix output (None without anchors)."""
        if self.anchors is None:
            return None
        return self.anchors(prefix.view_tokens, prefix.context)

    def act(
        self,
        prefix: PrefixOutput,
        state: Tensor,
        anchors: AnchorOutput | None = None,
        generator: torch.Generator | None = None,
        return_attention: bool = False,
    ) -> PolicyOutput:
        """Sample a chunk; pass `anchors` to reuse a conditioning already computed."""
        if anchors is None:
            anchors = self.condition(prefix)
        tokens = None if anchors is None else anchors.tokens
        sample = self.head.sample(prefix, state, tokens, generator=generator, return_attention=return_attention)
        return PolicyOutput(sample.actions, sample.raw, anchors, sample.action_attention)

    @torch.no_grad()
    def infer(self, obs: ObsBatch, generator: torch.Generator | None = None) -> PolicyOutput:
        """Live inference: a fresh prefix pass, then one chunk; attention kept for the console."""
        prefix = self.encode(obs)
        return self.act(prefix, obs.state, generator=generator, return_attention=True)

    def patch_attention(self, out: PolicyOutput) -> dict[str, Tensor]:
        """Per view, what the console paints: anchors' raw attention (B, N, P), or, without anchors,
        the action tokens' final-layer attention to that view's patches averaged over the chunk (B, 1, P)."""
        if out.anchors is not None:
            return dict(out.anchors.attention)
        if out.action_attention is None:
            raise ValueError("no attention was recorded; sample with return_attention=True")
        slices = self.prefix.view_token_slices
        return {v: out.action_attention[:, :, s].mean(1, keepdim=True) for v, s in slices.items()}

    def trainable_parameters(self) -> list[nn.Parameter]:
        return [p for name, p in self.named_parameters() if not name.startswith("prefix.")]

    def trainable_state_dict(self) -> dict[str, Tensor]:
        """A detached copy of every trainable weight: what the learner publishes to the actor."""
        return {k: v.detach().clone() for k, v in self.state_dict().items() if not k.startswith("prefix.")}

    def load_trainable_state_dict(self, state: dict[str, Tensor]) -> None:
        own_state = {k: v for k, v in self.state_dict().items() if not k.startswith("prefix.")}
        # Checked whole before any weight is copied, so a refused state leaves the policy as it was.
        check_state_fits(own_state, state, "trainable weights of this policy", finite=True)
        self.load_state_dict(state, strict=False)
