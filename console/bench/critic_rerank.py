"""An actor that lets the critics choose: `candidates` chunks sampled per replanning, the most valued one run.

A diagnostic, not the paper's deployment (which has no critics): if critics trained on a replay rank the
policy's own samples usefully, best-of-N raises success over the plain policy (N = 1) on the same seeds.
"""

from __future__ import annotations

from graft_core.learner import Learner
from graft_core.model.policy import PolicyOutput
from graft_core.runtime.actor import ChunkActor
from graft_core.types import ObsBatch, PrefixOutput


class RerankingActor(ChunkActor):
    def __init__(self, learner: Learner, execute_steps: int, candidates: int, seed: int = 0) -> None:
        if candidates < 1:
            raise ValueError(f"candidates must be >= 1, got {candidates}")
        super().__init__(learner.policy, execute_steps, seed=seed)
        self.learner, self.candidates = learner, candidates

    def _sample(self, batch: ObsBatch, prefix: PrefixOutput) -> tuple[PolicyOutput, int]:
        """`candidates` chunks from one prefix pass; the row the critics value most."""
        n = self.candidates
        tiled = prefix.repeat_interleave(n)
        state = batch.state.repeat_interleave(n, dim=0)  # (N, 8)
        out = self.policy.act(tiled, state, generator=self.generator, return_attention=True)  # actions (N, H, A)
        best = int(self.learner.q_value(tiled, state, out.actions).argmax()) if n > 1 else 0
        return out, best
