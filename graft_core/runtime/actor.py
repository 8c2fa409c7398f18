"""The actor of Algorithm 1: sample a chunk, execute its first e actions, replan.

It owns its own copy of the policy and loads the learner's newest published weights at each
episode start, so acting never waits on a learner update. Live observations always run the
prefix fresh (never through the replay cache).
"""

from __future__ import annotations

import collections
import time
import warnings
from dataclasses import dataclass

import numpy as np
import torch

from graft_core.model.obs import batch_from_observations
from graft_core.model.policy import GraftPolicy, PolicyOutput
from graft_core.publisher import WeightPublisher
from graft_core.types import ObsBatch


@dataclass
class ChunkInfo:
    """What the console shows about the chunk in use."""

    step: int  # env step at which it was sampled
    actions: np.ndarray  # (H, A)
    attention: dict[str, np.ndarray]  # view -> (N, P): raw anchor attention A^v, or (1, P) action-token attention
    attention_kind: str  # "anchors" or "action tokens (final layer)"
    latency_s: float


class ChunkActor:
    def __init__(self, policy: GraftPolicy, execute_steps: int, seed: int = 0, device: str = "cpu") -> None:
        if not 1 <= execute_steps <= policy.cfg.expert.horizon:
            raise ValueError(f"execute_steps must be in [1, {policy.cfg.expert.horizon}], got {execute_steps}")
        self.policy = policy.eval()
        self.execute_steps, self.device = execute_steps, device
        self.generator = torch.Generator(device=device).manual_seed(seed)
        self.queue: collections.deque[np.ndarray] = collections.deque()
        self.policy_version = 0
        self.refused: str | None = None  # why the last refused weight snapshot was refused
        self.refused_version = -1
        self.last_chunk: ChunkInfo | None = None
        self.steps = 0

    def load_latest(self, publisher: WeightPublisher) -> bool:
        """Load the newest published weights if there are any newer than ours. A snapshot that does not fit
        the policy (other names or shapes, non-finite values) is refused: the actor keeps its weights, and
        `refused` says why."""
        snapshot = publisher.latest(newer_than=max(self.policy_version, self.refused_version))
        if snapshot is None:
            return False
        try:
            self.policy.load_trainable_state_dict(snapshot.state)
        except (ValueError, RuntimeError) as err:
            self.refused_version = snapshot.version
            kept = self.policy_version
            self.refused = f"weights of version {snapshot.version} refused, keeping version {kept}: {err}"
            warnings.warn(self.refused, stacklevel=2)
            return False
        self.policy_version = snapshot.version
        return True

    def reset(self) -> None:
        self.queue.clear()
        self.steps = 0

    def interrupt(self) -> None:
        """Drop the queued actions (a person took over): the policy replans when it acts again."""
        self.queue.clear()

    @torch.no_grad()
    def act(self, obs: dict) -> np.ndarray:
        if not self.queue:
            self._replan(obs)
        self.steps += 1
        return self.queue.popleft()

    def _replan(self, obs: dict) -> None:
        start = time.perf_counter()
        batch = batch_from_observations([obs], self.policy.cfg.prefix, self.device)
        out, row = self._sample(batch)
        chunk = out.actions[row].cpu().numpy()  # (H, A)
        self.queue.extend(chunk[: self.execute_steps])
        attention = {v: a[row].cpu().numpy() for v, a in self.policy.patch_attention(out).items()}
        kind = "anchors" if out.anchors is not None else "action tokens (final layer)"
        self.last_chunk = ChunkInfo(self.steps, chunk, attention, kind, time.perf_counter() - start)

    def _sample(self, batch: ObsBatch) -> tuple[PolicyOutput, int]:
        """Chunks for the one observation in `batch`, and the row of them to run (one sample: row 0)."""
        return self.policy.infer(batch, generator=self.generator), 0
