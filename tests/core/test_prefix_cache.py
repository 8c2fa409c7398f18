"""Prefix-KV cache: hits and misses, LRU eviction under a budget, storage precision, order, stats."""

from __future__ import annotations

import pytest
import torch

from graft_core.config import CacheConfig
from graft_core.prefix_cache import PrefixKVCache
from graft_core.types import PrefixOutput

P_V, D, L, T, HD = 4, 8, 2, 10, 4


def frame_tensors(ids: list[int]) -> dict[str, torch.Tensor]:
    """Deterministic prefix tensors for frame ids (a stand-in for the frozen prefix)."""
    rows = []
    for i in ids:
        g = torch.Generator().manual_seed(i)
        rows.append(
            PrefixOutput(
                view_tokens={v: torch.randn(1, P_V, D, generator=g) for v in ("side", "wrist")},
                context=torch.randn(1, D, generator=g),
                keys=[torch.randn(1, 1, T, HD, generator=g) for _ in range(L)],
                values=[torch.randn(1, 1, T, HD, generator=g) for _ in range(L)],
                pad_mask=torch.arange(T).unsqueeze(0) < (i % T) + 1,
            ).to_tensors()
        )
    return {name: torch.cat([r[name] for r in rows]) for name in rows[0]}


class Prefix:
    """Counts how often, and for which frames, the cache asks for a computation."""

    def __init__(self) -> None:
        self.calls: list[list[int]] = []

    def fn(self, keys):
        def compute(positions: list[int]) -> dict[str, torch.Tensor]:
            ids = [keys[p][1] for p in positions]
            self.calls.append(ids)
            return frame_tensors(ids)

        return compute

    def get(self, cache: PrefixKVCache, ids: list[int], **kw) -> dict[str, torch.Tensor]:
        keys = [("ep", i) for i in ids]
        return cache.get_or_compute(keys, self.fn(keys), **kw)


FRAME_BYTES_BF16 = (2 * P_V * D + D + 2 * L * T * HD) * 2 + T  # bf16 values + bool pad mask


def test_hits_misses_order_and_duplicates():
    cache, prefix = PrefixKVCache(1 << 20, torch.float32), Prefix()
    out = prefix.get(cache, [3, 1, 3, 2])
    assert prefix.calls == [[3, 1, 2]]  # each distinct missing key once, in first-seen order
    assert cache.stats()["misses"] == 3 and cache.stats()["hits"] == 1
    out2 = prefix.get(cache, [2, 5, 3, 3, 1])
    assert prefix.calls[-1] == [5]
    assert (cache.hits, cache.misses) == (5, 4) and cache.hit_rate == pytest.approx(5 / 9)
    expected = frame_tensors([2, 5, 3, 3, 1])
    for name, x in expected.items():
        assert torch.equal(out2[name], x), name  # fp32 storage is exact, in the order of the keys
    assert torch.equal(out["k/1"], frame_tensors([3, 1, 3, 2])["k/1"])
    assert out2["pad_mask"].dtype == torch.bool and out2["context"].dtype == torch.float32
    assert len(cache) == 4 and ("ep", 5) in cache and ("ep", 9) not in cache
    # All resident now: no compute call at all.
    prefix.get(cache, [1, 1, 5])
    assert len(prefix.calls) == 2


def test_lru_eviction_under_a_small_budget():
    cache, prefix = PrefixKVCache(3 * FRAME_BYTES_BF16 + 10, torch.bfloat16), Prefix()
    prefix.get(cache, [0, 1, 2])
    assert cache.capacity == 3 and cache.stats()["bytes_per_frame"] == FRAME_BYTES_BF16
    prefix.get(cache, [0])  # 0 becomes the most recently used; 1 is now the oldest
    prefix.get(cache, [3])
    assert ("ep", 1) not in cache and all(("ep", i) in cache for i in (0, 2, 3))
    prefix.get(cache, [4, 5])
    assert [i for i in range(6) if ("ep", i) in cache] == [3, 4, 5]
    stats = cache.stats()
    assert stats["evictions"] == 3 and stats["entries"] == 3
    assert stats["bytes_used"] == 3 * FRAME_BYTES_BF16 <= stats["budget_bytes"]
    # More distinct new frames than the cache holds: still a correct result, and the cache stays full.
    out = prefix.get(cache, [6, 7, 8, 9, 6])
    expected = frame_tensors([6, 7, 8, 9, 6])
    assert torch.allclose(out["v/0"], expected["v/0"], rtol=1e-2, atol=1e-2)
    assert len(cache) == 3


def test_capacity_is_at_least_one_frame():
    cache, prefix = PrefixKVCache(1, torch.bfloat16), Prefix()
    out = prefix.get(cache, [1, 2, 1])
    assert cache.capacity == 1 and len(cache) == 1
    assert torch.equal(out["view/side"][0], out["view/side"][2])


def test_bf16_storage_round_trip_is_close_and_served_consistently():
    cache, prefix = PrefixKVCache(1 << 20, torch.bfloat16), Prefix()
    fresh = prefix.get(cache, [4, 8])
    hit = prefix.get(cache, [8, 4])
    exact = frame_tensors([8, 4])
    for name, x in exact.items():
        if x.dtype == torch.bool:
            assert torch.equal(hit[name], x)
            continue
        assert hit[name].dtype == torch.float32
        rel = (hit[name] - x).abs().max() / x.abs().max()
        assert 0 < rel < 1e-2, name  # bf16 keeps ~3 significant digits
        assert torch.equal(fresh[name].flip(0), hit[name])  # a miss reads like a later hit
    assert prefix.get(cache, [4], out_dtype=torch.bfloat16)["context"].dtype == torch.bfloat16


def test_stats_clear_and_config():
    cache = PrefixKVCache.from_config(CacheConfig(budget_mb=1.0, storage_dtype="float16"))
    assert cache.storage_dtype == torch.float16 and cache.budget_bytes == 2**20 and cache.capacity is None
    prefix = Prefix()
    prefix.get(cache, list(range(5)))
    stats = cache.stats()
    per_frame = (2 * P_V * D + D + 2 * L * T * HD) * 2 + T
    assert stats["bytes_per_frame"] == per_frame
    assert stats["bytes_used"] == 5 * per_frame
    assert stats["capacity"] == 2**20 // per_frame
    assert stats["bytes_allocated"] == stats["capacity"] * per_frame <= 2**20
    cache.clear()
    assert len(cache) == 0 and cache.capacity is None
    prefix.get(cache, [0])
    assert prefix.calls[-1] == [0] and cache.misses == 6


def test_compute_with_wrong_shape_is_rejected():
    cache, prefix = PrefixKVCache(1 << 20, torch.bfloat16), Prefix()
    prefix.get(cache, [0])
    with pytest.raises(ValueError, match="context"):
        cache.get_or_compute([("ep", 1)], lambda pos: {**frame_tensors([1]), "context": torch.zeros(1, D + 1)})
