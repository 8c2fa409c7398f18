"""Frozen-policy evaluation on a sim task: success over N episodes, failure modes, and grounding.

Grounding is measured on the evaluation episodes themselves (the policy never sees masks): at every
replan, the share of each view's attention that falls inside the union of the task's ground-truth
proposal regions. For anchor methods that is the raw anchor attention A^v (mean over anchors); for
rl-fm / rl-cp, the action tokens' final-layer attention to that view's patches, renormalised over the
view. Chance level is the union's share of the view's patches, reported beside it.
"""

from __future__ import annotations

import collections
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

import sim
from graft_core.model.policy import GraftPolicy
from graft_core.model.prefix import register_task_instructions
from graft_core.runtime.actor import ChunkActor


@dataclass
class EvalResult:
    task: str
    episodes: int
    successes: int
    failure_modes: dict[str, int] = field(default_factory=dict)
    grounding: dict[str, float] = field(default_factory=dict)  # view -> mean attention share inside proposals
    chance: dict[str, float] = field(default_factory=dict)  # view -> mean share of patches inside proposals
    lengths: list[int] = field(default_factory=list)
    succeeded: list[bool] = field(default_factory=list)  # per episode

    @property
    def success_rate(self) -> float:
        return self.successes / max(self.episodes, 1)


EVAL_SEED = 1_000_000  # the first evaluation seed: clear of training (0...) and demonstrations (10_000...)


def attention_share(attention: np.ndarray, union: np.ndarray) -> float:
    """attention (N, P) rows of a view's attention, union (P,) in [0, 1] -> mean share inside the union."""
    weights = attention / np.clip(attention.sum(-1, keepdims=True), 1e-12, None)  # (N, P)
    return float((weights * union[None, :]).sum(-1).mean())


def evaluate(
    policy: GraftPolicy,
    task: str,
    episodes: int,
    seed: int = EVAL_SEED,
    progress=None,
    execute_steps: int | None = None,
    make_actor: Callable[[int], ChunkActor] | None = None,
    watch: Callable[[int, object], None] | None = None,
) -> EvalResult:
    """Run `episodes` frozen-policy episodes on seeds seed, seed + 1, ...; `execute_steps` actions of each
    chunk run before the policy replans (default: the task's e, as in training). `make_actor(execute_steps)`
    builds another actor over the same policy (a diagnostic one), default a ChunkActor seeded with `seed`.
    `watch(episode, env)`, if given, sees the task before every action, where an intervener would look."""
    cfg = policy.cfg.prefix
    env = sim.make(task, image_size=cfg.image_size, patch_size=cfg.patch_size)
    register_task_instructions(policy.prefix, [env.instruction])
    if execute_steps is None:
        execute_steps = sim.TASKS[task].execute_steps
    actor = make_actor(execute_steps) if make_actor is not None else ChunkActor(policy, execute_steps, seed=seed)
    views = list(cfg.views)
    result = EvalResult(task=task, episodes=episodes, successes=0)
    shares: dict[str, list[float]] = collections.defaultdict(list)
    chance: dict[str, list[float]] = collections.defaultdict(list)
    failures: collections.Counter[str] = collections.Counter()
    for episode in range(episodes):
        obs, info = env.reset(seed=seed + episode)
        actor.reset()
        done = False
        while not done:
            if watch is not None:
                watch(episode, env)
            replanning = not actor.queue
            action = actor.act(obs)
            if replanning:
                masks, valid = env.proposal_masks(noisy=False)  # (V, K, P), (V, K): measurement only
                for vi, view in enumerate(views):
                    if valid[vi].any():
                        union = masks[vi][valid[vi]].max(0)  # (P,)
                        shares[view].append(attention_share(actor.last_chunk.attention[view], union))
                        chance[view].append(float(union.mean()))
            obs, _, terminated, truncated, info = env.step(action)
            done = terminated or truncated
        result.lengths.append(env.steps)
        result.succeeded.append(bool(info.get("success")))
        if info.get("success"):
            result.successes += 1
        else:
            failures[str(info.get("failure_mode"))] += 1
        if progress is not None:
            progress(episode + 1, result)
    env.close()
    result.failure_modes = dict(failures)
    result.grounding = {v: float(np.mean(s)) for v, s in shares.items()}
    result.chance = {v: float(np.mean(c)) for v, c in chance.items()}
    return result
