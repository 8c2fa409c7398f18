"""The learner's full iterations (critics, actor, grounding) on a replay that no longer grows.

Online, the actor's new data and its updates are entangled: a policy that collapses also fills replay
with its collapse. On a fixed replay (a recorded run's demonstrations and first episodes) the actor's
objective is tested alone: after each count of iterations the caller evaluates the policy as it
stands, so BC alone and BC + Q can be compared on the same data, from the same critics. Each row
also says how the policy's chunks moved: on fixed probe windows and fixed noise, the mean change of
every action component since the start (chunk_drift, A values) and its RMS over the chunk.
Dimension legend: B probe rows, H horizon, A action dim.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from console.bench.critic_probe import policy_chunks, probe_set
from graft_core.learner import Learner
from graft_core.model.policy import GraftPolicy

# Averaged over the iterations before each evaluation; actor/q is Q at the policy's chunks, critic/q_mean at
# the batch's recorded chunks (online and demonstration rows alike), to read beside each other.
LOGGED = ("actor/bc", "actor/q", "critic/q_mean", "critic/loss")


def learn_on_fixed_replay(learner: Learner, counts: list[int], evaluate: Callable[[GraftPolicy], dict]) -> list[dict]:
    """Run learner iterations up to each of `counts` (ascending, 0 allowed: the policy before any),
    calling `evaluate(policy)` at each; returns one row per count with the evaluation's figures and the
    mean actor and critic losses since the previous count."""
    if not counts or any(c < 0 for c in counts) or sorted(set(counts)) != list(counts):
        raise ValueError(f"counts must be ascending, distinct and >= 0, got {counts}")
    if not learner.ready():
        raise ValueError("the replay holds too few online windows for the learner to start")
    probe = probe_set(learner, per_buffer=64, with_recorded=False)  # the rows its published figures used
    start_chunks = policy_chunks(learner, probe.batch.obs_keys)[2]  # (B, H, A)
    rows: list[dict] = []
    done = 0
    for count in counts:
        logged: dict[str, list[float]] = {name: [] for name in LOGGED}
        while done < count:
            metrics = learner.step().metrics
            for name in LOGGED:
                if name in metrics:
                    logged[name].append(metrics[name])
            done += 1
        means = {name: float(np.mean(values)) for name, values in logged.items() if values}
        change = policy_chunks(learner, probe.batch.obs_keys)[2] - start_chunks  # (B, H, A)
        moved = {
            "chunk_drift": change.mean(dim=(0, 1)).tolist(),
            "chunk_rms_change": float(change.pow(2).mean().sqrt()),
        }
        rows.append({"iterations": count, **means, **moved, **evaluate(learner.policy)})
    return rows
