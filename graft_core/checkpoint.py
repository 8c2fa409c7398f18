"""Checkpoints: weights as safetensors beside a JSON config, the pretrained prior, and policies built from it.

A checkpoint is a folder holding `model.safetensors` (the state dict) and `config.json`
({"format", "version", "kind", "model": asdict(ModelConfig), "weights_dtype", "meta": {...}}), where
meta says how it was made (command, seed, steps, data). The pretrained PRIOR is one such checkpoint
of a `PriorModel`: the prefix, the anchors, a flow-matching head and a consistency head, each head
with its own action expert. `policy_from_prior` turns it into any method's GraftPolicy; every method
starts from the same prefix weights:

- rl-fm: prefix + flow head;
- rl-cp: prefix + consistency head (trained with and without anchor tokens, so it works without);
- graft-union, graft: prefix + consistency head + anchors.

A prefix trained here (the embedded one) is stored with the rest. A pretrained backbone (PaliGemma, pi0)
is not: it stays in its own folder, which the config names (`prefix.backbone_path`), and loading builds
it from there (or from `backbone_path=`, where the folder lives on this machine); every other weight is
checked as usual.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import typing
from pathlib import Path

import torch
from safetensors import SafetensorError
from safetensors.torch import load_file, save_file
from torch import Tensor, nn

from graft_core.config import ModelConfig, method_config
from graft_core.model.action_expert import ActionExpert
from graft_core.model.anchors import ViewAnchors
from graft_core.model.heads import ConsistencyHead, FlowMatchingHead
from graft_core.model.policy import GraftPolicy, build_prefix

WEIGHTS_FILE = "model.safetensors"
CONFIG_FILE = "config.json"
FORMAT_NAME = "graft.checkpoint"
# 2: the action expert adds the state and time embeddings to its action tokens; a version-1 model's
# weights were trained without that, so they would load but act differently.
FORMAT_VERSION = 2
PRIOR_KIND = "prior"
DEFAULT_PRIOR_DIR = Path(__file__).resolve().parent / "assets" / "prior"


class CheckpointError(RuntimeError):
    """A checkpoint that is missing, unreadable or does not fit the model; the message names the file."""

    def __init__(self, path: str | Path, reason: str) -> None:
        super().__init__(f"{path}: {reason}")
        self.path = Path(path)


def _file_fingerprint(path: Path) -> str:
    """The first 16 hex digits of a file's SHA-256."""
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()[:16]


def prior_identity(prior_dir: str | Path) -> dict[str, str]:
    """A prior folder's fingerprints: of its weights ("prior") and of its config.json ("prior_config"), so a
    run or a results table can tell when the prior it started from was replaced (a config-only change too)."""
    return {
        "prior": _file_fingerprint(Path(prior_dir) / WEIGHTS_FILE),
        "prior_config": _file_fingerprint(Path(prior_dir) / CONFIG_FILE),
    }


EVALUATION_FILE = "evaluation.json"  # the prior's measured frozen success per method and task, beside its weights
EVALUATION_FORMAT = "graft.prior_evaluation"
# 2: figures per method (each method acts with its own head, and anchors or not); 1 held rl-cp's alone.
EVALUATION_VERSION = 2


def read_prior_evaluation(prior_dir: str | Path, identity: dict[str, str] | None = None) -> dict | None:
    """The prior's evaluation.json ({"methods": {method: {task: figures}}, ...}, written by `graft eval-prior`);
    None when it has none, it is of another format or version, or it was measured on other weights or another
    config (its fingerprints differ from `identity`, the folder's `prior_identity` unless the caller already
    holds it: hashing the weights takes tens of milliseconds)."""
    path = Path(prior_dir) / EVALUATION_FILE
    if not path.is_file():
        return None
    record = json.loads(path.read_text())
    if record.get("format") != EVALUATION_FORMAT or record.get("version") != EVALUATION_VERSION:
        return None
    if any(record.get(key) != value for key, value in (identity or prior_identity(prior_dir)).items()):
        return None
    return record


def prior_frozen_success(
    prior_dir: str | Path, method: str, identity: dict[str, str] | None = None
) -> dict[str, float]:
    """Task -> the frozen success rate of `method`'s policy built from the prior, as its evaluation.json
    measured it; {} when there is no current evaluation of that method (`identity` as `read_prior_evaluation`)."""
    record = read_prior_evaluation(prior_dir, identity) or {}
    tasks = record.get("methods", {}).get(method, {})
    return {task: float(figures["success_rate"]) for task, figures in tasks.items()}


# ----- configs ---------------------------------------------------------------------------------------------
def model_config_to_dict(cfg: ModelConfig) -> dict:
    """JSON-able dict of a ModelConfig (tuples become lists)."""
    return json.loads(json.dumps(dataclasses.asdict(cfg)))


def _from_dict(cls: type, data: dict, where: str) -> object:
    if not isinstance(data, dict):
        raise ValueError(f"{where}: expected an object, got {type(data).__name__}")
    hints = typing.get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(data) - names)
    if unknown:
        raise ValueError(f"{where}: unknown fields {unknown} for {cls.__name__}")
    kwargs = {}
    for name, value in data.items():
        hint = hints[name]
        if dataclasses.is_dataclass(hint):
            kwargs[name] = _from_dict(hint, value, f"{where}.{name}")
        elif typing.get_origin(hint) is tuple:
            kwargs[name] = tuple(value)  # JSON has no tuples; the frozen configs hash them
        else:
            kwargs[name] = value
    return cls(**kwargs)  # fields absent from an older file keep their defaults


def model_config_from_dict(data: dict) -> ModelConfig:
    """Rebuild the nested frozen ModelConfig written by `model_config_to_dict`."""
    return typing.cast(ModelConfig, _from_dict(ModelConfig, data, "model"))


# ----- generic save / load ---------------------------------------------------------------------------------
def save_checkpoint(
    directory: str | Path,
    state: dict[str, Tensor],
    model_cfg: ModelConfig,
    kind: str,
    meta: dict | None = None,
    dtype: torch.dtype | None = None,
    drop_model_sections: tuple[str, ...] = (),
) -> Path:
    """Write `state` (cast to `dtype` when given) and the config, less its `drop_model_sections`; returns the
    folder.

    Both files are written under temporary names and renamed, so a crash never leaves a
    half-written checkpoint under the final names.
    """
    model_dict = model_config_to_dict(model_cfg)
    unknown = [name for name in drop_model_sections if name not in model_dict]
    if unknown:
        raise ValueError(f"no model config sections {unknown} to leave out; the sections are {sorted(model_dict)}")
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    tensors = {k: (v.detach().to(dtype) if dtype is not None else v.detach()).contiguous() for k, v in state.items()}
    dtype_name = str(next(iter(tensors.values())).dtype).removeprefix("torch.") if tensors else "float32"
    config = {
        "format": FORMAT_NAME,
        "version": FORMAT_VERSION,
        "kind": kind,
        "weights_dtype": dtype_name,
        "model": {k: v for k, v in model_dict.items() if k not in drop_model_sections},
        "meta": meta or {},
    }
    weights_tmp = directory / (WEIGHTS_FILE + ".tmp")
    config_tmp = directory / (CONFIG_FILE + ".tmp")
    save_file(tensors, str(weights_tmp), metadata={"format": FORMAT_NAME, "kind": kind})
    weights_tmp.chmod(0o644)  # safetensors creates files owner-only; checkpoints are shared artefacts
    config_tmp.write_text(json.dumps(config, indent=2, sort_keys=True) + "\n")
    weights_tmp.replace(directory / WEIGHTS_FILE)
    config_tmp.replace(directory / CONFIG_FILE)
    return directory


def read_config(directory: str | Path) -> dict:
    """The parsed config.json of a checkpoint folder, checked for format."""
    path = Path(directory) / CONFIG_FILE
    if not path.is_file():
        raise CheckpointError(path, "checkpoint config not found")
    try:
        config = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as err:
        raise CheckpointError(path, f"unreadable checkpoint config ({err})") from err
    if not isinstance(config, dict) or config.get("format") != FORMAT_NAME:
        raise CheckpointError(path, f"not a {FORMAT_NAME} config")
    if config.get("version") == 1:
        raise CheckpointError(
            path,
            "checkpoint version 1 was trained with an older action expert (state and time not added to "
            "the action tokens); retrain it, or use the code it was made with",
        )
    if config.get("version") != FORMAT_VERSION:
        raise CheckpointError(path, f"unsupported checkpoint version {config.get('version')!r}")
    return config


def read_checkpoint(directory: str | Path, kind: str | None = None) -> tuple[dict[str, Tensor], ModelConfig, dict]:
    """(state dict as stored, ModelConfig, full config dict) of a checkpoint folder, of `kind` if given."""
    config = read_config(directory)
    config_path = Path(directory) / CONFIG_FILE
    if kind is not None and config.get("kind") != kind:
        raise CheckpointError(config_path, f"expected a {kind!r} checkpoint, got {config.get('kind')!r}")
    try:
        model_cfg = model_config_from_dict(config["model"])
    except (KeyError, TypeError, ValueError) as err:
        raise CheckpointError(config_path, f"bad model config ({err})") from err
    weights_path = Path(directory) / WEIGHTS_FILE
    if not weights_path.is_file():
        raise CheckpointError(weights_path, "checkpoint weights not found")
    try:
        state = load_file(str(weights_path))
    except (SafetensorError, OSError, ValueError) as err:
        raise CheckpointError(weights_path, f"corrupt or unreadable weights ({err})") from err
    return state, model_cfg, config


def external_backbone(cfg: ModelConfig) -> bool:
    """Whether the prefix is a pretrained backbone loaded from its own folder, whose weights checkpoints
    leave out (the embedded prefix is trained here and stored)."""
    return cfg.prefix.backbone != "embedded"


def stored_state(module: nn.Module) -> dict[str, Tensor]:
    """What a checkpoint of `module` (a PriorModel or GraftPolicy) holds: its state dict, less the prefix's
    weights when the prefix is an external backbone."""
    state = module.state_dict()
    if external_backbone(module.cfg):
        state = {k: v for k, v in state.items() if not k.startswith("prefix.")}
    return state


def with_backbone_path(cfg: ModelConfig, backbone_path: str | Path | None) -> ModelConfig:
    """`cfg` with its external backbone found in `backbone_path` (None or "": where the config says)."""
    if not backbone_path:
        return cfg
    if not external_backbone(cfg):
        raise ValueError(
            f"this model's prefix is the embedded one, trained into its checkpoint; {backbone_path} "
            "would not be used (pretrain a prior on a backbone with graft pretrain --backbone paligemma)"
        )
    return dataclasses.replace(cfg, prefix=dataclasses.replace(cfg.prefix, backbone_path=str(backbone_path)))


def load_state_checked(module: nn.Module, state: dict[str, Tensor], path: str | Path) -> None:
    """Load `state` into `module` (cast to its dtype), listing missing, unexpected and mis-shaped tensors.
    An external backbone's weights are the module's own (`stored_state`), not looked for in `state`."""
    own = stored_state(module)
    missing = sorted(set(own) - set(state))
    unexpected = sorted(set(state) - set(own))
    mismatched = [
        f"{k} {tuple(state[k].shape)} vs {tuple(v.shape)}"
        for k, v in own.items()
        if k in state and state[k].shape != v.shape
    ]
    if missing or unexpected or mismatched:
        parts = []
        if missing:
            parts.append(f"missing {len(missing)} tensors (e.g. {missing[:3]})")
        if unexpected:
            parts.append(f"unexpected {len(unexpected)} tensors (e.g. {unexpected[:3]})")
        if mismatched:
            parts.append(f"shape mismatch (checkpoint vs model) {mismatched[:3]}")
        raise CheckpointError(path, "weights do not fit the model: " + "; ".join(parts))
    module.load_state_dict({k: v.to(own[k].dtype) for k, v in state.items()}, strict=not external_backbone(module.cfg))


# ----- the prior -------------------------------------------------------------------------------------------
class PriorModel(nn.Module):
    """Everything pretraining produces: prefix, anchors, and both heads, each with its own expert."""

    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        self.cfg = cfg
        self.prefix = build_prefix(cfg.prefix)  # the embedded prefix, or a backbone from its folder (frozen)
        self.anchors = ViewAnchors(cfg.anchors, self.prefix.views, self.prefix.width, cfg.expert.width)
        flow_cfg = dataclasses.replace(cfg.expert, head="flow")
        cm_cfg = dataclasses.replace(cfg.expert, head="consistency")
        self.flow_head = FlowMatchingHead(flow_cfg, ActionExpert(flow_cfg, self.prefix, with_lookahead=True))
        self.consistency_head = ConsistencyHead(cm_cfg, ActionExpert(cm_cfg, self.prefix, with_lookahead=True))


def prior_config(model_cfg: ModelConfig) -> ModelConfig:
    """The config a prior is stored with: anchors on (the prior always holds them)."""
    return dataclasses.replace(model_cfg, anchors=dataclasses.replace(model_cfg.anchors, enabled=True))


def save_prior(
    directory: str | Path, prior: PriorModel, meta: dict | None = None, dtype: torch.dtype | None = None
) -> Path:
    """Write a prior checkpoint; `dtype=torch.bfloat16` halves the shipped file."""
    return save_checkpoint(directory, stored_state(prior), prior_config(prior.cfg), PRIOR_KIND, meta, dtype)


def load_prior(directory: str | Path = DEFAULT_PRIOR_DIR, backbone_path: str | Path | None = None) -> PriorModel:
    """The PriorModel of a prior checkpoint, weights in float32 (an external backbone from its folder, or
    from `backbone_path`)."""
    state, model_cfg, _ = read_checkpoint(directory, kind=PRIOR_KIND)
    prior = PriorModel(with_backbone_path(model_cfg, backbone_path))
    load_state_checked(prior, state, Path(directory) / WEIGHTS_FILE)
    return prior


def method_model_config(prior_cfg: ModelConfig, method: str) -> ModelConfig:
    """The method's model config with the prior's prefix, expert and anchor widths."""
    preset = method_config(method).model
    return dataclasses.replace(
        preset,
        prefix=prior_cfg.prefix,
        expert=dataclasses.replace(prior_cfg.expert, head=preset.expert.head),
        anchors=dataclasses.replace(prior_cfg.anchors, enabled=preset.anchors.enabled),
    )


def policy_state_from_prior(prior_state: dict[str, Tensor], cfg: ModelConfig) -> dict[str, Tensor]:
    """Rename a prior's tensors to a GraftPolicy's: the method's head becomes `head.*`; the lookahead
    MLP, which only pretraining uses, stays behind."""
    head_prefix = "flow_head." if cfg.expert.head == "flow" else "consistency_head."
    state = {}
    for name, tensor in prior_state.items():
        if ".expert.lookahead_out." in name:
            continue
        if name.startswith("prefix."):
            state[name] = tensor
        elif name.startswith("anchors.") and cfg.anchors.enabled:
            state[name] = tensor
        elif name.startswith(head_prefix):
            state["head." + name.removeprefix(head_prefix)] = tensor
    return state


def policy_from_prior(
    prior_dir: str | Path = DEFAULT_PRIOR_DIR, method: str = "graft", backbone_path: str | Path | None = None
) -> GraftPolicy:
    """The method's GraftPolicy initialised from the prior (prefix frozen, as adaptation needs); an external
    backbone is loaded from its folder, or from `backbone_path`."""
    state, prior_cfg, _ = read_checkpoint(prior_dir, kind=PRIOR_KIND)
    cfg = method_model_config(with_backbone_path(prior_cfg, backbone_path), method)
    policy = GraftPolicy(cfg)
    load_state_checked(policy, policy_state_from_prior(state, cfg), Path(prior_dir) / WEIGHTS_FILE)
    return policy
