"""`graft bench critic RUN`: what fresh critics, trained on a recorded run's replay, tell the actor.

The replay is the run's demonstrations and its first `--episodes` online episodes, rebuilt from the
logs under the run's own settings; the policy is the run's starting policy (the prior) or, with
`--policy trained`, the one its learner checkpoint holds. See console.bench.critic_probe.
With `--learn`, the learner's full iterations (the actor's objective on top of the trained critics)
then continue on the same fixed replay and the policy is evaluated after each count
(console.bench.fixed_replay).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
from pathlib import Path

from console.commands.bench import write_figures


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("run", type=Path, help="a run folder written by `graft train`")
    parser.add_argument("--episodes", type=int, default=150, help="online episodes of the run to replay")
    parser.add_argument(
        "--iterations",
        type=int,
        default=1500,
        help="critic iterations (learner.critic_updates updates each, 2 by default)",
    )
    parser.add_argument("--every", type=int, default=300, help="critic iterations between measurements")
    parser.add_argument("--policy", choices=("prior", "trained"), default="prior", help="the pi(s) probed")
    parser.add_argument(
        "--set",
        dest="overrides",
        action="append",
        default=[],
        metavar="SECTION.KEY=VALUE",
        help="change one replay or learner setting, e.g. replay.takeover_ends_attempt=true",
    )
    parser.add_argument(
        "--rerank",
        type=int,
        nargs="*",
        default=[],
        metavar="N",
        help="then evaluate best-of-N (the trained critics pick among N samples per replanning) for each N",
    )
    parser.add_argument(
        "--learn",
        type=int,
        nargs="*",
        default=[],
        metavar="K",
        help="then run full learner iterations (critics and actor) on the same replay, evaluating after each K",
    )
    parser.add_argument(
        "--eval-episodes",
        "--rerank-episodes",
        dest="eval_episodes",
        type=int,
        default=50,
        help="evaluation episodes per N and per K",
    )
    parser.add_argument("--out", type=Path, default=None, help="also write the rows as JSON here")


def run(args: argparse.Namespace) -> int:
    from console.bench.critic_probe import run_critic_probe
    from console.run.factory import RunSpec, replay_from_logs, run_config_for
    from console.run.training import trained_policy
    from graft_core.checkpoint import policy_from_prior
    from graft_core.episode_log import load_episodes
    from graft_core.learner import Learner

    spec_path = args.run / "run.json"
    if not spec_path.exists():
        raise SystemExit(f"graft bench critic: {spec_path} not found: RUN must be a `graft train` run folder")
    spec = RunSpec(**json.loads(spec_path.read_text()))
    if args.overrides:
        from console.commands.train import parse_overrides
        from graft_core.overrides import merged

        spec = dataclasses.replace(
            spec, overrides=merged(spec.overrides, parse_overrides(args.overrides, "graft bench critic"))
        )
    policy = trained_policy(args.run)[0] if args.policy == "trained" else policy_from_prior(spec.prior_dir, spec.method)
    cfg = run_config_for(spec, policy.cfg)
    episodes, errors = load_episodes(args.run / "episodes")
    for error in errors:  # a probe may go on without an unreadable episode; a resume may not
        print(f"skipped: {error}")
    buffers = replay_from_logs(spec, args.run, cfg, episodes[: args.episodes])
    print(f"{spec.method} on {spec.task}: replay {buffers.sizes()}; {args.iterations} critic iterations")
    learner = Learner(policy, buffers, cfg)
    rows = run_critic_probe(learner, args.iterations, args.every)
    print(format_table(rows))
    reranked = [rerank_row(learner, spec.task, n, args.eval_episodes) for n in args.rerank]
    learned = learn_rows(learner, spec.task, args.learn, args.eval_episodes) if args.learn else []
    figures = {"run": str(args.run), "policy": args.policy, "overrides": spec.overrides, "rows": rows}
    write_figures(args.out, {**figures, "rerank": reranked, "learn": learned})
    return 0


def rerank_row(learner, task: str, candidates: int, episodes: int) -> dict:
    """Frozen evaluation of best-of-`candidates` under the trained critics, on `graft eval`'s seeds."""
    from console.bench.critic_rerank import RerankingActor
    from console.run.evaluation import EVAL_SEED, evaluate

    result = evaluate(
        learner.policy, task, episodes, make_actor=lambda e: RerankingActor(learner, e, candidates, seed=EVAL_SEED)
    )
    return {"candidates": candidates, **evaluation_row(result, f"best of {candidates}")}


def learn_rows(learner, task: str, counts: list[int], episodes: int) -> list[dict]:
    """Frozen evaluations of the learner's policy after each count of full iterations on the fixed replay."""
    from console.bench.fixed_replay import LOGGED, learn_on_fixed_replay
    from console.run.evaluation import evaluate

    def evaluate_policy(policy) -> dict:
        return evaluation_row(evaluate(policy, task, episodes), f"after {learner.iteration} learner iterations")

    rows = learn_on_fixed_replay(learner, sorted(set(counts)), evaluate_policy)
    for row in rows:
        losses = ", ".join(f"{k} {row[k]:.3f}" for k in LOGGED if k in row)
        drift = " ".join(f"{d:+.3f}" for d in row["chunk_drift"])
        moved = f"chunk RMS change {row['chunk_rms_change']:.3f}, mean change per component {drift}"
        print(f"iterations {row['iterations']}: {losses or 'before any'}; {moved}")
    return rows


def evaluation_row(result, label: str) -> dict:
    """An evaluation's figures for the JSON rows, printed as they come in."""
    print(f"{label}: {result.successes}/{result.episodes} successes, failures {result.failure_modes}", flush=True)
    return {"successes": result.successes, "episodes": result.episodes, "failure_modes": result.failure_modes}


def format_table(rows: list[dict]) -> str:
    lines = [
        "| critic iterations | coherence | BC alignment | Q policy | Q recorded | Q hover "
        "| Q pull / BC distance (recorded demonstrations) |",
        "|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        lines.append(
            f"| {r['iteration']} | {r['coherence']:.3f} | {r['bc_alignment']:+.3f} | {r['q_policy']:.3f} "
            f"| {r['q_data']:.3f} | {r['q_hover']:.3f} | {r['q_pull']:.3f} / {r['bc_distance']:.3f} |"
        )
    return "\n".join(lines)
