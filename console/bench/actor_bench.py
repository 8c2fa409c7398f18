"""Chunk latency at batch 1 (what the actor pays per replan): prefix and head separately, CP vs FM."""

from __future__ import annotations

import statistics
import time

import numpy as np
import torch

from graft_core.config import method_config
from graft_core.model.obs import batch_from_observations
from graft_core.model.policy import GraftPolicy
from graft_core.synthetic import synthetic_episode


def _median_ms(fn, repeats: int) -> float:
    fn()  # warm-up
    samples = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        samples.append((time.perf_counter() - start) * 1000.0)
    return statistics.median(samples)


@torch.no_grad()
def time_method(method: str, repeats: int) -> dict:
    """Median milliseconds of the prefix, the head and the whole chunk for one method at batch 1."""
    cfg = method_config(method)
    torch.manual_seed(0)
    policy = GraftPolicy(cfg.model).eval()
    episode = synthetic_episode("bench", 1, cfg.model.prefix, np.random.default_rng(0))
    obs = batch_from_observations(episode.observations[:1], cfg.model.prefix)
    prefix = policy.encode(obs)
    return {
        "method": method,
        "head": cfg.model.expert.head,
        "steps_k": policy.head.num_steps,
        "prefix_ms": _median_ms(lambda: policy.encode(obs), repeats),
        "head_ms": _median_ms(lambda: policy.act(prefix, obs.state), repeats),
        "chunk_ms": _median_ms(lambda: policy.infer(obs), repeats),
    }


def run_actor_benchmark(
    repeats: int = 50, threads: int = 1, methods: tuple[str, ...] = ("rl-fm", "rl-cp", "graft")
) -> dict:
    """Chunk latency for each method; the consistency head's target is <= 50 ms."""
    torch.set_num_threads(threads)
    rows = [time_method(m, repeats) for m in methods]
    cp = [r for r in rows if r["head"] == "consistency"]
    return {
        "threads": threads,
        "repeats": repeats,
        "rows": rows,
        "target_cp_chunk_at_most_50ms": all(r["chunk_ms"] <= 50.0 for r in cp),
    }


def format_actor_table(result: dict) -> str:
    lines = [
        f"Chunk latency at batch 1 ({result['threads']} thread(s), median of {result['repeats']}; "
        "chunk = prefix + anchors + head, with attention kept for the console)",
        f"{'method':<14}{'head':<13}{'K':>3}{'prefix ms':>12}{'head ms':>10}{'chunk ms':>11}",
    ]
    for r in result["rows"]:
        lines.append(
            f"{r['method']:<14}{r['head']:<13}{r['steps_k']:>3}{r['prefix_ms']:>12.2f}{r['head_ms']:>10.2f}{r['chunk_ms']:>11.2f}"
        )
    lines.append(f"target CP chunk <= 50 ms: {'met' if result['target_cp_chunk_at_most_50ms'] else 'NOT met'}")
    return "\n".join(lines)
