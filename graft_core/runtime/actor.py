"""The actor of Algorithm 1: sample a chunk, execute its first e actions, replan.

It owns its own copy of the policy and loads the learner's newest published weights at each
episode start, so acting never waits on a learner update. Live observations always run the
prefix fresh (never through the replay cache).

A paced loop calls `prepare(obs)` after a step, before it waits for the next control period: the chunk
the next `act(obs)` would sample is computed then, in the wait, so a replan never lengthens the period
it starts. The chunk is the same one `act` would have sampled (same observation, weights and generator
state); one that is dropped unused (a person takes over, the episode resets) gives the generator its
state back, so a loop that prepares acts exactly as one that does not.
"""

from __future__ import annotations

import collections
import time
import warnings
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor

from graft_core.model.critics import ChunkValue
from graft_core.model.obs import batch_from_observations
from graft_core.model.policy import GraftPolicy, PolicyOutput
from graft_core.publisher import WeightPublisher
from graft_core.types import ObsBatch, PrefixOutput


@dataclass
class ChunkInfo:
    """What the console shows about the chunk in use."""

    step: int  # env step at which it was sampled
    actions: np.ndarray  # (H, A)
    attention: dict[str, np.ndarray]  # view -> (N, P): raw anchor attention A^v, or (1, P) action-token attention
    attention_kind: str  # "anchors" or "action tokens (final layer)"
    latency_s: float
    value: float | None = None  # the critics' mean Q of this chunk (None until the actor holds their weights)
    candidates: int = 1  # how many samples it was chosen from by that value (1: the policy's one sample)


class ChunkActor:
    def __init__(
        self,
        policy: GraftPolicy,
        execute_steps: int,
        seed: int = 0,
        device: str = "cpu",
        value: ChunkValue | None = None,
        candidates: int = 1,
    ) -> None:
        """`value`: the run's critics, loaded from the learner's snapshots, to value each chunk sampled.
        `candidates` > 1: value-guided selection (ActorConfig.candidates), once those critics are ready."""
        if not 1 <= execute_steps <= policy.cfg.expert.horizon:
            raise ValueError(f"execute_steps must be in [1, {policy.cfg.expert.horizon}], got {execute_steps}")
        if candidates < 1:
            raise ValueError(f"candidates must be >= 1, got {candidates}")
        self.policy = policy.eval()
        self.execute_steps, self.device, self.value, self.candidates = execute_steps, device, value, candidates
        self.generator = torch.Generator(device=device).manual_seed(seed)
        self.queue: collections.deque[np.ndarray] = collections.deque()
        self.policy_version = 0
        self.refused: str | None = None  # why the last refused weight snapshot was refused
        self.refused_version = -1
        self.last_chunk: ChunkInfo | None = None
        self.steps = 0
        # A chunk computed ahead by `prepare`: the observation it was made from, the generator state before it,
        # and the chunk.
        self._prepared: tuple[dict, torch.Tensor, ChunkInfo] | None = None
        # (seconds, prepared ahead) of the recent chunks taken up: what `graft bench console` reports.
        self.recent_plans: collections.deque[tuple[float, bool]] = collections.deque(maxlen=600)
        # Called with every chunk sampled, in the caller's thread while the environment is still in the state
        # of the chunk's observation (the console measures the anchors' attention on the task's regions).
        self.chunk_listeners: list[Callable[[ChunkInfo], None]] = []
        self._encoded: tuple[dict, ObsBatch, PrefixOutput] | None = None  # the last observation's prefix pass

    def load_latest(self, publisher: WeightPublisher) -> bool:
        """Load the newest published weights if there are any newer than ours. A snapshot that does not fit
        the policy (other names or shapes, non-finite values) is refused: the actor keeps its weights, and
        `refused` says why."""
        snapshot = publisher.latest(newer_than=max(self.policy_version, self.refused_version))
        if snapshot is None:
            return False
        self._drop_prepared()  # it was sampled with the weights being replaced
        try:
            self.policy.load_trainable_state_dict(snapshot.state)
        except (ValueError, RuntimeError) as err:
            self.refused_version = snapshot.version
            kept = self.policy_version
            self.refused = f"weights of version {snapshot.version} refused, keeping version {kept}: {err}"
            warnings.warn(self.refused, stacklevel=2)
            return False
        self.policy_version = snapshot.version
        if self.value is not None and snapshot.critic is not None:
            try:
                self.value.load(snapshot.critic, ready=snapshot.critics_ready)
            except (ValueError, RuntimeError) as err:  # the policy's weights stand; the chunks go unvalued
                warnings.warn(f"critic weights of version {snapshot.version} refused: {err}", stacklevel=2)
        return True

    def reset(self) -> None:
        self._drop_prepared()
        self.queue.clear()
        self.steps = 0

    def interrupt(self) -> None:
        """Drop the queued actions (a person took over): the policy replans when it acts again."""
        self._drop_prepared()
        self.queue.clear()

    @torch.no_grad()
    def act(self, obs: dict) -> np.ndarray:
        if not self.queue:
            ahead = self._prepared is not None and self._prepared[0] is obs
            if ahead:
                info, self._prepared = self._prepared[2], None
            else:
                self._drop_prepared()  # made from another observation: sample again from the same state
                info = self._plan(obs)
            self.queue.extend(info.actions[: self.execute_steps])
            self.last_chunk = info
            self.recent_plans.append((info.latency_s, ahead))
        self.steps += 1
        return self.queue.popleft()

    @torch.no_grad()
    def prepare(self, obs: dict) -> None:
        """Sample now the chunk that `act(obs)` will need (nothing when the queue still has actions or a chunk
        is already prepared). It becomes `last_chunk` when `act` takes it up."""
        if self.queue or self._prepared is not None:
            return
        state = self.generator.get_state()
        self._prepared = (obs, state, self._plan(obs))

    def _drop_prepared(self) -> None:
        if self._prepared is not None:
            self.generator.set_state(self._prepared[1])
            self._prepared = None

    @torch.no_grad()
    def encode(self, obs: dict, dtype: torch.dtype = torch.bfloat16) -> dict[str, Tensor]:
        """The prefix pass of `obs` in replay's form (`PrefixOutput.to_tensors()`, batch of 1, floating fields
        in `dtype`, on the CPU), for the learner's cache; a chunk sampled from the same observation reuses it."""
        _, prefix = self._encoded_prefix(obs)
        return {n: (t.to(dtype) if t.is_floating_point() else t).cpu() for n, t in prefix.to_tensors().items()}

    def _encoded_prefix(self, obs: dict) -> tuple[ObsBatch, PrefixOutput]:
        if self._encoded is None or self._encoded[0] is not obs:
            batch = batch_from_observations([obs], self.policy.cfg.prefix, self.device)
            self._encoded = (obs, batch, self.policy.encode(batch))
        return self._encoded[1], self._encoded[2]

    def _plan(self, obs: dict) -> ChunkInfo:
        """A chunk for `obs` (its actions (H, A)) with what the console shows of it."""
        start = time.perf_counter()
        batch, prefix = self._encoded_prefix(obs)
        out, row = self._sample(batch, prefix)
        chunk = out.actions[row].cpu().numpy()  # (H, A)
        attention = {v: a[row].cpu().numpy() for v, a in self.policy.patch_attention(out).items()}
        kind = "anchors" if out.anchors is not None else "action tokens (final layer)"
        value = None if self.value is None else self.value(prefix, batch.state, out.actions[row : row + 1])
        value = None if value is None else float(value[0])
        latency = time.perf_counter() - start
        info = ChunkInfo(self.steps, chunk, attention, kind, latency, value, candidates=int(out.actions.shape[0]))
        for listener in self.chunk_listeners:
            listener(info)
        return info

    def _sample(self, batch: ObsBatch, prefix: PrefixOutput) -> tuple[PolicyOutput, int]:
        """Chunks for the one observation in `batch` (its prefix pass: `prefix`), and the row of them to run:
        one sample (row 0) unless there are candidates to choose from and critics to choose with."""
        n = self.candidates if self._can_rank() else 1
        if n == 1:
            return self.policy.act(prefix, batch.state, generator=self.generator, return_attention=True), 0
        tiled = prefix.repeat_interleave(n)
        state = batch.state.repeat_interleave(n, dim=0)  # (N, 8)
        out = self.policy.act(tiled, state, generator=self.generator, return_attention=True)  # actions (N, H, A)
        return out, int(self._rank(tiled, state, out.actions).argmax())

    def _can_rank(self) -> bool:
        return self.value is not None and self.value.ready

    def _rank(self, prefix: PrefixOutput, state: Tensor, actions: Tensor) -> Tensor:
        """The value (N,) by which candidate chunks (N, H, A) at one state are chosen."""
        return self.value(prefix, state, actions)
