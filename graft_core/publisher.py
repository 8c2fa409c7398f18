"""Hands the learner's newest trainable weights to the actor without blocking either thread."""

from __future__ import annotations

import threading
from dataclasses import dataclass

from torch import Tensor


@dataclass(frozen=True)
class WeightSnapshot:
    version: int  # the learner iteration at which they were published (plus a resumed run's offset)
    state: dict[str, Tensor]  # detached copies; never mutated after publication
    # The critics' weights at the same iteration (the console shows their value of the chunk in use).
    critic: dict[str, Tensor] | None = None
    # Whether the learner trusts those critics to rank chunks (its Q gate open, its critic warm-up over).
    critics_ready: bool = False


class WeightPublisher:
    """The learner publishes a copied snapshot; the actor takes the newest at an episode start.

    The copy is made before the lock is taken, and the lock only swaps a reference, so neither
    side waits on the other's tensors.
    """

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._latest: WeightSnapshot | None = None

    def publish(
        self,
        state: dict[str, Tensor],
        version: int,
        critic: dict[str, Tensor] | None = None,
        critics_ready: bool = False,
    ) -> None:
        snapshot = WeightSnapshot(version=version, state=state, critic=critic, critics_ready=critics_ready)
        with self._lock:
            self._latest = snapshot

    def latest(self, newer_than: int = -1) -> WeightSnapshot | None:
        """The newest snapshot if its version is above `newer_than`, else None."""
        with self._lock:
            snapshot = self._latest
        if snapshot is None or snapshot.version <= newer_than:
            return None
        return snapshot
