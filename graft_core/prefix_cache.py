"""Prefix-KV cache: frozen-prefix states of replay frames, computed once and reused by the learner.

The prefix is frozen during adaptation, so the states the trainable pathway reads from it (per-view
tokens X^v, pooled context c, the keys/values of every prefix layer, the pad mask: the flat dict of
`PrefixOutput.to_tensors()`) depend only on the frame. The learner asks for them by replay frame
key; missing frames are computed in one batched call and stored in a low-precision dtype under a
memory budget, least recently used frames evicted first.

Live observations are never served from it: the actor always runs a fresh prefix forward pass, and
only replay frame keys come here.

Storage is one preallocated slab per field, (capacity, *frame_shape), allocated on the first insert
from the first tensors' shapes and device, with capacity = budget // bytes_per_frame (at least 1).
A lookup of cached frames is one `index_select` per field and a dtype cast. Every value handed out
has passed through the storage dtype, so a frame reads the same whether it was just computed or hit.
"""

from __future__ import annotations

import threading
from collections import OrderedDict
from collections.abc import Callable, Sequence

import torch
from torch import Tensor

from graft_core.config import CacheConfig
from graft_core.types import FrameKey

ComputeFn = Callable[[list[int]], dict[str, Tensor]]

STORAGE_DTYPES: dict[str, torch.dtype] = {
    "bfloat16": torch.bfloat16,
    "float16": torch.float16,
    "float32": torch.float32,
}


class PrefixKVCache:
    """LRU cache FrameKey -> prefix tensors, in slab tensors under a byte budget; thread-safe."""

    def __init__(
        self, budget_bytes: int, storage_dtype: torch.dtype = torch.bfloat16, max_frames: int | None = None
    ) -> None:
        if budget_bytes <= 0:
            raise ValueError(f"budget_bytes must be positive, got {budget_bytes}")
        if not storage_dtype.is_floating_point:
            raise ValueError(f"storage_dtype must be a floating dtype, got {storage_dtype}")
        self.budget_bytes = int(budget_bytes)
        self.max_frames = max_frames  # no more slots than this, whatever the budget would hold
        self.storage_dtype = storage_dtype
        self._lock = threading.Lock()
        self._slabs: dict[str, Tensor] | None = None  # field -> (capacity, *frame_shape)
        self._bytes_per_frame = 0
        self._capacity: int | None = None
        self._slots: OrderedDict[FrameKey, int] = OrderedDict()  # LRU order: oldest first
        self._free: list[int] = []
        self.hits = 0
        self.misses = 0
        self.evictions = 0
        self.supplied = 0  # frames stored by `put`, computed outside the cache

    @classmethod
    def from_config(cls, config: CacheConfig) -> PrefixKVCache:
        return cls(int(config.budget_mb * 2**20), STORAGE_DTYPES[config.storage_dtype], config.frames)

    def __len__(self) -> int:
        return len(self._slots)

    def __contains__(self, key: FrameKey) -> bool:
        return key in self._slots

    @property
    def capacity(self) -> int | None:
        """Frames the budget holds; None until the first insert fixes the frame size."""
        return self._capacity

    @property
    def hit_rate(self) -> float:
        total = self.hits + self.misses
        return self.hits / total if total else 0.0

    def stats(self) -> dict:
        with self._lock:
            return {
                "hits": self.hits,
                "misses": self.misses,
                "evictions": self.evictions,
                "supplied": self.supplied,
                "hit_rate": self.hit_rate,
                "entries": len(self._slots),
                "capacity": self._capacity,
                "bytes_per_frame": self._bytes_per_frame,
                "bytes_used": len(self._slots) * self._bytes_per_frame,
                "bytes_allocated": (self._capacity or 0) * self._bytes_per_frame,
                "budget_bytes": self.budget_bytes,
            }

    def clear(self) -> None:
        """Drop every entry and release the slabs (e.g. after the prefix changed); counters stay."""
        with self._lock:
            self._slots.clear()
            self._free = []
            self._slabs = None
            self._capacity = None
            self._bytes_per_frame = 0

    def get_or_compute(
        self, keys: Sequence[FrameKey], compute: ComputeFn, out_dtype: torch.dtype = torch.float32
    ) -> dict[str, Tensor]:
        """Prefix tensors for `keys`, in their order, floating fields cast to `out_dtype`.

        `compute(positions)` must return the tensors (batch first) of the frames at those positions
        of `keys`, in that order; it is called at most once, with the first position of every
        distinct missing key. Counting: each distinct missing key is one miss, every other
        position (including repeats of a key computed in this call) a hit.
        """
        with self._lock:
            slots = self._slots
            hit_slot: list[int] = []
            hit_pos: list[int] = []
            miss_pos: list[int] = []  # first position of each distinct missing key
            miss_row: dict[FrameKey, int] = {}  # missing key -> its row in the computed batch
            row_of_pos: list[int] = []  # for every position of a missing key: its computed row
            row_pos: list[int] = []
            for pos, key in enumerate(keys):
                slot = slots.get(key)
                if slot is not None:
                    slots.move_to_end(key)
                    hit_slot.append(slot)
                    hit_pos.append(pos)
                    continue
                row = miss_row.get(key)
                if row is None:
                    row = miss_row[key] = len(miss_pos)
                    miss_pos.append(pos)
                row_of_pos.append(row)
                row_pos.append(pos)
            self.misses += len(miss_pos)
            self.hits += len(keys) - len(miss_pos)

            if not miss_pos:  # the hot path: everything resident
                assert self._slabs is not None
                index = torch.tensor(hit_slot, dtype=torch.long, device=self._device)
                return {name: _cast(slab.index_select(0, index), out_dtype) for name, slab in self._slabs.items()}

            computed = self._store_form(compute(list(miss_pos)), len(miss_pos))
            out = self._assemble(len(keys), hit_pos, hit_slot, row_pos, row_of_pos, computed)
            self._insert(list(miss_row), computed)
            return {name: _cast(x, out_dtype) for name, x in out.items()}

    def put(self, keys: Sequence[FrameKey], tensors: dict[str, Tensor]) -> int:
        """Store frames whose prefix outputs were computed elsewhere (the actor's live pass), batch first in
        the order of `keys`; keys already held are left as they are. Returns how many were stored (counted in
        `supplied`, neither a hit nor a miss)."""
        with self._lock:
            rows, new_keys = [], []
            for row, key in enumerate(keys):
                if key not in self._slots and key not in new_keys:
                    rows.append(row)
                    new_keys.append(key)
            if not rows:
                return 0
            index = torch.tensor(rows, dtype=torch.long)
            picked = {name: x.index_select(0, index.to(x.device)) for name, x in tensors.items()}
            self._insert(new_keys, self._store_form(picked, len(rows)))
            self.supplied += len(rows)
            return len(rows)

    # Internals (called with the lock held).

    @property
    def _device(self) -> torch.device:
        assert self._slabs is not None
        return next(iter(self._slabs.values())).device

    def _store_form(self, tensors: dict[str, Tensor], n: int) -> dict[str, Tensor]:
        """Check the computed batch and cast it to the storage dtype (bool stays bool)."""
        if self._slabs is None:
            self._allocate(tensors)
        assert self._slabs is not None
        if tensors.keys() != self._slabs.keys():
            raise ValueError(f"compute returned fields {sorted(tensors)}; the cache holds {sorted(self._slabs)}")
        out = {}
        for name, x in tensors.items():
            slab = self._slabs[name]
            if x.shape[0] != n or x.shape[1:] != slab.shape[1:]:
                raise ValueError(f"field {name!r}: expected ({n}, {tuple(slab.shape[1:])}), got {tuple(x.shape)}")
            out[name] = x.detach().to(device=slab.device, dtype=slab.dtype)
        return out

    def _allocate(self, tensors: dict[str, Tensor]) -> None:
        dtypes = {name: _storage_dtype(x, self.storage_dtype) for name, x in tensors.items()}
        per_frame = sum(
            x[0].numel() * torch.empty((), dtype=dtypes[name]).element_size() for name, x in tensors.items()
        )
        capacity = max(1, self.budget_bytes // max(per_frame, 1))
        if self.max_frames is not None:
            capacity = max(1, min(capacity, self.max_frames))
        self._slabs = {
            name: torch.empty((capacity, *x.shape[1:]), dtype=dtypes[name], device=x.device)
            for name, x in tensors.items()
        }
        self._bytes_per_frame = per_frame
        self._capacity = capacity
        self._free = list(range(capacity - 1, -1, -1))  # pop() hands out slot 0 first

    def _assemble(
        self,
        batch: int,
        hit_pos: list[int],
        hit_slot: list[int],
        row_pos: list[int],
        row_of_pos: list[int],
        computed: dict[str, Tensor],
    ) -> dict[str, Tensor]:
        """The result in storage form: cached rows from the slabs, the rest from `computed`."""
        assert self._slabs is not None
        device = self._device
        if not hit_pos and row_of_pos == list(range(batch)):
            return computed  # all distinct and all new: the computed batch is already in key order
        hit_pos_t = torch.tensor(hit_pos, dtype=torch.long, device=device)
        hit_slot_t = torch.tensor(hit_slot, dtype=torch.long, device=device)
        row_pos_t = torch.tensor(row_pos, dtype=torch.long, device=device)
        row_t = torch.tensor(row_of_pos, dtype=torch.long, device=device)
        out = {}
        for name, slab in self._slabs.items():
            x = torch.empty((batch, *slab.shape[1:]), dtype=slab.dtype, device=device)
            if hit_pos:
                x.index_copy_(0, hit_pos_t, slab.index_select(0, hit_slot_t))
            x.index_copy_(0, row_pos_t, computed[name].index_select(0, row_t))
            out[name] = x
        return out

    def _insert(self, new_keys: list[FrameKey], computed: dict[str, Tensor]) -> None:
        """Write the computed frames into free slots, evicting least recently used frames."""
        assert self._slabs is not None and self._capacity is not None
        rows = list(range(len(new_keys)))
        if len(rows) > self._capacity:  # more new frames than the cache holds: keep the last ones
            rows = rows[-self._capacity :]
        slot_list = []
        for row in rows:
            if not self._free:
                _, slot = self._slots.popitem(last=False)
                self._free.append(slot)
                self.evictions += 1
            slot = self._free.pop()
            self._slots[new_keys[row]] = slot
            slot_list.append(slot)
        device = self._device
        slot_t = torch.tensor(slot_list, dtype=torch.long, device=device)
        row_t = torch.tensor(rows, dtype=torch.long, device=device)
        for name, slab in self._slabs.items():
            slab.index_copy_(0, slot_t, computed[name].index_select(0, row_t))


def _storage_dtype(x: Tensor, storage: torch.dtype) -> torch.dtype:
    return storage if x.is_floating_point() else x.dtype


def _cast(x: Tensor, out_dtype: torch.dtype) -> Tensor:
    return x.to(out_dtype) if x.is_floating_point() else x
