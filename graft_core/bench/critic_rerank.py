"""An actor that lets the critics choose: `candidates` chunks sampled per replanning, the most valued one run.

A diagnostic, not the paper's deployment (which has no critics): if critics trained on a replay rank the
policy's own samples usefully, best-of-N raises success over the plain policy (N = 1) on the same seeds.
"""

from __future__ import annotations

import time

import torch

from graft_core.learner import Learner
from graft_core.model.obs import batch_from_observations
from graft_core.runtime.actor import ChunkActor, ChunkInfo
from graft_core.types import PrefixOutput


class RerankingActor(ChunkActor):
    def __init__(self, learner: Learner, execute_steps: int, candidates: int, seed: int = 0) -> None:
        if candidates < 1:
            raise ValueError(f"candidates must be >= 1, got {candidates}")
        super().__init__(learner.policy, execute_steps, seed=seed)
        self.learner, self.candidates = learner, candidates

    @torch.no_grad()
    def _replan(self, obs: dict) -> None:
        start = time.perf_counter()
        batch = batch_from_observations([obs], self.policy.cfg.prefix, self.device)
        n = self.candidates
        prefix = self.policy.encode(batch)
        tiled = PrefixOutput.from_tensors({k: t.repeat_interleave(n, dim=0) for k, t in prefix.to_tensors().items()})
        state = batch.state.repeat_interleave(n, dim=0)  # (N, 8)
        out = self.policy.act(tiled, state, generator=self.generator, return_attention=True)  # actions (N, H, A)
        best = int(self.learner.q_value(tiled, state, out.actions).argmax()) if n > 1 else 0
        chunk = out.actions[best].cpu().numpy()  # (H, A)
        self.queue.extend(chunk[: self.execute_steps])
        attention = {v: a[best].cpu().numpy() for v, a in self.policy.patch_attention(out).items()}
        kind = "anchors" if out.anchors is not None else "action tokens (final layer)"
        self.last_chunk = ChunkInfo(self.steps, chunk, attention, kind, time.perf_counter() - start)
