"""Where the learner gets prefix outputs for replay frames: fresh, cached, or fully resident.

- FreshPrefix recomputes the frozen prefix for every sampled frame (cache off).
- CachedPrefix serves frames from the prefix-KV cache and computes only the misses (cache on).
- ResidentPrefix holds every frame's prefix output in fp32 memory ahead of time: the ceiling
  any cache can reach, used by the learner benchmark.
Live observations never come through here: the actor always runs the prefix fresh.
"""

from __future__ import annotations

import abc
import time
from collections.abc import Sequence

import torch

from graft_core.model.obs import batch_from_frames
from graft_core.model.policy import GraftPolicy
from graft_core.precision import bf16_autocast_is_fast
from graft_core.prefix_cache import PrefixKVCache
from graft_core.replay.frames import FrameStore
from graft_core.types import FrameKey, PrefixOutput


class PrefixSource(abc.ABC):
    @abc.abstractmethod
    def get(self, keys: Sequence[FrameKey]) -> PrefixOutput:
        """Prefix outputs (fp32) of replay frames `keys`, in that order."""

    def stats(self) -> dict[str, float]:
        return {}


class FreshPrefix(PrefixSource):
    """`bf16=True` gives outputs of bfloat16 precision (cast back to fp32), as the cache stores them, so a
    miss and a later hit of the same frame carry the same values. The prefix then runs under bf16
    autocast (about 1.8x faster) on hardware with bf16 math; elsewhere, where the autocast would be
    ~100x slower (graft_core.precision), in float32 with the outputs rounded to bf16."""

    def __init__(
        self, policy: GraftPolicy, frames: FrameStore, device: torch.device | str = "cpu", bf16: bool = False
    ) -> None:
        self.policy, self.frames, self.device, self.bf16 = policy, frames, device, bf16
        self.autocast = bf16 and bf16_autocast_is_fast(torch.device(device).type)

    def get(self, keys: Sequence[FrameKey]) -> PrefixOutput:
        obs = batch_from_frames(self.frames.get(keys), self.policy.cfg.prefix, self.device)
        device_type = torch.device(self.device).type
        with torch.autocast(device_type, dtype=torch.bfloat16, enabled=self.autocast):
            out = self.policy.encode(obs)
        return out.to(torch.bfloat16).to(torch.float32) if self.bf16 else out


class CachedPrefix(PrefixSource):
    def __init__(self, fresh: FreshPrefix, cache: PrefixKVCache) -> None:
        self.fresh, self.cache = fresh, cache
        self.miss_seconds = 0.0  # spent running the prefix for frames the cache did not hold

    def get(self, keys: Sequence[FrameKey]) -> PrefixOutput:
        keys = list(keys)

        def compute(positions: list[int]) -> dict[str, torch.Tensor]:
            start = time.perf_counter()
            out = self.fresh.get([keys[i] for i in positions]).to_tensors()
            self.miss_seconds += time.perf_counter() - start
            return out

        return PrefixOutput.from_tensors(self.cache.get_or_compute(keys, compute, out_dtype=torch.float32))

    def prefill(self, keys: Sequence[FrameKey], tensors: dict[str, torch.Tensor]) -> int:
        """Frames whose prefix the actor already ran (`PrefixOutput.to_tensors()` form, batch first): stored as
        they are, so no update runs the prefix for them. Returns how many were new to the cache."""
        return self.cache.put(list(keys), tensors)

    def stats(self) -> dict[str, float]:
        figures = {f"cache/{k}": float(v) for k, v in self.cache.stats().items() if isinstance(v, (int, float))}
        return {**figures, "cache/miss_seconds": self.miss_seconds}


class ResidentPrefix(PrefixSource):
    """Every frame precomputed into one fp32 table; a lookup is one gather per tensor."""

    def __init__(self, fresh: FreshPrefix, keys: Sequence[FrameKey], chunk: int = 64) -> None:
        self.row = {k: i for i, k in enumerate(keys)}
        parts = [fresh.get(list(keys[i : i + chunk])).to_tensors() for i in range(0, len(keys), chunk)]
        self.table = {name: torch.cat([p[name] for p in parts]) for name in parts[0]}

    def get(self, keys: Sequence[FrameKey]) -> PrefixOutput:
        index = torch.tensor([self.row[k] for k in keys])
        return PrefixOutput.from_tensors({n: t.index_select(0, index) for n, t in self.table.items()})
