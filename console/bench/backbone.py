"""Which prefix a benchmark times: the embedded one, or PaliGemma (a named shape with random weights, or a
local checkpoint), on which device. `add_backbone_arguments` gives a command the flags."""

from __future__ import annotations

import argparse
import dataclasses
from dataclasses import dataclass

import torch

from console.run.factory import checked_device
from graft_core.config import ModelConfig
from graft_core.model.policy import GraftPolicy


@dataclass(frozen=True)
class BackboneChoice:
    backbone: str = "embedded"  # "embedded" | "paligemma"
    config: str | None = None  # a PaliGemma preset (graft_core.model.paligemma_presets), random weights
    path: str | None = None  # or a local PaliGemma / pi0 folder
    device: str = "cpu"

    @property
    def label(self) -> str:
        if self.backbone == "embedded":
            return "embedded"
        return f"paligemma {self.config or self.path}"

    def check(self) -> None:
        """A ValueError naming what is wrong with the choice, before anything is built."""
        if self.backbone not in ("embedded", "paligemma"):
            raise ValueError(f"unknown backbone {self.backbone!r}; expected embedded or paligemma")
        if self.backbone == "paligemma" and bool(self.config) == bool(self.path):
            raise ValueError("the paligemma backbone needs one of --config NAME (random weights) or --backbone-path")
        if self.backbone == "embedded" and (self.config or self.path):
            raise ValueError("--config and --backbone-path choose a PaliGemma: add --backbone paligemma")
        if self.config:
            from graft_core.model.paligemma_presets import preset

            preset(self.config)
        checked_device(self.device)

    def policy(self, cfg: ModelConfig, seed: int = 0) -> tuple[GraftPolicy, ModelConfig]:
        """A policy on this backbone (its trainable pathway seeded by `seed`) on the device, and the model
        config it was built with (the prefix's grid and, for PaliGemma, pi0's action expert widths)."""
        self.check()
        if self.backbone == "embedded":
            torch.manual_seed(seed)
            return GraftPolicy(cfg).to(self.device), cfg
        from graft_core.model.paligemma_prefix import paligemma_prefix_config
        from graft_core.model.paligemma_presets import PRESETS, random_backbone, sized_model_config

        if self.config:
            prefix, sized = random_backbone(self.config, cfg, seed)
        else:  # the expert at pi0's widths, the grid the folder's vision tower's
            sized = sized_model_config(cfg, PRESETS["pi0"])
            sized = dataclasses.replace(sized, prefix=paligemma_prefix_config(sized.prefix, self.path))
            prefix = None  # GraftPolicy loads it from backbone_path
        torch.manual_seed(seed)  # the pathway's weights, whatever building the backbone drew
        return GraftPolicy(sized, prefix=prefix).to(self.device), sized


def add_backbone_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--backbone", choices=("embedded", "paligemma"), default="embedded", help="the frozen prefix")
    parser.add_argument(
        "--config",
        default=None,
        help="PaliGemma shape with random weights: pi0 (SigLIP So400m + Gemma 2B), pi0-slim (pi0's widths, "
        "depth / 9, 112 px: CPU-sized) or tiny",
    )
    parser.add_argument("--backbone-path", default=None, help="or a local PaliGemma / pi0 folder (never downloaded)")
    parser.add_argument("--device", default="cpu", help="cpu or cuda[:N]")


def backbone_choice(args: argparse.Namespace, command: str) -> BackboneChoice:
    choice = BackboneChoice(args.backbone, args.config, args.backbone_path, args.device)
    try:
        choice.check()
    except (ValueError, ImportError) as err:
        raise SystemExit(f"{command}: {err}") from None
    return choice
