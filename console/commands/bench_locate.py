"""`graft bench locate`: how precisely the critics' possible inputs place the task's objects.

Episode-start frames of `--episodes` layouts (seeds clear of training and evaluation) go through the
prior's frozen prefix; a held-out ridge probe (console.bench.locate_probe) then predicts the objects'
planar offsets from the pooled context (what the critics read by default), from every view's patch
tokens (`learner.critic_input=view_tokens`) and, where the prior has them, from the soft-argmax keypoints
that its action expert reads of the views.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from console.commands.bench import write_figures

FIRST_SEED = 2_000_000  # clear of training (0...), demonstrations (10_000...) and evaluation (1_000_000...)
LAMBDAS = (1e-3, 1e-2, 1e-1)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--task", required=True)
    parser.add_argument("--episodes", type=int, default=400, help="layouts (episode starts) to probe")
    parser.add_argument("--train-share", type=float, default=0.75, help="share of layouts the probe is fitted on")
    parser.add_argument(
        "--prior",
        type=Path,
        default=None,
        help="prior folder (its rl-cp policy) or exported policy folder (`graft export`); default: the shipped prior",
    )
    parser.add_argument("--out", type=Path, default=None, help="also write the figures as JSON here")


def run(args: argparse.Namespace) -> int:
    import numpy as np
    import torch

    import sim
    from console.bench.locate_probe import ridge_probe
    from console.commands.export_eval import policy_argument
    from graft_core.checkpoint import DEFAULT_PRIOR_DIR
    from graft_core.model.obs import batch_from_observations

    n_train = int(args.episodes * args.train_share)
    if args.episodes < 4 or not 1 < n_train < args.episodes:
        raise SystemExit("graft bench locate: --episodes and --train-share leave no layouts to fit or to score")
    policy = policy_argument(args.prior or DEFAULT_PRIOR_DIR, "rl-cp").eval()
    cfg = policy.cfg.prefix
    env = sim.make(args.task, image_size=cfg.image_size, patch_size=cfg.patch_size)
    keypoints = policy.head.expert.keypoints  # what the action expert reads of the views (None without them)
    context, tokens, points, offsets = [], [], [], []
    for seed in range(FIRST_SEED, FIRST_SEED + args.episodes):
        obs, _ = env.reset(seed=seed)
        with torch.no_grad():
            prefix = policy.encode(batch_from_observations([obs], cfg))
            if keypoints is not None:
                points.append(keypoints.positions(prefix.view_tokens)[0].numpy())  # (V*K*2,)
        context.append(prefix.context[0].numpy())  # (d,)
        tokens.append(np.concatenate([prefix.view_tokens[v][0].flatten().numpy() for v in cfg.views]))  # (V*P*d,)
        offsets.append(np.concatenate([env.object_offsets[k] for k in sorted(env.object_offsets)]))  # (2K,)
    env.close()
    targets = np.stack(offsets) * 1000.0  # mm
    rows = []
    features_by_name = {"pooled context": np.stack(context), "view tokens": np.stack(tokens)}
    if points:
        features_by_name["action expert's keypoints"] = np.stack(points)
    for name, features in features_by_name.items():
        for lam in LAMBDAS:
            fit = ridge_probe(features, targets, n_train, lam)
            rows.append({"features": name, "lambda": lam, "r2": fit["r2"], "rmse_mm": fit["rmse"]})
    spread = targets.std(0).tolist()
    print(f"{args.task}: {args.episodes} layouts ({n_train} to fit); offsets' spread {np.round(spread, 1)} mm")
    print("| features | ridge lambda | held-out R^2 | RMS error (mm) |")
    print("|---|---|---|---|")
    for r in rows:
        r2 = ", ".join(f"{v:.3f}" for v in r["r2"])
        rmse = ", ".join(f"{v:.1f}" for v in r["rmse_mm"])
        print(f"| {r['features']} | {r['lambda']:g} | {r2} | {rmse} |")
    write_figures(args.out, {"task": args.task, "episodes": args.episodes, "offset_std_mm": spread, "rows": rows})
    return 0
