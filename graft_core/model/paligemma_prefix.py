"""A pretrained PaliGemma (SigLIP + Gemma) as the frozen prefix, behind the PrefixEncoder interface.

pi0 builds its prefix this way: every camera view through SigLIP and the projector (one token per patch),
the instruction's tokens after them, and the whole sequence through Gemma with full attention inside the
prefix. The Gemma pass runs once, with its cache on; the cache's per-layer keys and values (after the
rotary embedding) are what the action expert attends to, layer by layer.

Needs the optional `transformers` dependency (`pip install graft-console[paligemma]`); nothing is ever
downloaded: a backbone is loaded from a local folder only.

Dimension legend: B batch, V views, P patches per view (image tokens), T prefix tokens, d Gemma width,
L Gemma layers, H_kv key/value heads, hd head dim, T_text instruction tokens.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import torch
import torch.nn.functional as F
from safetensors import safe_open
from torch import Tensor

from graft_core.config import PrefixConfig
from graft_core.model.prefix import PrefixEncoder
from graft_core.model.tokenizer import tokenize
from graft_core.types import ObsBatch, PrefixOutput

TOKENIZER_FILES = ("tokenizer.json", "tokenizer.model", "tokenizer_config.json")


def require_transformers():
    try:
        import transformers
    except ImportError as err:  # the optional extra is not installed
        raise ImportError("the PaliGemma backbone needs transformers: pip install 'graft-console[paligemma]'") from err
    return transformers


def cache_layers(cache) -> list[tuple[Tensor, Tensor]]:
    """Per layer (keys, values), each (B, H_kv, T, hd), from a transformers cache (any recent layout)."""
    if hasattr(cache, "layers"):  # transformers >= 4.56: one object per layer
        return [(layer.keys, layer.values) for layer in cache.layers]
    if hasattr(cache, "key_cache"):  # older DynamicCache
        return list(zip(cache.key_cache, cache.value_cache, strict=True))
    return [(k, v) for k, v in cache]  # legacy tuple of tuples


class PaliGemmaPrefix(PrefixEncoder):
    """The prefix of pi0: both views through SigLIP, the instruction, one Gemma pass with its cache.

    Images (B, H, W, 3) uint8 of any size are resized to the vision tower's input size and scaled to
    [-1, 1] (SigLIP's normalisation). The instruction's ids are the observation's hashed ids, clipped into
    Gemma's vocabulary; with a tokenizer, instructions registered with `register_instructions` are given to
    Gemma as that tokenizer's ids instead (the observation contract carries ids, not text).
    """

    def __init__(
        self,
        model,
        cfg: PrefixConfig,
        tokenizer=None,
        output_dtype: torch.dtype | None = torch.float32,
    ) -> None:
        """`model`: a transformers PaliGemmaForConditionalGeneration (or its PaliGemmaModel);
        `output_dtype`: the dtype of the returned tensors (None: the backbone's own)."""
        super().__init__()
        self.cfg = cfg
        self.model = model  # frozen: the policy never trains it
        self.tokenizer = tokenizer
        self.output_dtype = output_dtype
        config = model.config
        text, vision = config.text_config, config.vision_config
        if vision.image_size % vision.patch_size:
            raise ValueError(f"vision image size {vision.image_size} is not a multiple of patch {vision.patch_size}")
        self.views = cfg.views
        self.width = text.hidden_size
        self.num_layers = text.num_hidden_layers
        self.num_kv_heads = text.num_key_value_heads
        self.head_dim = getattr(text, "head_dim", None) or text.hidden_size // text.num_attention_heads
        self.image_size = vision.image_size
        token = getattr(config, "image_token_id", None)  # `image_token_index` in transformers < 4.48
        self.image_token_id = token if token is not None else config.image_token_index
        self.vocab_size = text.vocab_size
        num_patches = (vision.image_size // vision.patch_size) ** 2
        self._slices = {v: slice(i * num_patches, (i + 1) * num_patches) for i, v in enumerate(cfg.views)}
        self._num_image_tokens = len(cfg.views) * num_patches
        self._instructions: dict[tuple[int, ...], list[int]] = {}
        # transformers < 4.52: the wrapper holds a GemmaForCausalLM and returns logits and hidden states
        self._legacy = not hasattr(model, "model") and hasattr(getattr(model, "language_model", None), "lm_head")
        self.requires_grad_(False)
        self.eval()

    # ----- the interface ---------------------------------------------------------------------------------
    @property
    def view_token_slices(self) -> dict[str, slice]:
        return self._slices

    def train(self, mode: bool = True) -> PaliGemmaPrefix:
        """Always in evaluation mode: the backbone is frozen."""
        return super().train(False)

    @property
    def _base(self):
        """The PaliGemmaModel (vision tower, projector, Gemma) inside the LM head's wrapper (transformers >=
        4.52), or the wrapper itself in older versions (which then returns hidden states, not a last state)."""
        inner = getattr(self.model, "model", None)
        return inner if inner is not None and hasattr(inner, "vision_tower") else self.model

    @property
    def _dtype(self) -> torch.dtype:
        return next(self.model.parameters()).dtype

    def pixel_values(self, images: Tensor) -> Tensor:
        """(B, H, W, 3) uint8 -> (B, 3, S, S) in [-1, 1] at the vision tower's size S."""
        if images.ndim != 4 or images.shape[-1] != 3:
            raise ValueError(f"expected images of shape (B, H, W, 3), got {tuple(images.shape)}")
        pixels = images.permute(0, 3, 1, 2).float() / 255.0  # (B, 3, H, W)
        if pixels.shape[-2:] != (self.image_size, self.image_size):
            size = (self.image_size, self.image_size)
            pixels = F.interpolate(pixels, size=size, mode="bilinear", align_corners=False, antialias=True)
        return (pixels.clamp(0.0, 1.0) - 0.5) / 0.5

    def text_ids(self, tokens: Tensor, mask: Tensor) -> tuple[Tensor, Tensor]:
        """The instruction's ids for Gemma (B, T_text) and their mask: a registered instruction's tokenizer
        ids, otherwise the hashed ids clipped into the vocabulary (never the image token)."""
        limit = min(self.vocab_size, self.image_token_id)
        ids = torch.where(tokens >= limit, tokens % limit, tokens)
        if not self._instructions:
            return ids, mask
        ids, mask = ids.clone(), mask.clone()
        for row, (row_ids, row_mask) in enumerate(zip(tokens.tolist(), mask.tolist(), strict=True)):
            known = self._instructions.get(tuple(t for t, m in zip(row_ids, row_mask, strict=True) if m))
            if known is not None:
                known = known[: ids.shape[1]]
                ids[row] = 0
                mask[row] = False
                ids[row, : len(known)] = torch.tensor(known, device=ids.device)
                mask[row, : len(known)] = True
        return ids, mask

    def register_instructions(self, texts: list[str]) -> None:
        """Give Gemma these instructions through the tokenizer: an observation whose hashed ids are one of
        them is encoded with the tokenizer's ids (as PaliGemma's prompt: BOS, text, newline)."""
        if self.tokenizer is None:
            raise ValueError("this backbone has no tokenizer; instructions use the hashed ids")
        hashed, hashed_mask = tokenize(texts, self.cfg.vocab_size, self.cfg.max_text_tokens)
        for text, row, row_mask in zip(texts, hashed.tolist(), hashed_mask.tolist(), strict=True):
            ids = self.tokenizer(text.strip() + "\n", add_special_tokens=True)["input_ids"]
            key = tuple(t for t, m in zip(row, row_mask, strict=True) if m)
            self._instructions[key] = list(ids)[: self.cfg.max_text_tokens]

    @torch.no_grad()
    def forward(self, obs: ObsBatch) -> PrefixOutput:
        b = obs.batch_size
        device = obs.state.device
        pixels = torch.stack([self.pixel_values(obs.images[v]) for v in self.views], dim=1)  # (B, V, 3, S, S)
        pixels = pixels.flatten(0, 1).to(self._dtype)  # (B * V, 3, S, S): view order within each row
        text, text_mask = self.text_ids(obs.text_tokens, obs.text_mask)  # (B, T_text)
        image_ids = torch.full((b, self._num_image_tokens), self.image_token_id, dtype=torch.long, device=device)
        input_ids = torch.cat([image_ids, text.long()], dim=1)  # (B, T)
        pad_mask = torch.cat([torch.ones_like(image_ids, dtype=torch.bool), text_mask.bool()], dim=1)  # (B, T)
        out = self._base(
            input_ids=input_ids,
            pixel_values=pixels,
            attention_mask=pad_mask.long(),
            token_type_ids=torch.zeros_like(input_ids),  # all prefix: full attention within it, as pi0
            use_cache=True,
            output_hidden_states=True if self._legacy else None,
        )
        cache = getattr(out, "cache", None)
        if cache is None:
            cache = out.past_key_values
        layers = cache_layers(cache)
        if len(layers) != self.num_layers:
            raise RuntimeError(f"the backbone's cache has {len(layers)} layers, expected {self.num_layers}")
        x = getattr(out, "last_hidden_state", None)  # (B, T, d), after Gemma's final norm
        if x is None:
            x = out.hidden_states[-1]
        weights = pad_mask.to(x.dtype).unsqueeze(-1)  # (B, T, 1)
        context = (x * weights).sum(1) / weights.sum(1)  # (B, d)
        prefix = PrefixOutput(
            view_tokens={v: x[:, s] for v, s in self._slices.items()},
            context=context,
            keys=[k for k, _ in layers],
            values=[v for _, v in layers],
            pad_mask=pad_mask,
        )
        return prefix if self.output_dtype is None else prefix.to(self.output_dtype)

    # ----- loading ---------------------------------------------------------------------------------------
    @classmethod
    def from_config(cls, paligemma_config, cfg: PrefixConfig, **kwargs) -> PaliGemmaPrefix:
        """Random weights (tests, shapes): a PaliGemmaConfig."""
        transformers = require_transformers()
        return cls(transformers.PaliGemmaForConditionalGeneration(paligemma_config), cfg, **kwargs)

    @classmethod
    def from_pretrained(
        cls, folder: str | Path, cfg: PrefixConfig, dtype: torch.dtype | None = None, **kwargs
    ) -> PaliGemmaPrefix:
        """A PaliGemma checkpoint in the transformers layout (config.json + safetensors) in a local folder;
        its tokenizer too when the folder has one."""
        transformers = require_transformers()
        folder = Path(folder)
        if not (folder / "config.json").is_file():
            raise FileNotFoundError(f"{folder}: no config.json of a PaliGemma checkpoint")
        extra = {} if dtype is None else {"dtype": dtype}
        model = transformers.PaliGemmaForConditionalGeneration.from_pretrained(
            str(folder), local_files_only=True, **extra
        )
        kwargs.setdefault("tokenizer", load_tokenizer(folder))
        return cls(model, cfg, **kwargs)

    @classmethod
    def from_pi0(
        cls,
        folder: str | Path,
        cfg: PrefixConfig,
        paligemma_config=None,
        dtype: torch.dtype | None = None,
        **kwargs,
    ) -> PaliGemmaPrefix:
        """The prefix of a pi0 checkpoint in the PyTorch layout of the LeRobot/openpi ports (a folder of
        safetensors whose keys hold `paligemma_with_expert.paligemma.`). Without `paligemma_config`, the
        architecture is read from the weights' shapes (with pi0's head sizes)."""
        from graft_core.model.pi0_weights import infer_paligemma_config, load_pi0_prefix_into, read_pi0_prefix_state

        transformers = require_transformers()
        state = read_pi0_prefix_state(folder)
        if paligemma_config is None:
            paligemma_config = infer_paligemma_config(state)
        model = transformers.PaliGemmaForConditionalGeneration(paligemma_config)
        load_pi0_prefix_into(model, state, source=str(folder))
        if dtype is not None:
            model = model.to(dtype)
        kwargs.setdefault("tokenizer", load_tokenizer(folder))
        return cls(model, cfg, **kwargs)


def load_tokenizer(folder: str | Path):
    """The folder's tokenizer (local files only), or None when it has none."""
    folder = Path(folder)
    if not any((folder / name).is_file() for name in TOKENIZER_FILES):
        return None
    return require_transformers().AutoTokenizer.from_pretrained(str(folder), local_files_only=True)


def load_backbone(folder: str | Path, cfg: PrefixConfig, **kwargs) -> PaliGemmaPrefix:
    """A local PaliGemma (transformers layout: config.json of model_type "paligemma") or pi0 folder."""
    folder = Path(folder)
    if not folder.is_dir():
        raise FileNotFoundError(f"{folder}: backbone folder not found")
    if _is_transformers_folder(folder):
        return PaliGemmaPrefix.from_pretrained(folder, cfg, **kwargs)
    return PaliGemmaPrefix.from_pi0(folder, cfg, **kwargs)


def _is_transformers_folder(folder: Path) -> bool:
    try:
        return json.loads((folder / "config.json").read_text()).get("model_type") == "paligemma"
    except (OSError, json.JSONDecodeError, AttributeError):
        return False


def backbone_grid(folder: str | Path) -> tuple[int, int]:
    """(image size, patch size) of a local backbone's vision tower, read without loading its weights."""
    folder = Path(folder)
    if _is_transformers_folder(folder):
        vision = require_transformers().AutoConfig.from_pretrained(str(folder), local_files_only=True).vision_config
        return vision.image_size, vision.patch_size
    from graft_core.model.pi0_weights import PALIGEMMA_MARK, weight_files

    shapes = {}
    for file in weight_files(folder):
        with safe_open(str(file), framework="pt") as handle:
            for key in handle.keys():
                if PALIGEMMA_MARK in key and ".embeddings." in key and "vision" in key:
                    shapes[key.rsplit(".embeddings.", 1)[1]] = handle.get_slice(key).get_shape()
    if "patch_embedding.weight" not in shapes or "position_embedding.weight" not in shapes:
        raise FileNotFoundError(f"{folder}: neither a PaliGemma config.json nor pi0 weights with a vision tower")
    patch = shapes["patch_embedding.weight"][-1]
    return round(shapes["position_embedding.weight"][0] ** 0.5) * patch, patch


def paligemma_prefix_config(cfg: PrefixConfig, folder: str | Path) -> PrefixConfig:
    """`cfg` set to the local backbone in `folder`, its image and patch sizes the vision tower's (so the
    images are rendered at its input size and proposal masks have its patch grid)."""
    image_size, patch_size = backbone_grid(folder)
    return dataclasses.replace(
        cfg, backbone="paligemma", backbone_path=str(folder), image_size=image_size, patch_size=patch_size
    )
