"""Chunk latency at batch 1 (what the actor pays per replan): prefix and head separately, CP vs FM."""

from __future__ import annotations

import statistics
import time

import numpy as np
import torch

from console.bench.backbone import BackboneChoice
from graft_core.config import method_config
from graft_core.model.obs import batch_from_observations
from graft_core.synthetic import synthetic_episode


def _median_ms(fn, repeats: int) -> float:
    fn()  # warm-up
    samples = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        samples.append((time.perf_counter() - start) * 1000.0)
    return statistics.median(samples)


def _synchronized(fn, device: str):
    """`fn` that waits for the device's queued work, so its time is the work's and not the launch's."""
    if not device.startswith("cuda"):
        return fn

    def call():
        fn()
        torch.cuda.synchronize(device)

    return call


@torch.no_grad()
def time_method(method: str, repeats: int, backbone: BackboneChoice | None = None) -> dict:
    """Median milliseconds of the prefix, the head and the whole chunk for one method at batch 1."""
    backbone = backbone or BackboneChoice()
    policy, model_cfg = backbone.policy(method_config(method).model, seed=0)
    policy.eval()
    episode = synthetic_episode("bench", 1, model_cfg.prefix, np.random.default_rng(0))
    obs = batch_from_observations(episode.observations[:1], model_cfg.prefix, backbone.device)
    prefix = policy.encode(obs)
    device = backbone.device
    return {
        "method": method,
        "head": model_cfg.expert.head,
        "steps_k": policy.head.num_steps,
        "prefix_ms": _median_ms(_synchronized(lambda: policy.encode(obs), device), repeats),
        "head_ms": _median_ms(_synchronized(lambda: policy.act(prefix, obs.state), device), repeats),
        "chunk_ms": _median_ms(_synchronized(lambda: policy.infer(obs), device), repeats),
    }


def run_actor_benchmark(
    repeats: int = 50,
    threads: int = 1,
    methods: tuple[str, ...] = ("rl-fm", "rl-cp", "graft"),
    backbone: BackboneChoice | None = None,
) -> dict:
    """Chunk latency for each method; the consistency head's target is <= 50 ms (on the embedded prefix)."""
    backbone = backbone or BackboneChoice()
    torch.set_num_threads(threads)
    rows = [time_method(m, repeats, backbone) for m in methods]
    cp = [r for r in rows if r["head"] == "consistency"]
    return {
        "threads": threads,
        "repeats": repeats,
        "backbone": backbone.label,
        "device": backbone.device,
        "rows": rows,
        "target_cp_chunk_at_most_50ms": all(r["chunk_ms"] <= 50.0 for r in cp),
    }


def format_actor_table(result: dict) -> str:
    lines = [
        f"Chunk latency at batch 1, {result.get('backbone', 'embedded')} prefix on {result.get('device', 'cpu')} "
        f"({result['threads']} thread(s), median of {result['repeats']}; "
        "chunk = prefix + anchors + head, with attention kept for the console)",
        f"{'method':<14}{'head':<13}{'K':>3}{'prefix ms':>12}{'head ms':>10}{'chunk ms':>11}",
    ]
    for r in result["rows"]:
        lines.append(
            f"{r['method']:<14}{r['head']:<13}{r['steps_k']:>3}{r['prefix_ms']:>12.2f}{r['head_ms']:>10.2f}{r['chunk_ms']:>11.2f}"
        )
    lines.append(f"target CP chunk <= 50 ms: {'met' if result['target_cp_chunk_at_most_50ms'] else 'NOT met'}")
    return "\n".join(lines)
