"""How fast pretraining fits the demonstrations: held-out error of the one-step consistency sample.

Each variant trains a fresh prior from the same seed on the same training episodes with the
pretraining step (`graft_core.pretrain.train_step`) and, every `eval_every` steps, scores the
consistency head's one-step sample (what rl-cp executes) against the demonstrated chunks of the
held-out episodes: mean squared error over the chunk, and RMS error of x, y, z and the gripper.
The variants are what decided the pretraining recipe: state and time added to every action token or
only as their own tokens, the weight of consistency training against the behaviour-cloning term; and
those it measured since: the action experts' width, the random-shift augmentation, and hiding the TCP's
planar position from the experts, the pooled prefix context added to the state token, the learning rate.

Beside the error, the **layout gain** asks whether the clone reads the images at all: at an episode's
first step the state is the same in every episode and only the objects' layout differs, so across
episodes the demonstrated first chunks differ by the layout alone. The gain is the least-squares slope
of the predicted first chunks' planar (x, y) actions on the demonstrated ones, both centred over the
episodes: 1 when the clone moves as the layout asks, 0 when it makes the same first move whatever the
layout. It is scored on the held-out episodes and on as many training episodes (fit against
generalisation).
Dimension legend: W held-out windows, E episodes, H horizon, A action dim.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch

from graft_core.checkpoint import PriorModel, prior_config
from graft_core.config import ModelConfig
from graft_core.demos import DemoDataset, demo_dataset, frames_dataset
from graft_core.pretrain import PretrainConfig, fresh_prior, train_step
from graft_core.types import EpisodeRecord

REPORTED_DIMS = {"x": 0, "y": 1, "z": 2, "gripper": 6}


@dataclass(frozen=True)
class FitVariant:
    name: str
    fuse_conditioning: bool
    lambda_consistency: float
    lambda_flow: float = 1.0
    expert_scale: int = 1  # both heads' action experts this many times as wide (token and MLP width)
    shift_pixels: int = 4  # random-shift augmentation per view
    hide_tcp_xy: bool = False  # the experts do not see the TCP's planar position
    fuse_context: bool = False  # the pooled prefix context is added to the experts' state token
    keypoints: int = 0  # soft-argmax keypoints per view added to the experts' state token
    lambda_lookahead: float = 0.0  # weight of the keypoints' lookahead objective
    lr: float = PretrainConfig.lr


VARIANTS = (
    FitVariant("state/time as tokens only, CT weight 1", fuse_conditioning=False, lambda_consistency=1.0),
    FitVariant("state/time added to action tokens, CT weight 1", fuse_conditioning=True, lambda_consistency=1.0),
    FitVariant("state/time added to action tokens, CT weight 0.01", fuse_conditioning=True, lambda_consistency=0.01),
    FitVariant("state/time added, BC term only", fuse_conditioning=True, lambda_consistency=0.0, lambda_flow=0.0),
    FitVariant(
        "action experts twice as wide, CT weight 0.01", fuse_conditioning=True, lambda_consistency=0.01, expert_scale=2
    ),
    FitVariant(
        "no random-shift augmentation, CT weight 0.01", fuse_conditioning=True, lambda_consistency=0.01, shift_pixels=0
    ),
    FitVariant(
        "TCP's planar position hidden from the experts, CT weight 0.01",
        fuse_conditioning=True,
        lambda_consistency=0.01,
        hide_tcp_xy=True,
    ),
    FitVariant(
        "pooled prefix context added to the state token, CT weight 0.01",
        fuse_conditioning=True,
        lambda_consistency=0.01,
        fuse_context=True,
    ),
    FitVariant(
        "8 soft-argmax keypoints per view added to the state token, CT weight 0.01",
        fuse_conditioning=True,
        lambda_consistency=0.01,
        keypoints=8,
    ),
    FitVariant("learning rate 1e-3, CT weight 0.01", fuse_conditioning=True, lambda_consistency=0.01, lr=1e-3),
    FitVariant(
        "8 keypoints per view, no random shift, learning rate 1e-3, CT weight 0.01",
        fuse_conditioning=True,
        lambda_consistency=0.01,
        keypoints=8,
        shift_pixels=0,
        lr=1e-3,
    ),
    FitVariant(
        "8 keypoints per view with the lookahead objective, no random shift, learning rate 1e-3, CT weight 0.01",
        fuse_conditioning=True,
        lambda_consistency=0.01,
        keypoints=8,
        shift_pixels=0,
        lr=1e-3,
        lambda_lookahead=1.0,
    ),
)


def select_variants(numbers: Sequence[int] | None) -> tuple[FitVariant, ...]:
    """The variants numbered `numbers` (1-based, as `graft bench fit --variants` takes them); all when None."""
    if numbers is None:
        return VARIANTS
    bad = [n for n in numbers if not 1 <= n <= len(VARIANTS)]
    if bad:
        raise ValueError(f"no fit variant {bad}: choose from 1-{len(VARIANTS)}")
    return tuple(VARIANTS[n - 1] for n in numbers)


def held_out_error(prior: PriorModel, held: DemoDataset, windows: torch.Tensor) -> dict[str, float]:
    """MSE and per-dimension RMS of the one-step consistency sample on held-out `windows` (W,)."""
    prior.eval()
    with torch.no_grad():
        obs, chunks = held.batch(windows)
        sample = prior.consistency_head.sample(prior.prefix(obs), obs.state, None, torch.Generator().manual_seed(0))
        error = (sample.raw - chunks).pow(2)  # (W, H, A)
    prior.train()
    rms = error.mean((0, 1)).sqrt()  # (A,)
    return {"mse": float(error.mean()), **{k: float(rms[i]) for k, i in REPORTED_DIMS.items()}}


def first_windows(records: Sequence[EpisodeRecord], model_cfg: ModelConfig) -> DemoDataset:
    """The first window of each episode (E rows): its first observation and the expert's first H actions."""
    horizon = model_cfg.expert.horizon
    labels = [np.asarray(r.expert_actions[:horizon], dtype=np.float32) for r in records]
    if any(len(chunk) < horizon for chunk in labels):
        raise ValueError(f"every episode needs at least {horizon} expert actions for the layout gain")
    frames = [(r.episode_id, r.observations[0]) for r in records]
    return frames_dataset(frames, labels, model_cfg.prefix, len(records))  # chunks (E, H, A)


def layout_gain(prior: PriorModel, firsts: DemoDataset) -> float:
    """Slope of the predicted first chunks' planar actions on the demonstrated ones, across episodes."""
    prior.eval()
    with torch.no_grad():
        obs, chunks = firsts.batch(torch.arange(firsts.num_windows))
        sample = prior.consistency_head.sample(prior.prefix(obs), obs.state, None, torch.Generator().manual_seed(0))
    prior.train()
    shown = chunks[..., :2].flatten(1)  # (E, H * 2)
    made = sample.raw[..., :2].flatten(1)
    shown, made = shown - shown.mean(0), made - made.mean(0)
    return float((shown * made).sum() / shown.pow(2).sum().clamp_min(1e-12))


def run_fit_benchmark(
    train_records: Sequence[EpisodeRecord],
    held_records: Sequence[EpisodeRecord],
    steps: int,
    eval_every: int,
    variants: Sequence[FitVariant] = VARIANTS,
    max_eval_windows: int = 256,
    seed: int = 0,
    num_threads: int = 2,
    model_cfg: ModelConfig | None = None,
    expert_labels: bool = True,
) -> list[dict]:
    """One row per (variant, evaluation step): held-out errors, train BC term, layout gains, seconds per step.

    `expert_labels`: clone the expert's noiseless actions, as `graft pretrain` does, when every episode
    carries them (the layout gain needs them); otherwise the executed ones."""
    torch.set_num_threads(num_threads)
    base_model = prior_config(model_cfg or ModelConfig())
    labels = expert_labels and all(r.expert_actions is not None for r in (*train_records, *held_records))
    steps_ahead = base_model.expert.lookahead_steps
    train = demo_dataset(train_records, base_model.prefix, base_model.expert.horizon, labels, steps_ahead)
    held = demo_dataset(held_records, base_model.prefix, base_model.expert.horizon, labels)
    firsts = (
        {
            "held": first_windows(held_records, base_model),
            "train": first_windows(train_records[: len(held_records)], base_model),
        }
        if labels
        else {}
    )
    order = torch.randperm(held.num_windows, generator=torch.Generator().manual_seed(seed + 1))
    windows = order[:max_eval_windows]
    rows = []
    for variant in variants:
        expert = dataclasses.replace(
            base_model.expert,
            fuse_conditioning=variant.fuse_conditioning,
            width=base_model.expert.width * variant.expert_scale,
            mlp_width=base_model.expert.mlp_width * variant.expert_scale,
            hide_tcp_xy=variant.hide_tcp_xy,
            fuse_context=variant.fuse_context,
            keypoints=variant.keypoints,
        )
        variant_cfg = dataclasses.replace(base_model, expert=expert)
        cfg = PretrainConfig(
            steps=steps,
            warmup_steps=max(1, steps // 5),
            lambda_consistency=variant.lambda_consistency,
            lambda_flow=variant.lambda_flow,
            shift_pixels=variant.shift_pixels,
            lr=variant.lr,
            lambda_lookahead=variant.lambda_lookahead,
            expert_labels=labels,
            seed=seed,
            num_threads=num_threads,
        )
        prior, optimizer, generator = fresh_prior(variant_cfg, cfg, train)  # state statistics fitted
        started, bc = time.perf_counter(), []
        for step in range(steps):
            bc.append(train_step(prior, optimizer, train, step, cfg, generator)["bc"])
            if (step + 1) % eval_every == 0 or step + 1 == steps:
                seconds = (time.perf_counter() - started) / (step + 1)
                recent = bc[-eval_every:]
                rows.append(
                    {
                        "variant": variant.name,
                        "step": step + 1,
                        "train_bc": sum(recent) / len(recent),
                        **{f"held_{k}": v for k, v in held_out_error(prior, held, windows).items()},
                        **{f"gain_{name}": layout_gain(prior, data) for name, data in firsts.items()},
                        "s_per_step": seconds,
                    }
                )
    return rows


def format_fit_table(rows: Sequence[dict]) -> str:
    header = (
        "| variant | step | train BC | held-out MSE | x | y | z | gripper | layout gain (held-out, train) | s/step |\n"
        + "|---" * 10
        + "|"
    )
    lines = [
        f"| {r['variant']} | {r['step']} | {r['train_bc']:.4f} | {r['held_mse']:.4f} | {r['held_x']:.3f} | "
        f"{r['held_y']:.3f} | {r['held_z']:.3f} | {r['held_gripper']:.3f} | {_gains(r)} | {r['s_per_step']:.2f} |"
        for r in rows
    ]
    return "\n".join([header, *lines])


def _gains(row: dict) -> str:
    if "gain_held" not in row:
        return "n/a (no expert labels)"
    return f"{row['gain_held']:.2f}, {row['gain_train']:.2f}"
