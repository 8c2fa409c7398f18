"""The paper's Table 2 on this machine: learner throughput of RL-FM and RL-CP, prefix cache off and on.

Replay holds 946 online windows and 10 demonstrations' worth of demo windows (synthetic frames of the
real shapes: learner cost does not depend on pixel content). Each configuration starts from the same
seeded policy, warms up, then times `steps` learner iterations ("steady"). Warm-up is 3 iterations for
every configuration, and for cache on it continues until the cache holds 99% of the replay frames (the
cache fills lazily, from the learner's own misses). "Total learner (s)" covers warm-up and steady steps.
A "resident" row holds every frame's prefix output in fp32 memory ahead of time (computed before the
clock starts): the ceiling any cache can reach.

With `backbone` a PaliGemma (console/bench/backbone.py: pi0's shapes with random weights, or a local
checkpoint) the same rows are timed on it, with pi0's action expert widths; its replay may be made smaller
(`online_windows`, `demos`, `demo_length`) so that a CPU can warm the cache in minutes, and the cache is
sized to hold the whole replay whatever a frame's size.
"""

from __future__ import annotations

import dataclasses
import statistics
import time
from dataclasses import dataclass

import numpy as np
import torch

from console.bench.backbone import BackboneChoice
from graft_core.config import RunConfig, method_config
from graft_core.learner import Learner
from graft_core.prefix_source import FreshPrefix, ResidentPrefix
from graft_core.recipes import apply_recipe
from graft_core.replay.buffer import ReplayBuffers
from graft_core.synthetic import synthetic_episode

PAPER_STEADY_STEPS_PER_S = {
    ("rl-fm", "off"): 1.990,
    ("rl-fm", "on"): 6.300,
    ("rl-cp", "off"): 2.210,
    ("rl-cp", "on"): 21.960,
}
PAPER_SPEEDUPS = {"fm_cache": 3.17, "cp_cache": 9.94, "cp_vs_fm_cached": 3.49}
# The cache's speed-ups at pi0's size by FLOP count (docs/research/benchmarks.md): what the PaliGemma rows test.
PROJECTED_PI0_SPEEDUPS = {"fm_cache": 6.6, "cp_cache": 55.0}
ONLINE_WINDOWS = 946  # replay chunks in the paper's measurement
DEMOS = 10
WARMUP_STEPS = 3  # first-touch and allocator effects, for every configuration
WARM_COVERAGE = 0.99  # cache on: warm once this share of the replay frames is cached
MAX_WARMUP_STEPS = 400


@dataclass
class BenchRow:
    method: str
    steps_k: int  # expert passes per sampled chunk (K)
    cache: str  # "off", "on" or "resident"
    warmup_steps: int
    total_s: float
    steady_steps_per_s: float
    steady_s_per_step: float
    steady_hit_rate: float | None


@dataclass(frozen=True)
class ReplayShape:
    """The synthetic replay timed: online windows in episodes of 86 steps (the last one shorter), and
    demonstrations of `demo_length` steps."""

    online_windows: int = ONLINE_WINDOWS
    demos: int = DEMOS
    demo_length: int = 80


PAPER_REPLAY = ReplayShape()
EMBEDDED = BackboneChoice()


def build_buffers(cfg: RunConfig, seed: int = 0, shape: ReplayShape | None = None) -> ReplayBuffers:
    """`shape.online_windows` online windows (946: 11 successful episodes of 86 steps) and the demonstrations."""
    shape = shape or PAPER_REPLAY
    rng = np.random.default_rng(seed)
    buffers = ReplayBuffers.from_run_config(cfg)
    prefix_cfg = cfg.model.prefix
    for i in range(shape.demos):
        buffers.add_demonstration(synthetic_episode(f"demo{i}", shape.demo_length, prefix_cfg, rng, demonstration=True))
    per_episode, left, i = 86, shape.online_windows, 0
    while left > 0:
        length = min(per_episode, left)
        buffers.add_online_episode(synthetic_episode(f"online{i}", length, prefix_cfg, rng))
        left, i = left - length, i + 1
    held_out = len(buffers.heldout)  # a recipe that holds episodes out (`replay.holdout_every`) keeps them apart
    assert buffers.num_online + held_out == shape.online_windows, (buffers.num_online, held_out)
    return buffers


def run_config(
    method: str,
    cache: str,
    steps: int,
    batch_size: int,
    seed: int = 0,
    backbone: BackboneChoice = EMBEDDED,
    replay: ReplayShape = PAPER_REPLAY,
    recipe: str = "paper",
) -> BenchRow:
    # A recipe's whole iteration is timed: its critic warm-up is left out, so every timed step updates the actor.
    base = apply_recipe(method_config(method), recipe)
    policy, model_cfg = backbone.policy(base.model, seed)
    cfg = dataclasses.replace(
        base,
        seed=seed,
        model=model_cfg,
        cache=dataclasses.replace(base.cache, enabled=cache == "on"),
        replay=dataclasses.replace(base.replay, batch_size=batch_size),
        learner=dataclasses.replace(base.learner, publish_period=10**9, critic_warmup=0),
    )
    buffers = build_buffers(cfg, seed, replay)
    if backbone.backbone != "embedded":  # a frame's prefix states may be megabytes: hold the whole replay
        whole = dataclasses.replace(cfg.cache, budget_mb=2**20, frames=len(buffers.frames))
        cfg = dataclasses.replace(cfg, cache=whole)
    source = None
    if cache == "resident":
        keys = list(buffers.frames.keys())
        source = ResidentPrefix(FreshPrefix(policy, buffers.frames, backbone.device), keys)
    learner = Learner(policy, buffers, cfg, prefix_source=source, device=backbone.device)
    kv_cache = getattr(learner.prefix_source, "cache", None)
    num_frames = len(buffers.frames)
    start = time.perf_counter()
    warmup = 0
    while warmup < WARMUP_STEPS or (
        kv_cache is not None and len(kv_cache) < WARM_COVERAGE * num_frames and warmup < MAX_WARMUP_STEPS
    ):
        learner.step()
        warmup += 1
    hits_before = kv_cache.stats()["hits"] if kv_cache is not None else 0
    lookups_before = hits_before + (kv_cache.stats()["misses"] if kv_cache is not None else 0)
    times = [learner.step().seconds for _ in range(steps)]
    total = time.perf_counter() - start
    mean_step = statistics.fmean(times)
    hit_rate = None
    if kv_cache is not None:
        after = kv_cache.stats()
        hit_rate = (after["hits"] - hits_before) / max(after["hits"] + after["misses"] - lookups_before, 1)
    return BenchRow(
        method=method,
        steps_k=policy.head.num_steps,
        cache=cache,
        warmup_steps=warmup,
        total_s=total,
        steady_steps_per_s=1.0 / mean_step,
        steady_s_per_step=mean_step,
        steady_hit_rate=hit_rate,
    )


def run_learner_benchmark(
    steps: int,
    batch_size: int = 64,
    threads: int = 2,
    seed: int = 0,
    on_row=None,
    backbone: BackboneChoice = EMBEDDED,
    replay: ReplayShape = PAPER_REPLAY,
    recipe: str = "paper",
) -> dict:
    """All six configurations under `recipe`; `on_row(BenchRow)` is called as each one finishes."""
    torch.set_num_threads(threads)
    rows = []
    for method in ("rl-fm", "rl-cp"):
        for cache in ("off", "on", "resident"):
            rows.append(run_config(method, cache, steps, batch_size, seed, backbone, replay, recipe))
            if on_row is not None:
                on_row(rows[-1])
    by = {(r.method, r.cache): r for r in rows}

    def speed(m: str, c: str) -> float:
        return by[(m, c)].steady_steps_per_s

    speedups = {
        "fm_cache": speed("rl-fm", "on") / speed("rl-fm", "off"),
        "cp_cache": speed("rl-cp", "on") / speed("rl-cp", "off"),
        "cp_vs_fm_cached": speed("rl-cp", "on") / speed("rl-fm", "on"),
    }
    ceiling_ratio = {
        m: by[(m, "on")].steady_s_per_step / by[(m, "resident")].steady_s_per_step for m in ("rl-fm", "rl-cp")
    }
    result = {
        "steps": steps,
        "batch_size": batch_size,
        "threads": threads,
        "recipe": recipe,
        "backbone": backbone.label,
        "device": backbone.device,
        "replay": dataclasses.asdict(replay),
        "online_windows": replay.online_windows,
        "rows": [dataclasses.asdict(r) for r in rows],
        "speedups": speedups,
        "paper_speedups": PAPER_SPEEDUPS,
        "cache_on_over_resident": ceiling_ratio,
    }
    if backbone.backbone != "embedded":
        return {**result, "projected_pi0_speedups": PROJECTED_PI0_SPEEDUPS}
    return {
        **result,
        "targets": {
            "cache_on_within_1.15x_of_resident": all(v <= 1.15 for v in ceiling_ratio.values()),
            "cp_cached_3x_fm_cached": speedups["cp_vs_fm_cached"] >= 3.0,
            "cp_cached_at_least_2_steps_per_s": speed("rl-cp", "on") >= 2.0,
        },
    }


def format_learner_table(result: dict) -> str:
    replay = result.get("replay", {"demos": DEMOS})
    lines = [
        f"Learner throughput ({result.get('backbone', 'embedded')} prefix on {result.get('device', 'cpu')}): "
        f"recipe {result.get('recipe', 'paper')}, batch {result['batch_size']}, {result['steps']} steps, "
        f"{result['threads']} threads, "
        f"{result['online_windows']} online windows + {replay['demos']} demonstrations; "
        "total = warm-up + steady steps",
        f"{'Policy formulation':<20}{'Prefix KV cache':<17}{'warm-up':>8}{'Total learner (s)':>18}"
        f"{'Steady (steps/s)':>18}{'Steady (s/step)':>17}{'hit rate':>10}{'paper steps/s':>15}",
    ]
    for r in result["rows"]:
        label = f"{r['method'].upper()} (K={r['steps_k']})"
        paper = PAPER_STEADY_STEPS_PER_S.get((r["method"], r["cache"]))
        hit = "" if r["steady_hit_rate"] is None else f"{r['steady_hit_rate']:.2f}"
        lines.append(
            f"{label:<20}{r['cache']:<17}{r['warmup_steps']:>8}{r['total_s']:>18.3f}{r['steady_steps_per_s']:>18.3f}"
            f"{r['steady_s_per_step']:>17.4f}{hit:>10}{'' if paper is None else f'{paper:.3f}':>15}"
        )
    s, p = result["speedups"], result["paper_speedups"]
    projected = result.get("projected_pi0_speedups", {})
    beside = {k: f"; pi0 by FLOP count {projected[k]:g}x" if k in projected else "" for k in ("fm_cache", "cp_cache")}
    lines += [
        "",
        f"RL-FM cache on / off:        {s['fm_cache']:.2f}x (paper {p['fm_cache']}x{beside['fm_cache']})",
        f"RL-CP cache on / off:        {s['cp_cache']:.2f}x (paper {p['cp_cache']}x{beside['cp_cache']})",
        f"RL-CP vs RL-FM, cache on:    {s['cp_vs_fm_cached']:.2f}x (paper {p['cp_vs_fm_cached']}x)",
        "cache on / resident (s/step): "
        + ", ".join(f"{m} {v:.3f}x" for m, v in result["cache_on_over_resident"].items())
        + " (target <= 1.15x)",
    ]
    lines += [f"target {name}: {'met' if ok else 'NOT met'}" for name, ok in result.get("targets", {}).items()]
    return "\n".join(lines)
