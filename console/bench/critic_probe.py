"""What the critics' action gradient tells the actor: fresh twin critics trained on a fixed replay.

The actor's L_Q term follows dQ/da at the policy's own chunk a = pi(s). This probe trains the
learner's critics (its own critic update, eq. critic_target and eq. critic_objective, with the actor
held fixed) on a replay that does not change, and every `every` critic iterations measures, on one
fixed probe set of online and demonstration windows:

- coherence: ||mean_b g_b||^2 / mean_b ||g_b||^2 for g_b = dQ/da at (s_b, pi(s_b)) on online rows.
  About 1/B when the direction depends on the state; 1 when one direction holds everywhere. A
  coherent gradient is what Adam turns into full-size steps of the whole policy, whatever its weight.
- BC alignment: mean cos(g_b, a_b - pi(s_b)) on demonstration rows, where a_b is the demonstrated
  chunk, the direction L_BC pulls in. Positive: the critic agrees with the demonstrations there.
- Q of the policy's chunk, of the recorded chunk, and of the policy's chunk with its arm motion
  (every component but the gripper) set to zero, a hover, on the online rows.
- Pull sizes on rows of the recorded demonstrations (a third draw, kept apart from the demo rows above,
  which include a person's corrections): the Q pull lambda_q / (2 lambda_bc) ||g_b|| (`q_pull`) beside
  the policy's distance to the demonstrated chunk ||a_b - pi(s_b)|| (`bc_distance`). Per state, the
  actor objective lambda_bc ||a - pi||^2 - lambda_q Q(pi) is stationary where
  pi - a = lambda_q / (2 lambda_bc) g, so the chunk it settles on lies `q_pull` from the demonstrated
  one: a pull above the policy's own distance moves it further from the demonstrations than it is.
  (With `learner.bc_source` "demo", L_BC averages over fewer rows than L_Q, so the actor's real ratio of
  the two pulls differs from lambda_q / (2 lambda_bc); the figure keeps the paper's weighting.)

Dimension legend: B probe rows, H horizon, A action dim.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor

from graft_core.learner import Learner
from graft_core.replay.sampler import make_batch
from graft_core.types import PrefixOutput, WindowBatch

GRIPPER = -1  # the last action component is the gripper; the others move the arm


@dataclass
class ProbeSet:
    batch: WindowBatch
    online_rows: Tensor  # (B,) bool
    demo_rows: Tensor  # (B,) bool: drawn uniformly from the demo buffer
    recorded_rows: Tensor  # (B,) bool: drawn from its recorded demonstrations only


def probe_set(learner: Learner, per_buffer: int, seed: int = 0, with_recorded: bool = True) -> ProbeSet:
    """`per_buffer` windows drawn once from each buffer (online first), then (`with_recorded`) as many
    from the recorded demonstrations, kept for every measurement."""
    rng = np.random.default_rng(seed)
    online = learner.buffers.online.sample(per_buffer, rng)
    demo = learner.buffers.demo.sample(per_buffer, rng)
    with_recorded = with_recorded and learner.buffers.demo.recorded_count > 0  # a run may have no demos
    recorded = learner.buffers.demo.sample(per_buffer, rng, recorded_only=True) if with_recorded else []
    groups = [0] * len(online) + [1] * len(demo) + [2] * len(recorded)
    batch = make_batch(learner.buffers, online + demo + recorded, [g > 0 for g in groups])
    group = torch.tensor(groups)
    return ProbeSet(batch, group == 0, group == 1, group == 2)


def policy_chunks(learner: Learner, keys: list, seed: int = 0) -> tuple[PrefixOutput, Tensor, Tensor]:
    """The prefix output, raw state (B, 8) and the policy's chunk (B, H, A) at windows `keys`, the chunk
    sampled in eval mode from noise seeded with `seed`, so repeated calls compare like with like."""
    prefix = learner.prefix_source.get(keys)
    state = learner._states(keys)  # (B, 8)
    learner.policy.eval()
    with torch.no_grad():
        chunk = learner.policy.act(prefix, state, generator=torch.Generator().manual_seed(seed)).actions
    return prefix, state, chunk


def measure(learner: Learner, probe: ProbeSet, seed: int = 0) -> dict[str, float]:
    """The figures of the module docstring for the learner's current critics and policy."""
    batch = probe.batch
    prefix, state, policy_chunk = policy_chunks(learner, batch.obs_keys, seed)
    chunk = policy_chunk.clone().requires_grad_(True)  # (B, H, A)
    q_policy = learner.q_value(prefix, state, chunk)  # (B,)
    (grad,) = torch.autograd.grad(q_policy.sum(), chunk)  # (B, H, A)
    learner.critic.zero_grad(set_to_none=True)
    flat = grad.flatten(1)  # (B, H*A)
    online, demo, recorded = probe.online_rows, probe.demo_rows, probe.recorded_rows
    g_online = flat[online]
    coherence = g_online.mean(0).pow(2).sum() / g_online.pow(2).sum(1).mean().clamp_min(1e-12)
    to_data = (batch.actions - policy_chunk).flatten(1)  # (B, H*A)
    alignment = torch.nn.functional.cosine_similarity(flat[demo], to_data[demo], dim=1)
    lambda_ratio = learner.cfg.learner.lambda_q / (2 * learner.cfg.learner.lambda_bc)
    with torch.no_grad():
        hover = policy_chunk.clone()
        hover[..., :GRIPPER] = 0.0
        q_hover = learner.q_value(prefix, state, hover)  # (B,)
        q_data = learner.q_value(prefix, state, batch.actions)  # (B,)
    return {
        "coherence": float(coherence),
        "bc_alignment": float(alignment.mean()),
        "q_policy": float(q_policy.detach()[online].mean()),
        "q_data": float(q_data[online].mean()),
        "q_hover": float(q_hover[online].mean()),
        "grad_norm": float(g_online.norm(dim=1).mean()),
        # NaN when the replay holds no recorded demonstration to measure on
        "q_pull": float(lambda_ratio * flat[recorded].norm(dim=1).mean()) if recorded.any() else float("nan"),
        "bc_distance": float(to_data[recorded].norm(dim=1).mean()) if recorded.any() else float("nan"),
    }


def run_critic_probe(learner: Learner, iterations: int, every: int, per_buffer: int = 128) -> list[dict[str, float]]:
    """Train the critics for `iterations` critic iterations, measuring before the first and every `every`."""
    if iterations < 1 or every < 1:
        raise ValueError(f"iterations and every must be >= 1, got {iterations} and {every}")
    if not learner.ready():
        raise ValueError("the replay holds too few online windows for the learner to start")
    probe = probe_set(learner, per_buffer)
    rows = [{"iteration": 0, **measure(learner, probe)}]
    for i in range(1, iterations + 1):
        info = learner.critic_step()
        if i % every == 0 or i == iterations:
            rows.append({"iteration": i, "critic_loss": info["critic/loss"], **measure(learner, probe)})
    return rows
