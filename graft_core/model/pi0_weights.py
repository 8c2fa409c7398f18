"""pi0 weights in the PyTorch layout of the LeRobot/openpi ports: the PaliGemma prefix out of them.

Those checkpoints are safetensors files (one, or shards) whose keys hold
`paligemma_with_expert.paligemma.` for the backbone, e.g.
`model.paligemma_with_expert.paligemma.model.language_model.layers.0.self_attn.q_proj.weight`, and
`paligemma_with_expert.gemma_expert.` for pi0's action expert; openpi's own port drops the leading
`model.`, and ports made with transformers < 4.52 have `paligemma.language_model.model.layers...` and
`paligemma.vision_tower.vision_model...`. Every such spelling is brought to one canonical form
(`vision_tower.*`, `multi_modal_projector.*`, `language_model.*`, `lm_head.*`) and matched against the
installed transformers' own PaliGemma keys, so the mapping does not depend on its version.

pi0's action expert (`paligemma_with_expert.gemma_expert.model.*`, a Gemma of width 1024: (1 + w)
RMSNorms, a gated MLP, rotary positions) maps layer for layer into an expert built in its form
(`ExpertConfig.layer_style = "gemma"` with its widths: `load_pi0_expert_into`); its input and output
projections (state, noisy action, time and action-out, on pi0's 32 padded action dimensions) have no
counterpart here and are left out.
"""

from __future__ import annotations

import re
from pathlib import Path

import torch
from safetensors import safe_open
from torch import Tensor, nn

PALIGEMMA_MARK = "paligemma_with_expert.paligemma."
EXPERT_MARK = "paligemma_with_expert.gemma_expert."
# pi0's head sizes (SigLIP So400m/14: 16 heads of 72; Gemma 2B: heads of 256), for reading a config off shapes
PI0_VISION_HEAD_DIM = 72
PI0_TEXT_HEAD_DIM = 256
_SHOWN = 5  # keys named in an error, per kind


class Pi0WeightsError(ValueError):
    """pi0 weights that do not fit the PaliGemma prefix; the message names the keys (the first few, with counts)."""


def canonical_key(key: str) -> str:
    """Any port's spelling of a PaliGemma weight -> `vision_tower.*`, `multi_modal_projector.*`,
    `language_model.*` or `lm_head.*` (also for the keys of transformers' own PaliGemma modules)."""
    if PALIGEMMA_MARK in key:
        key = key.split(PALIGEMMA_MARK, 1)[1]
    key = key.removeprefix("model.")
    if key.startswith("language_model.model."):
        key = "language_model." + key.removeprefix("language_model.model.")
    elif key.startswith("language_model.lm_head."):
        key = "lm_head." + key.removeprefix("language_model.lm_head.")
    if key.startswith("vision_tower.vision_model."):
        key = "vision_tower." + key.removeprefix("vision_tower.vision_model.")
    return key


def to_pi0_key(canonical: str, root: str = "model.") -> str:
    """A canonical key in the LeRobot pi0 port's spelling (transformers >= 4.52 layout); `root` "" gives
    openpi's own."""
    if canonical.startswith("vision_tower."):
        tail = "model.vision_tower.vision_model." + canonical.removeprefix("vision_tower.")
    elif canonical.startswith("lm_head."):
        tail = canonical
    else:
        tail = "model." + canonical
    return f"{root}{PALIGEMMA_MARK}{tail}"


def weight_files(folder: str | Path) -> list[Path]:
    """The safetensors files of a checkpoint folder (a single file or shards), or the file itself."""
    path = Path(folder)
    files = [path] if path.is_file() else sorted(path.glob("*.safetensors"))
    if not files:
        raise FileNotFoundError(f"{path}: no safetensors weights")
    return files


class StoredWeight:
    """A weight left in its safetensors file until it is copied: its shape is known without reading it."""

    def __init__(self, file: Path, key: str, shape: tuple[int, ...]) -> None:
        self.file, self.key, self.shape = file, key, torch.Size(shape)

    def load(self) -> Tensor:
        with safe_open(str(self.file), framework="pt") as handle:
            return handle.get_tensor(self.key)


def read_pi0_prefix_state(folder: str | Path) -> dict[str, StoredWeight]:
    """The PaliGemma weights of a pi0 checkpoint under canonical keys, left in their files (only their
    shapes are read; `load_pi0_prefix_into` copies them one at a time)."""
    state: dict[str, StoredWeight] = {}
    seen: list[str] = []
    for file in weight_files(folder):
        with safe_open(str(file), framework="pt") as handle:
            for key in handle.keys():
                seen.append(key)
                if PALIGEMMA_MARK in key:
                    state[canonical_key(key)] = StoredWeight(file, key, tuple(handle.get_slice(key).get_shape()))
    if not state:
        raise Pi0WeightsError(
            f"{folder}: no keys holding {PALIGEMMA_MARK!r} among {len(seen)} (first: {seen[:_SHOWN]}); "
            "not a pi0 checkpoint in the PyTorch layout"
        )
    return state


def count_expert_keys(folder: str | Path) -> int:
    """How many of a pi0 checkpoint's weights belong to its own action expert (never mapped)."""
    count = 0
    for file in weight_files(folder):
        with safe_open(str(file), framework="pt") as handle:
            count += sum(1 for key in handle.keys() if EXPERT_MARK in key)
    return count


def _layer_count(state: dict[str, Tensor], stem: str) -> int:
    pattern = re.compile(re.escape(stem) + r"(\d+)\.")
    indices = {int(m.group(1)) for key in state if (m := pattern.match(key))}
    return max(indices) + 1 if indices else 0


def infer_paligemma_config(
    state: dict[str, Tensor | StoredWeight],
    vision_head_dim: int = PI0_VISION_HEAD_DIM,
    text_head_dim: int = PI0_TEXT_HEAD_DIM,
):
    """A PaliGemmaConfig read off canonical weights' shapes; head sizes cannot be, so they are pi0's unless given."""
    from transformers import GemmaConfig, PaliGemmaConfig, SiglipVisionConfig

    def shape(key: str) -> tuple[int, ...]:
        if key not in state:
            raise Pi0WeightsError(f"cannot read the architecture: weight {key!r} is missing")
        return tuple(state[key].shape)

    vision_width, _, patch, _ = shape("vision_tower.embeddings.patch_embedding.weight")
    positions = shape("vision_tower.embeddings.position_embedding.weight")[0]
    side = round(positions**0.5)
    embed_key = (
        "language_model.embed_tokens.weight" if "language_model.embed_tokens.weight" in state else "lm_head.weight"
    )
    vocab, width = shape(embed_key)
    vision = SiglipVisionConfig(
        hidden_size=vision_width,
        intermediate_size=shape("vision_tower.encoder.layers.0.mlp.fc1.weight")[0],
        num_hidden_layers=_layer_count(state, "vision_tower.encoder.layers."),
        num_attention_heads=vision_width // vision_head_dim,
        image_size=side * patch,
        patch_size=patch,
        projection_dim=width,
        hidden_act="gelu_pytorch_tanh",
        layer_norm_eps=1e-6,
        vision_use_head=False,
    )
    text = GemmaConfig(
        vocab_size=vocab,
        hidden_size=width,
        intermediate_size=shape("language_model.layers.0.mlp.gate_proj.weight")[0],
        num_hidden_layers=_layer_count(state, "language_model.layers."),
        num_attention_heads=shape("language_model.layers.0.self_attn.q_proj.weight")[0] // text_head_dim,
        num_key_value_heads=shape("language_model.layers.0.self_attn.k_proj.weight")[0] // text_head_dim,
        head_dim=text_head_dim,
        hidden_activation="gelu_pytorch_tanh",
        rms_norm_eps=1e-6,
    )
    # The image placeholder: the vocabulary's last id, which no instruction uses (its embedding is replaced
    # by the image features); inside the vocabulary, so every transformers version can embed it.
    token = vocab - 1
    return PaliGemmaConfig(
        vision_config=vision.to_dict(),
        text_config=text.to_dict(),
        image_token_id=token,
        image_token_index=token,
        projection_dim=width,
    )


# pi0's expert layer weight (after `gemma_expert.model.layers.i.`) -> this project's ExpertLayer weight;
# k_proj and v_proj together make `kv.weight` (keys first).
EXPERT_LAYER_KEYS = {
    "input_layernorm.weight": "norm_attn.weight",
    "self_attn.q_proj.weight": "q.weight",
    "self_attn.o_proj.weight": "out.weight",
    "post_attention_layernorm.weight": "norm_mlp.weight",
    "mlp.gate_proj.weight": "mlp.gate.weight",
    "mlp.up_proj.weight": "mlp.up.weight",
    "mlp.down_proj.weight": "mlp.down.weight",
}
EXPERT_KV_KEYS = ("self_attn.k_proj.weight", "self_attn.v_proj.weight")


def expert_canonical_key(key: str) -> str:
    """Any port's spelling of a pi0 expert weight -> `layers.i.*`, `norm.weight`, ... (Gemma's own names)."""
    return key.split(EXPERT_MARK, 1)[1].removeprefix("model.")


def read_pi0_expert_state(folder: str | Path) -> dict[str, StoredWeight]:
    """pi0's action expert weights under `expert_canonical_key` names, left in their files."""
    state: dict[str, StoredWeight] = {}
    for file in weight_files(folder):
        with safe_open(str(file), framework="pt") as handle:
            for key in handle.keys():
                if EXPERT_MARK in key:
                    shape = tuple(handle.get_slice(key).get_shape())
                    state[expert_canonical_key(key)] = StoredWeight(file, key, shape)
    if not state:
        raise Pi0WeightsError(f"{folder}: no keys holding {EXPERT_MARK!r}: no pi0 action expert to map")
    return state


def pi0_expert_sizes(state: dict[str, Tensor | StoredWeight], head_dim: int = PI0_TEXT_HEAD_DIM) -> dict[str, int]:
    """ExpertConfig's width, MLP width and query heads for pi0's expert (its layer count is the prefix's)."""
    for key in ("layers.0.self_attn.q_proj.weight", "layers.0.mlp.gate_proj.weight"):
        if key not in state:
            raise Pi0WeightsError(f"cannot read the expert's sizes: weight {key!r} is missing")
    q = tuple(state["layers.0.self_attn.q_proj.weight"].shape)  # (heads * hd, width)
    mlp_width = tuple(state["layers.0.mlp.gate_proj.weight"].shape)[0]
    return {"width": q[1], "mlp_width": mlp_width, "num_heads": q[0] // head_dim}


def load_pi0_expert_into(
    expert: nn.Module, state: dict[str, Tensor | StoredWeight], source: str = "pi0 weights"
) -> int:
    """Copy pi0's action expert weights into `expert` (its `layers` in Gemma form and `final_norm`); returns how
    many of this project's weights were filled. Every layer weight and the final norm must be there with its
    shape, else nothing is copied and the error names them; pi0's other expert weights are left out."""

    own = {name: p for name, p in expert.named_parameters() if name.startswith(("layers.", "final_norm."))}
    plan: dict[str, list[str]] = {"final_norm.weight": ["norm.weight"]}  # own weight <- pi0 weights (concatenated)
    for i in range(len(expert.layers)):
        plan.update({f"layers.{i}.{ours}": [f"layers.{i}.{theirs}"] for theirs, ours in EXPERT_LAYER_KEYS.items()})
        plan[f"layers.{i}.kv.weight"] = [f"layers.{i}.{k}" for k in EXPERT_KV_KEYS]
    absent = [ours for ours in plan if ours not in own]
    if absent:
        raise Pi0WeightsError(
            f"{source}: this expert has no {absent[0]!r} (build it with ExpertConfig.layer_style 'gemma')"
        )
    missing = sorted(k for keys in plan.values() for k in keys if k not in state)
    mismatched = []
    for ours, theirs in plan.items():
        if all(k in state for k in theirs):
            rows = sum(tuple(state[k].shape)[0] for k in theirs)
            shape = (rows, *tuple(state[theirs[0]].shape)[1:])
            if shape != tuple(own[ours].shape):
                mismatched.append(f"{'+'.join(theirs)} {shape} (expected {tuple(own[ours].shape)})")
    _refuse_unfit(f"{source}: pi0's action expert does not fit this expert", missing, mismatched)
    with torch.no_grad():
        for ours, theirs in plan.items():
            own[ours].copy_(torch.cat([_tensor(state[k]) for k in theirs]))
    return len(plan)


def _tensor(value: Tensor | StoredWeight) -> Tensor:
    return value.load() if isinstance(value, StoredWeight) else value


def _first(names: list[str]) -> str:
    return ", ".join(names[:_SHOWN]) + (", ..." if len(names) > _SHOWN else "")


def _refuse_unfit(what: str, missing: list[str], mismatched: list[str], unexpected: list[str] = ()) -> None:
    """Raise Pi0WeightsError naming the missing, mis-shaped and unexpected keys (the first few, with counts)."""
    problems = []
    if missing:
        problems.append(f"{len(missing)} missing: {_first(missing)}")
    if mismatched:
        problems.append(f"{len(mismatched)} with mismatched shapes: {_first(mismatched)}")
    if unexpected:
        problems.append(f"{len(unexpected)} unexpected: {_first(unexpected)}")
    if problems:
        raise Pi0WeightsError(f"{what}; " + "; ".join(problems))


def load_pi0_prefix_into(model: nn.Module, state: dict[str, Tensor | StoredWeight], source: str = "pi0 weights") -> int:
    """Copy canonical PaliGemma weights (tensors, or weights still in their files, read one at a time)
    into a transformers PaliGemma `model`; returns how many were copied.

    Every weight of the model (the LM head aside: tied to the embeddings, and no prefix reads it) must be
    present with its shape, and every given weight must have a place; otherwise nothing is copied and the
    error names the missing, unexpected and mis-shaped keys (the first few of each, with counts).
    """
    own = model.state_dict()
    by_canonical = {canonical_key(name): name for name in own}
    state = dict(state)
    if "language_model.embed_tokens.weight" not in state and "lm_head.weight" in state:
        state["language_model.embed_tokens.weight"] = state["lm_head.weight"]  # tied in PaliGemma
    state.pop("lm_head.weight", None)
    wanted = sorted(k for k in by_canonical if not k.startswith("lm_head."))
    missing = sorted(set(wanted) - set(state))
    unexpected = sorted(set(state) - set(by_canonical))
    mismatched = [
        f"{key} {tuple(state[key].shape)} (expected {tuple(own[by_canonical[key]].shape)})"
        for key in sorted(set(state) & set(wanted))
        if tuple(state[key].shape) != tuple(own[by_canonical[key]].shape)
    ]
    _refuse_unfit(f"{source}: the PaliGemma weights do not fit the backbone", missing, mismatched, unexpected)
    with torch.no_grad():
        for key in wanted:  # in place, one at a time: the model's memory and one weight's at most
            own[by_canonical[key]].copy_(_tensor(state[key]))
    return len(wanted)
