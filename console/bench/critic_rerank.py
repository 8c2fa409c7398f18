"""An actor that lets the critics choose: `candidates` chunks sampled per replanning, the most valued one run.

A diagnostic, not the paper's deployment (which has no critics): if critics trained on a replay rank the
policy's own samples usefully, best-of-N raises success over the plain policy (N = 1) on the same seeds.
"""

from __future__ import annotations

from torch import Tensor

from graft_core.learner import Learner
from graft_core.runtime.actor import ChunkActor
from graft_core.types import PrefixOutput


class RerankingActor(ChunkActor):
    """The actor's value-guided selection (`ActorConfig.candidates`) with a learner's critics as they are."""

    def __init__(self, learner: Learner, execute_steps: int, candidates: int, seed: int = 0) -> None:
        super().__init__(learner.policy, execute_steps, seed=seed, candidates=candidates)
        self.learner = learner

    def _can_rank(self) -> bool:
        return True

    def _rank(self, prefix: PrefixOutput, state: Tensor, actions: Tensor) -> Tensor:
        return self.learner.q_value(prefix, state, actions)
