"""`graft pretrain`: record demonstrations of every task, behaviour-clone the prior on them, export it.

Demonstrations go to `<demos>/<task>/` (recorded only where missing, so a re-run reuses them), the
resumable training checkpoints to `<out>/checkpoints/`, and the final prior to `<out>/prior/`
(and, with --export, to a second folder such as graft_core/assets/prior). Re-running the same
command after an interruption continues from the latest checkpoint.
"""

from __future__ import annotations

import argparse
import dataclasses
import shlex
import time
from pathlib import Path

from graft_core.config import ExpertConfig, ModelConfig
from graft_core.pretrain import PretrainConfig

# Pretraining demonstrations randomise objects within +-20 mm; adaptation and evaluation use the
# paper's +-30 mm, so the prior has room to improve (docs/pretraining.md explains the choice).
PRETRAIN_RANDOMIZE_RANGE = 0.02
DEFAULT_DEMOS_PER_TASK = 100
PRETRAIN_NOISE = 0.3  # relative noise on the expert's executed actions (the clone learns the clean ones)
# Pretraining layouts start at seed 100_000 + 1000 * --seed, clear of the adaptation and evaluation seeds.
DEMO_SEED_OFFSET = 100_000
# The shipped prior's recipe, the command's defaults: soft-argmax keypoints per view and the lookahead
# objective make the clone read the objects' layout from the images, without the random shift and at a
# higher learning rate (docs/pretraining.md, "The layout gain"). The library's own defaults stay plain.
SHIPPED_KEYPOINTS = 8
SHIPPED_LOOKAHEAD_WEIGHT = 1.0
SHIPPED_SHIFT_PIXELS = 0
SHIPPED_LR = 1e-3


def register(subparsers: argparse._SubParsersAction) -> None:
    text = "pretrain the prior (prefix, anchors, flow and consistency heads) by behaviour cloning on demonstrations"
    parser = subparsers.add_parser("pretrain", help=text, description=text + ".")
    defaults = PretrainConfig()
    parser.add_argument("--out", required=True, type=Path, help="output folder: checkpoints/ and prior/")
    parser.add_argument("--demos", type=Path, default=None, help="demonstration folder (default: OUT/demos)")
    parser.add_argument("--tasks", nargs="+", default=None, help="sim tasks to learn (default: every task)")
    parser.add_argument("--demos-per-task", type=int, default=DEFAULT_DEMOS_PER_TASK, help="successful demos per task")
    parser.add_argument(
        "--randomize-range",
        type=float,
        default=PRETRAIN_RANDOMIZE_RANGE,
        help="object perturbation half-width of the pretraining demos, m (adaptation uses 0.03)",
    )
    parser.add_argument("--noise", type=float, default=PRETRAIN_NOISE, help="expert action noise of the demos")
    parser.add_argument(
        "--labels",
        choices=("executed", "expert"),
        default="expert",
        help="clone the executed (noisy) actions, or the expert's noiseless action at each state (DART)",
    )
    parser.add_argument("--steps", type=int, default=defaults.steps, help="optimizer steps")
    parser.add_argument("--batch-size", type=int, default=defaults.batch_size)
    parser.add_argument("--lr", type=float, default=SHIPPED_LR, help="peak learning rate")
    parser.add_argument(
        "--checkpoint-every", type=int, default=defaults.checkpoint_every, help="steps between checkpoints"
    )
    parser.add_argument(
        "--state-norm",
        choices=("none", "fit"),
        default="fit",
        help="feed the experts the raw state, or standardise it with statistics fitted to the demos",
    )
    parser.add_argument(
        "--keep-checkpoints", type=int, default=defaults.keep_checkpoints, help="resumable checkpoints kept"
    )
    expert = ExpertConfig()
    parser.add_argument(
        "--expert-width", type=int, default=expert.width, help="token width of both heads' action experts"
    )
    parser.add_argument(
        "--expert-mlp-width", type=int, default=expert.mlp_width, help="MLP width of the action experts' layers"
    )
    parser.add_argument(
        "--hide-tcp-xy",
        action="store_true",
        help="hide the TCP's planar position from the action experts (it must then come from the images)",
    )
    parser.add_argument(
        "--fuse-context",
        action="store_true",
        help="add the prefix's pooled context to the action experts' state token",
    )
    parser.add_argument(
        "--keypoints",
        type=int,
        default=SHIPPED_KEYPOINTS,
        help="soft-argmax keypoints per view added to the action experts' state token (0: none)",
    )
    parser.add_argument(
        "--lookahead-weight",
        type=float,
        default=SHIPPED_LOOKAHEAD_WEIGHT,
        help="weight of the objective that has the keypoints predict the TCP's planar position ahead (0: off)",
    )
    parser.add_argument(
        "--layout-weight",
        type=float,
        default=0.0,
        help="weight of the objective that has the keypoints predict where the task's objects were placed (0: off; "
        "needs --keypoints and demonstrations that record their layout)",
    )
    parser.add_argument(
        "--shift-pixels", type=int, default=SHIPPED_SHIFT_PIXELS, help="random-shift augmentation per view, pixels"
    )
    parser.add_argument(
        "--backbone",
        choices=("embedded", "paligemma"),
        default="embedded",
        help="the prefix: embedded (trained here with the rest) or paligemma (a pretrained PaliGemma or pi0 "
        "from --backbone-path, frozen; the prior then stores everything but the backbone, docs/backbone.md)",
    )
    parser.add_argument("--backbone-path", default=None, help="local PaliGemma / pi0 folder (never downloaded)")
    parser.add_argument("--seed", type=int, default=0, help="seeds the weights, batches and demo layouts")
    parser.add_argument(
        "--expert-from-pi0",
        type=Path,
        default=None,
        metavar="DIR",
        help="start both heads' action experts from this pi0 checkpoint's (PyTorch layout): they are built in "
        "its form (Gemma layers) at its widths, overriding --expert-width and --expert-mlp-width",
    )
    parser.add_argument(
        "--init",
        type=Path,
        default=None,
        help="start from this prior's weights instead of fresh ones (per-task fine-tuning of the shared prior; "
        "the model flags must be those it was made with)",
    )
    parser.add_argument(
        "--export", type=Path, default=None, help="also write the prior here (e.g. graft_core/assets/prior)"
    )
    parser.add_argument(
        "--export-dtype",
        choices=("float32", "bfloat16"),
        default="float32",
        help="weights dtype of the exported prior (bfloat16 halves the file)",
    )
    parser.set_defaults(handler=run)


def resolve_tasks(tasks: list[str] | None) -> list[str]:
    """The sim tasks named on the command line (default: every task); unknown names exit with a message."""
    import sim

    tasks = tasks or sorted(sim.TASKS)
    unknown = sorted(set(tasks) - set(sim.TASKS))
    if unknown:
        raise SystemExit(f"unknown tasks {unknown}; expected some of {sorted(sim.TASKS)}")
    return tasks


def command_line(args: argparse.Namespace, positional: tuple[str, ...] = ()) -> str:
    """The command as it would be typed, with every option spelled out (stored in the prior's meta)."""
    parts = ["graft", getattr(args, "command", None) or "pretrain", *(str(getattr(args, n)) for n in positional)]
    for name, value in sorted(vars(args).items()):
        if name in ("handler", "command", *positional) or value is None:
            continue
        flag = "--" + name.replace("_", "-")
        if isinstance(value, bool):  # a switch: spelled out only when on
            parts += [flag] if value else []
        else:
            parts += [flag, *map(str, value)] if isinstance(value, list) else [flag, str(value)]
    return shlex.join(parts)


def record_pretraining_demos(
    args: argparse.Namespace, tasks: list[str], demos_dir: Path, image_size: int, patch_size: int
) -> list:
    from tqdm import tqdm

    from console.run.demos import existing_demos, record_demos
    from graft_core.episode_log import load_episodes

    records = []
    for task in tasks:
        task_dir = demos_dir / task
        already = min(len(existing_demos(task_dir, task)), args.demos_per_task)
        with tqdm(total=args.demos_per_task, initial=already, desc=f"demos {task}", unit="demo") as bar:

            def progress(recorded: int, discarded: int, bar=bar, already=already) -> None:
                bar.update(already + recorded - bar.n)
                bar.set_postfix(discarded=discarded)

            recording = record_demos(
                task,
                args.demos_per_task,
                task_dir,
                seed=DEMO_SEED_OFFSET + 1000 * args.seed,
                noise=args.noise,
                proposals="none",  # pretraining does not ground the anchors; masks would only cost time
                progress=progress,
                image_size=image_size,
                patch_size=patch_size,
                randomize_range=args.randomize_range,
            )
        loaded, errors = load_episodes(task_dir)
        if errors:
            raise RuntimeError("unreadable demonstrations: " + "; ".join(str(e) for e in errors))
        records += [r for r in loaded if r.is_demonstration][: args.demos_per_task]
        if recording.discarded:
            print(f"{task}: {recording.discarded} failed expert attempts discarded")
    return records


def run(args: argparse.Namespace) -> int:
    import torch
    from tqdm import tqdm

    from graft_core.checkpoint import CheckpointError, read_config, save_prior
    from graft_core.model.pi0_weights import Pi0WeightsError
    from graft_core.pretrain import pretrain

    tasks = resolve_tasks(args.tasks)
    if args.keypoints < 0 or args.lookahead_weight < 0 or args.layout_weight < 0:
        raise SystemExit("graft pretrain: --keypoints, --lookahead-weight and --layout-weight must not be negative")
    if args.layout_weight > 0 and args.keypoints < 1:
        raise SystemExit(f"graft pretrain: --layout-weight {args.layout_weight} needs --keypoints N (it reads them)")
    if args.lookahead_weight > 0 and args.keypoints < 1:
        raise SystemExit(
            f"graft pretrain: --lookahead-weight {args.lookahead_weight} needs --keypoints N (the objective reads "
            "the keypoints); add --lookahead-weight 0 to train without keypoints"
        )
    expert = ExpertConfig(
        width=args.expert_width,
        mlp_width=args.expert_mlp_width,
        hide_tcp_xy=args.hide_tcp_xy,
        fuse_context=args.fuse_context,
        keypoints=args.keypoints,
    )
    if args.expert_from_pi0 is not None:
        from graft_core.model.pi0_weights import pi0_expert_sizes, read_pi0_expert_state

        try:
            sizes = pi0_expert_sizes(read_pi0_expert_state(args.expert_from_pi0))
        except (FileNotFoundError, Pi0WeightsError) as err:
            raise SystemExit(f"graft pretrain: --expert-from-pi0: {err}") from None
        expert = dataclasses.replace(expert, **sizes, layer_style="gemma")
    model_cfg = ModelConfig(expert=expert)
    if (args.backbone == "paligemma") != bool(args.backbone_path):
        raise SystemExit("graft pretrain: --backbone paligemma and --backbone-path DIR go together")
    if args.backbone == "paligemma":
        from graft_core.model.paligemma_prefix import paligemma_prefix_config

        try:  # the grid of the backbone's vision tower: demonstrations are rendered at its input size
            prefix = paligemma_prefix_config(model_cfg.prefix, Path(args.backbone_path).resolve())
        except (FileNotFoundError, ImportError, ValueError) as err:
            raise SystemExit(f"graft pretrain: {err}") from None
        model_cfg = dataclasses.replace(model_cfg, prefix=prefix)
    demos_dir = args.demos or args.out / "demos"
    records = record_pretraining_demos(args, tasks, demos_dir, model_cfg.prefix.image_size, model_cfg.prefix.patch_size)

    cfg = dataclasses.replace(
        PretrainConfig(),
        steps=args.steps,
        batch_size=args.batch_size,
        lr=args.lr,
        checkpoint_every=args.checkpoint_every,
        keep_checkpoints=args.keep_checkpoints,
        expert_labels=args.labels == "expert",
        lambda_lookahead=args.lookahead_weight,
        lambda_layout=args.layout_weight,
        shift_pixels=args.shift_pixels,
        fit_state_norm=args.state_norm == "fit",
        seed=args.seed,
    )
    meta = {
        "command": command_line(args),
        "tasks": tasks,
        "demos": {
            "per_task": args.demos_per_task,
            "randomize_range": args.randomize_range,
            "noise": args.noise,
            "expert": "scripted",
            "labels": args.labels,
        },
    }
    bar = tqdm(total=cfg.steps, desc="pretrain", unit="step")
    started = time.perf_counter()

    def progress(step: int, info: dict[str, float]) -> None:
        bar.update(step - bar.n)  # the first call after a resume jumps to the resumed step
        figures = {"loss": f"{info['loss']:.3f}", "fm": f"{info['fm/loss']:.3f}", "bc": f"{info['bc']:.4f}"}
        if "lookahead" in info:
            figures["ahead"] = f"{info['lookahead']:.3f}"
        if "layout" in info:
            figures["layout"] = f"{info['layout']:.3f}"
        bar.set_postfix(figures)

    try:
        result = pretrain(
            records,
            model_cfg,
            cfg,
            args.out,
            meta=meta,
            progress=progress,
            init=args.init,
            expert_from=args.expert_from_pi0,
        )
    except (CheckpointError, Pi0WeightsError, ValueError) as err:
        raise SystemExit(f"graft pretrain: {err}") from None
    bar.close()
    ran = result.steps - result.resumed_from
    seconds = time.perf_counter() - started
    if ran:
        print(f"{ran} steps in {seconds:.0f} s: {ran / seconds:.3f} steps/s, {seconds / ran:.2f} s/step")
    print(f"prior: {result.prior_dir}")
    if args.export is not None:
        dtype = torch.bfloat16 if args.export_dtype == "bfloat16" else None
        exported = save_prior(args.export, result.prior, read_config(result.prior_dir)["meta"], dtype=dtype)
        size_mb = (exported / "model.safetensors").stat().st_size / 1e6
        print(f"exported: {exported} ({size_mb:.1f} MB)")
    return 0
