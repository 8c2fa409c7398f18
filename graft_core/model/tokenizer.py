"""A hashed word tokenizer for instructions: stable across runs, no vocabulary file to download."""

from __future__ import annotations

import re
import zlib

import torch
from torch import Tensor

PAD_ID = 0
BOS_ID = 1
_RESERVED = 2
_WORD = re.compile(r"[a-z0-9]+")


def tokenize(texts: list[str], vocab_size: int, max_tokens: int) -> tuple[Tensor, Tensor]:
    """Token ids (B, max_tokens) int64 and a mask (B, max_tokens) bool of real tokens.

    Words are hashed with CRC32 so the same instruction always gives the same ids; a
    real backbone replaces this with its own tokenizer behind the prefix interface.
    """
    ids = torch.full((len(texts), max_tokens), PAD_ID, dtype=torch.int64)
    for row, text in enumerate(texts):
        words = _WORD.findall(text.lower())[: max_tokens - 1]
        hashed = [BOS_ID] + [_RESERVED + zlib.crc32(w.encode()) % (vocab_size - _RESERVED) for w in words]
        ids[row, : len(hashed)] = torch.tensor(hashed)
    return ids, ids != PAD_ID
