"""Pretraining the prior: behaviour cloning of both heads, the anchors and the prefix on demonstrations.

Objective per batch (all terms backpropagate into the prefix, which is trained here and frozen only
during adaptation):

    L = lambda_flow * L_FM(flow head) + lambda_consistency * L_CT(consistency head)
        + lambda_bc * || f(sigma_max w, sigma_max) - a ||^2   (one-step consistency sample)
        + lambda_lookahead * sum over both experts || lookahead(keypoints, state) - d ||^2   (optional)
        + lambda_layout * mean over both experts || layout(keypoints, state) - offsets ||^2   (optional)

How each head is initialised for the four methods:
- the flow head (rl-fm) learns flow matching without anchor tokens, as rl-fm runs without anchors;
- the consistency head (rl-cp, graft-union, graft) sees the anchor tokens on a random half of the
  batches (anchor-token dropout, `anchor_prob`), so the same weights act with anchors (graft,
  graft-union) and without them (rl-cp). The anchors module learns only through that head: it is
  not grounded here; proposal supervision is the adaptation phase's job.

Data: scripted demonstrations of every task, recorded by the CLI (graft_core never imports sim)
with objects randomised only within +-20 mm, while adaptation and evaluation randomise within
+-30 mm (the paper's protocol): the outer band needs corrections the prior has only extrapolated, so
its success there lands below the expert's, which leaves online adaptation room to show.
docs/pretraining.md gives the command and seed of the shipped prior.

Reading the layout: behaviour cloning alone learns the tasks' mean trajectories from the state and
not where the objects are (the layout decides only the reach, the first steps of each episode). With
`ExpertConfig.keypoints` and `lambda_lookahead`, both experts' soft-argmax keypoints also predict
where the TCP will be in the plane 10/20/30 steps ahead, which the layout decides on every window
(`graft bench fit`'s layout gain, docs/pretraining.md).

Augmentation: a random shift of up to `shift_pixels` per view (DrQ-style pad-and-crop), cheap and
known to help behaviour cloning from pixels generalise over small object displacements.

Resume: every `checkpoint_every` steps the model (float32), optimizer, step count and the random
generator go to `<out>/checkpoints/step_NNNNNNN/`; `pretrain` continues from the latest one found
there, so an interrupted run ends with the same weights as an uninterrupted one.
"""

from __future__ import annotations

import dataclasses
import json
import math
import shutil
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import torch
from torch import Tensor

from graft_core.checkpoint import (
    PRIOR_KIND,
    WEIGHTS_FILE,
    CheckpointError,
    PriorModel,
    load_state_checked,
    model_config_from_dict,
    model_config_to_dict,
    prior_config,
    prior_identity,
    read_checkpoint,
    save_prior,
)
from graft_core.config import ModelConfig
from graft_core.demos import DemoDataset, demo_dataset
from graft_core.layout_probe import LayoutProbe
from graft_core.model.action_expert import ActionExpert
from graft_core.model.prefix import register_task_instructions
from graft_core.precision import bf16_autocast_is_fast
from graft_core.types import EpisodeRecord, ObsBatch

CHECKPOINTS_DIR = "checkpoints"
PRIOR_DIR = "prior"
TRAIN_STATE_FILE = "train_state.pt"


@dataclass(frozen=True)
class PretrainConfig:
    """Behaviour-cloning pretraining of the prior."""

    steps: int = 4500  # about 0.5 s each on two idle CPU cores at batch 32: ~40 min (docs/pretraining.md)
    batch_size: int = 32
    lr: float = 3e-4  # peak AdamW learning rate
    warmup_steps: int = 200  # linear warm-up, then cosine decay to min_lr_ratio * lr
    min_lr_ratio: float = 0.1
    weight_decay: float = 1e-4
    grad_clip: float = 1.0
    lambda_flow: float = 1.0  # flow-matching loss of the flow head
    # Consistency training shares the consistency head's expert with the BC term and, weighted 1, its
    # large gradients slowed the BC fit about threefold (`graft bench fit`, docs/pretraining.md).
    lambda_consistency: float = 0.01  # consistency-training loss of the consistency head
    lambda_bc: float = 1.0  # MSE of the one-step consistency sample to the demonstrated chunk
    # Weight of the lookahead objective: both experts' keypoints (ExpertConfig.keypoints) predict where
    # the TCP will be in the plane ExpertConfig.lookahead_steps ahead, MSE in standardised units. The
    # layout decides that on every window, while the actions show it only on the reach (0: off).
    lambda_lookahead: float = 0.0
    # Weight of the layout objective (graft_core.layout_probe): both experts' keypoints also predict the
    # planar offsets the episode gave its object groups, on every frame; needs keypoints and demonstrations
    # that record their layout (0: off).
    lambda_layout: float = 0.0
    anchor_prob: float = 0.5  # share of batches on which the consistency head sees anchor tokens
    shift_pixels: int = 4  # random shift augmentation per view, pixels (0: none)
    # Clone the expert's noiseless action at each state (EpisodeRecord.expert_actions, DART) instead of
    # the executed noisy one; every demonstration must then carry those labels (`graft pretrain` turns
    # it on: its scripted demonstrations do).
    expert_labels: bool = False
    # Standardise the state with statistics fitted to the demonstrations (graft_core.model.state_norm);
    # off, the experts read the raw state (identity statistics).
    fit_state_norm: bool = True
    checkpoint_every: int = 1500  # steps between resumable checkpoints (~13 minutes of work)
    keep_checkpoints: int = 3  # older checkpoints are deleted
    # bf16 autocast for the prefix, most of the compute (15-20 % faster on a CPU with bf16 matrix units;
    # skipped on a CPU without them, where it is ~100x slower: graft_core.precision);
    # anchors and heads run in float32: consistency training compares nearby outputs bf16 would blur.
    bf16_prefix: bool = True
    seed: int = 0
    num_threads: int = 2  # torch threads (the machine has two cores)


@dataclass
class PretrainResult:
    prior: PriorModel
    prior_dir: Path
    steps: int
    resumed_from: int  # step the run continued from (0: fresh)
    losses: list[float]  # total loss of each step run in this call
    seconds: float


ProgressFn = Callable[[int, dict[str, float]], None]


def random_shift(images: Tensor, pad: int, generator: torch.Generator) -> Tensor:
    """(B, H, W, 3) uint8 -> the same shape, each image shifted by up to `pad` pixels (edges replicated).

    A gather with clamped indices is the pad-and-crop of DrQ without leaving uint8.
    """
    if pad <= 0:
        return images
    b, h, w, _ = images.shape
    shifts = torch.randint(-pad, pad + 1, (b, 2), generator=generator)  # (B, 2) rows, columns
    rows = (torch.arange(h)[None] + shifts[:, :1]).clamp(0, h - 1)  # (B, H)
    cols = (torch.arange(w)[None] + shifts[:, 1:]).clamp(0, w - 1)  # (B, W)
    batch = torch.arange(b)[:, None, None]  # (B, 1, 1)
    return images[batch, rows[:, :, None], cols[:, None, :]]  # (B, H, W, 3)


def augment(obs: ObsBatch, pad: int, generator: torch.Generator) -> ObsBatch:
    """Shift every view independently: the wrist and side cameras move independently on a real rig."""
    images = {v: random_shift(x, pad, generator) for v, x in obs.images.items()}
    return dataclasses.replace(obs, images=images)


def bc_losses(
    prior: PriorModel,
    obs: ObsBatch,
    chunks: Tensor,
    use_anchors: bool,
    cfg: PretrainConfig,
    generator: torch.Generator,
    lookahead: Tensor | None = None,
    layout: tuple[LayoutProbe, Tensor, Tensor] | None = None,
) -> tuple[Tensor, dict[str, float]]:
    """The pretraining objective of one batch; chunks (B, H, A), lookahead (B, S_l, 2) standardised
    (needed when cfg.lambda_lookahead > 0), layout (the probe, targets (B, G, 2) standardised, mask (B, G);
    needed when cfg.lambda_layout > 0). The prefix runs with gradients."""
    with torch.autocast("cpu", dtype=torch.bfloat16, enabled=cfg.bf16_prefix and bf16_autocast_is_fast("cpu")):
        prefix = prior.prefix(obs)
    prefix = prefix.to(torch.float32)
    anchor_tokens = prior.anchors(prefix.view_tokens, prefix.context).tokens if use_anchors else None
    flow, flow_info = prior.flow_head.generative_loss(prefix, obs.state, None, chunks, generator)
    consistency, cm_info = prior.consistency_head.generative_loss(prefix, obs.state, anchor_tokens, chunks, generator)
    sample = prior.consistency_head.sample(prefix, obs.state, anchor_tokens, generator)
    bc = (sample.raw - chunks).pow(2).mean()  # raw, not clamped: no gradient lost at the bounds
    loss = cfg.lambda_flow * flow + cfg.lambda_consistency * consistency + cfg.lambda_bc * bc
    info = {"loss": float(loss.detach()), "bc": float(bc.detach()), **flow_info, **cm_info}
    if cfg.lambda_lookahead > 0:
        if lookahead is None:
            raise ValueError("the lookahead objective needs the windows' lookahead targets")
        ahead = sum(
            (head.expert.lookahead(prefix, obs.state) - lookahead).pow(2).mean()
            for head in (prior.flow_head, prior.consistency_head)
        )
        loss = loss + cfg.lambda_lookahead * ahead
        info.update(loss=float(loss.detach()), lookahead=float(ahead.detach()) / 2)
    if cfg.lambda_layout > 0:
        if layout is None:
            raise ValueError("the layout objective needs the layout probe and the windows' layouts")
        probe, target, mask = layout
        placed = probe.loss(_experts(prior), prefix, obs.state, target, mask)
        loss = loss + cfg.lambda_layout * placed
        info.update(loss=float(loss.detach()), layout=float(placed.detach()))
    return loss, info


def _experts(prior: PriorModel) -> dict[str, ActionExpert]:
    return {"flow": prior.flow_head.expert, "consistency": prior.consistency_head.expert}


def train_step(
    prior: PriorModel,
    optimizer: torch.optim.Optimizer,
    dataset: DemoDataset,
    step: int,
    cfg: PretrainConfig,
    generator: torch.Generator,
    probe: LayoutProbe | None = None,
) -> dict[str, float]:
    """One optimizer step on a random batch of `dataset` (learning rate of `step`), the layout `probe`'s
    weights with the prior's when the layout objective is on; returns its losses."""
    for group in optimizer.param_groups:
        group["lr"] = learning_rate(step, cfg)
    windows = torch.randint(0, dataset.num_windows, (cfg.batch_size,), generator=generator)  # (B,)
    obs, chunks = dataset.batch(windows)
    obs = augment(obs, cfg.shift_pixels, generator)
    use_anchors = bool(torch.rand((), generator=generator) < cfg.anchor_prob)
    lookahead = None
    if cfg.lambda_lookahead > 0:
        if dataset.lookahead is None:
            raise ValueError("the lookahead objective needs a dataset built with lookahead_steps")
        lookahead = dataset.lookahead[windows] / dataset.lookahead_scale  # (B, S_l, 2)
    layout = None
    if cfg.lambda_layout > 0:
        if dataset.layout is None or probe is None:
            raise ValueError("the layout objective needs a dataset built with layouts and a layout probe")
        layout = (probe, dataset.layout[windows] / dataset.layout_scale, dataset.layout_mask[windows])
    loss, info = bc_losses(prior, obs, chunks, use_anchors, cfg, generator, lookahead, layout)
    if not torch.isfinite(loss):
        raise FloatingPointError(f"pretraining loss is {float(loss)} at step {step}: {info}")
    optimizer.zero_grad(set_to_none=True)
    loss.backward()
    parameters = [*prior.parameters(), *(probe.parameters() if probe is not None else ())]
    info["grad_norm"] = float(torch.nn.utils.clip_grad_norm_(parameters, cfg.grad_clip))
    info["lr"] = optimizer.param_groups[0]["lr"]
    optimizer.step()
    return info


def fresh_prior(
    model_cfg: ModelConfig, cfg: PretrainConfig, dataset: DemoDataset
) -> tuple[PriorModel, torch.optim.Optimizer, torch.Generator]:
    """A newly initialised prior (seeded, in train mode, state statistics fitted to `dataset` when the
    config asks), its AdamW optimizer, and the generator of batches, augmentation, noise and dropout."""
    torch.manual_seed(cfg.seed)  # the initial weights
    prior = PriorModel(model_cfg)
    prior.train()
    if cfg.fit_state_norm:
        for head in (prior.flow_head, prior.consistency_head):
            head.expert.state_norm.fit(dataset.states)  # (W, 8): a resumed run loads the same values
    optimizer = torch.optim.AdamW(prior.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    return prior, optimizer, torch.Generator().manual_seed(cfg.seed)


def _load_init(prior: PriorModel, init: str | Path, model_cfg: ModelConfig) -> None:
    """Overwrite a fresh prior's weights (state statistics included) with those of the prior in `init`."""
    state, init_cfg, _ = read_checkpoint(init, kind=PRIOR_KIND)
    if prior_config(init_cfg) != model_cfg:
        raise CheckpointError(
            Path(init), "its model config differs from this run's; start from a prior made with the same model flags"
        )
    load_state_checked(prior, state, Path(init) / WEIGHTS_FILE)


def learning_rate(step: int, cfg: PretrainConfig) -> float:
    """Linear warm-up over warmup_steps, then cosine decay to min_lr_ratio * lr at cfg.steps."""
    if step < cfg.warmup_steps:
        return cfg.lr * (step + 1) / cfg.warmup_steps
    progress = min(1.0, (step - cfg.warmup_steps) / max(1, cfg.steps - cfg.warmup_steps))
    return cfg.lr * (cfg.min_lr_ratio + (1 - cfg.min_lr_ratio) * 0.5 * (1 + math.cos(math.pi * progress)))


def checkpoint_dirs(out_dir: str | Path) -> list[Path]:
    """Finished resumable checkpoints under out_dir, oldest first."""
    root = Path(out_dir) / CHECKPOINTS_DIR
    if not root.is_dir():
        return []
    dirs = [p for p in root.iterdir() if p.is_dir() and p.name.startswith("step_") and p.name[5:].isdigit()]
    return sorted(dirs, key=lambda p: int(p.name[5:]))


def _save_resumable(
    out_dir: Path,
    prior: PriorModel,
    optimizer: torch.optim.Optimizer,
    generator: torch.Generator,
    step: int,
    loss: float,
    run_meta: dict,
    keep: int,
    probe: LayoutProbe | None = None,
) -> Path:
    root = out_dir / CHECKPOINTS_DIR
    final = root / f"step_{step:07d}"
    staging = root / f"step_{step:07d}.tmp"
    shutil.rmtree(staging, ignore_errors=True)
    save_prior(staging, prior, {**run_meta, "step": step, "loss": loss})
    train_state = {"step": step, "optimizer": optimizer.state_dict(), "generator": generator.get_state()}
    if probe is not None:  # pretraining-only: not part of the prior
        train_state["layout_probe"] = probe.state_dict()
    torch.save(train_state, staging / TRAIN_STATE_FILE)
    shutil.rmtree(final, ignore_errors=True)
    staging.rename(final)  # a killed run leaves only *.tmp, which checkpoint_dirs ignores
    for old in checkpoint_dirs(out_dir)[:-keep]:
        shutil.rmtree(old, ignore_errors=True)
    return final


def _with_defaults(meta: dict) -> dict:
    """A checkpoint's settings with the fields its (older) version did not have at their defaults, which
    are what it ran with; settings this version does not know are left as saved, so they differ."""
    meta = dict(meta)
    try:
        meta["pretrain"] = dataclasses.asdict(PretrainConfig(**meta["pretrain"]))
        meta["model"] = model_config_to_dict(model_config_from_dict(meta["model"]))
    except (KeyError, TypeError, ValueError):
        return meta
    return json.loads(json.dumps(meta))  # as the run's own settings read back from JSON


def _resume(
    directory: Path,
    prior: PriorModel,
    optimizer: torch.optim.Optimizer,
    generator: torch.Generator,
    run_meta: dict,
    probe: LayoutProbe | None = None,
) -> tuple[int, float | None]:
    """Restore weights, optimizer, generator (and the layout probe); returns the step and the loss it was
    saved at."""
    state, _, config = read_checkpoint(directory)
    saved = _with_defaults(config.get("meta", {}))
    for key in ("pretrain", "model", "data", "init", "expert_from"):
        if saved.get(key) != run_meta.get(key):
            raise CheckpointError(
                directory,
                f"cannot resume: its {key} settings differ from this run's "
                f"({saved.get(key)} vs {run_meta[key]}); use a new output folder",
            )
    load_state_checked(prior, state, directory)
    path = directory / TRAIN_STATE_FILE
    try:
        train_state = torch.load(path, weights_only=True)
        optimizer.load_state_dict(train_state["optimizer"])
        generator.set_state(train_state["generator"])
        if probe is not None:
            probe.load_state_dict(train_state["layout_probe"])
    except (OSError, RuntimeError, KeyError, ValueError) as err:
        raise CheckpointError(path, f"unreadable training state ({err})") from err
    return int(train_state["step"]), saved.get("loss")


def data_summary(records: Sequence[EpisodeRecord], dataset: DemoDataset) -> dict:
    """What the prior was trained on, stored in its meta (and compared on resume)."""
    tasks: dict[str, int] = {}
    for record in records:
        task = str(record.info.get("task", "unknown"))
        tasks[task] = tasks.get(task, 0) + 1
    return {"episodes": len(records), "windows": dataset.num_windows, "episodes_per_task": tasks}


def pretrain(
    records: Sequence[EpisodeRecord],
    model_cfg: ModelConfig,
    cfg: PretrainConfig,
    out_dir: str | Path,
    meta: dict | None = None,
    progress: ProgressFn | None = None,
    init: str | Path | None = None,
    expert_from: str | Path | None = None,
) -> PretrainResult:
    """Train a prior on demonstration `records` (resuming from out_dir's latest checkpoint) and write it
    to `<out_dir>/prior/` in float32. `meta` (command, data description) is stored with it; `progress`
    is called after every step with the step count and that step's losses. `init` names a prior folder
    to start from instead of fresh weights (per-task fine-tuning of a shared prior): its model config must
    equal `model_cfg`, and its state statistics are kept, since its weights were trained on them.
    `expert_from` names a pi0 checkpoint whose action expert starts both heads' experts (built in its form:
    ExpertConfig.layer_style "gemma" at its widths); their input and output projections start fresh."""
    started = time.perf_counter()
    out_dir = Path(out_dir)
    for weight, name in ((cfg.lambda_lookahead, "lookahead"), (cfg.lambda_layout, "layout")):
        if weight > 0 and model_cfg.expert.keypoints < 1:
            raise ValueError(f"the {name} objective needs keypoints (ExpertConfig.keypoints > 0)")
    torch.set_num_threads(cfg.num_threads)
    model_cfg = prior_config(model_cfg)
    dataset = demo_dataset(
        records,
        model_cfg.prefix,
        model_cfg.expert.horizon,
        cfg.expert_labels,
        model_cfg.expert.lookahead_steps,
        layout=cfg.lambda_layout > 0,
    )
    run_meta = {
        **(meta or {}),
        "pretrain": dataclasses.asdict(cfg),
        "model": dataclasses.asdict(model_cfg),
        "data": data_summary(records, dataset),
    }
    if init is not None:
        run_meta["init"] = {"dir": str(init), **prior_identity(init)}
    if expert_from is not None:
        run_meta["expert_from"] = str(expert_from)
    run_meta = json.loads(json.dumps(run_meta))  # as it reads back from the JSON on resume

    prior, optimizer, generator = fresh_prior(model_cfg, cfg, dataset)
    probe = None
    if cfg.lambda_layout > 0:  # seeded by fresh_prior's manual_seed, after the prior's weights
        probe = LayoutProbe(_experts(prior), groups=int(dataset.layout.shape[1]))
        optimizer.add_param_group({"params": list(probe.parameters())})
    if init is not None:
        _load_init(prior, init, model_cfg)
    if expert_from is not None:
        from graft_core.model.pi0_weights import load_pi0_expert_into, read_pi0_expert_state

        state = read_pi0_expert_state(expert_from)
        for head in (prior.flow_head, prior.consistency_head):
            load_pi0_expert_into(head.expert, state, source=str(expert_from))
    register_task_instructions(prior.prefix, [r.observations[0]["instruction"] for r in records if r.observations])
    step, last_loss = 0, None
    existing = checkpoint_dirs(out_dir)
    if existing:
        step, last_loss = _resume(existing[-1], prior, optimizer, generator, run_meta, probe)
    resumed_from = step

    losses: list[float] = []
    while step < cfg.steps:
        info = train_step(prior, optimizer, dataset, step, cfg, generator, probe)
        step += 1
        losses.append(info["loss"])
        last_loss = info["loss"]
        if progress is not None:
            progress(step, info)
        if step % cfg.checkpoint_every == 0 or step == cfg.steps:
            _save_resumable(
                out_dir, prior, optimizer, generator, step, last_loss, run_meta, cfg.keep_checkpoints, probe
            )

    prior.eval()
    seconds = time.perf_counter() - started
    final_meta = {**run_meta, "steps": step, "final_loss": last_loss}
    prior_dir = save_prior(out_dir / PRIOR_DIR, prior, final_meta)
    return PretrainResult(prior, prior_dir, step, resumed_from, losses, seconds)
