"""Whether bfloat16 autocast pays on this machine.

bf16 autocast speeds the prefix up only where the hardware does bf16 matrix math (AVX512-BF16/AMX
CPUs, recent GPUs). Elsewhere oneDNN emulates it: on an AVX2 CPU a (4608, 256) x (256, 1024) matmul
took 2.27 s under bf16 autocast against 16 ms in float32, so the autocast must stay off there.
"""

from __future__ import annotations

import functools

import torch


@functools.cache
def bf16_autocast_is_fast(device_type: str = "cpu") -> bool:
    """True where bfloat16 autocast runs on native bf16 hardware for `device_type` ("cpu" or "cuda")."""
    if device_type == "cuda":
        return torch.cuda.is_available() and torch.cuda.is_bf16_supported()
    if device_type == "cpu":
        return bool(torch.ops.mkldnn._is_mkldnn_bf16_supported())
    return False
