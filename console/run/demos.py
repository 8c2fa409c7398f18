"""Recording scripted-expert demonstrations of a sim task as MCAP episode logs, with proposal masks.

Each episode is streamed to `<out>/<task>_demo_NNNNNN.mcap` (one file per episode, is_demonstration
true, reward 1 at success, terminated/truncated as the env reports them, failure mode in the step
and episode info). Only successful episodes are kept: a failed attempt's log is discarded and the
next seed is tried. Recording resumes: demonstrations already in the folder count, and seeds go on
after the last one used there.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import numpy as np

import sim
from graft_core.episode_log import (
    EXPERT_ACTION_KEY,
    EpisodeLogWriter,
    episode_log_path,
    list_episode_logs,
    read_episode_summary,
)
from graft_core.types import ProposalMasks

ProposalMode = Literal["noisy", "exact", "none"]
PROPOSAL_MODES: tuple[str, ...] = ("noisy", "exact", "none")
DEFAULT_NOISE = 0.1  # normalised action units: varied demonstrations, still almost always successful
STEP_INFO_KEYS = ("success", "failure_mode", "events", "clipped", "shaped")  # JSON-small env info kept per step


@dataclass
class DemoRecording:
    paths: list[Path]  # every demonstration now in the folder, in order
    recorded: int  # new in this call
    discarded: int  # failed expert attempts thrown away in this call
    seeds: list[int] = field(default_factory=list)  # seeds of the episodes recorded in this call


def demo_prefix(task: str) -> str:
    return f"{task}_demo"


def existing_demos(out_dir: str | Path, task: str) -> list[Path]:
    """This task's finished demonstration logs in out_dir, in order."""
    out_dir = Path(out_dir)
    if not out_dir.is_dir():
        return []
    return [p for p in list_episode_logs(out_dir) if p.name.startswith(demo_prefix(task) + "_")]


def _existing(out_dir: Path, task: str) -> tuple[list[Path], int | None]:
    """This task's demonstrations in out_dir and the last seed they used."""
    paths = existing_demos(out_dir, task)
    seeds = [read_episode_summary(p).meta.get("seed") for p in paths]
    seeds = [s for s in seeds if isinstance(s, int)]
    return paths, max(seeds) if seeds else None


def _proposals(env: sim.LabTask, mode: ProposalMode, rng: np.random.Generator) -> ProposalMasks:
    masks, valid = env.proposal_masks(noisy=mode == "noisy", rng=rng)
    return ProposalMasks(masks=masks, valid=valid)


def record_episode(
    env: sim.LabTask,
    path: Path,
    meta: dict,
    seed: int,
    noise: float,
    proposals: ProposalMode,
) -> tuple[bool, str | None]:
    """Roll the expert out from reset(seed) into the log at `path`; keep it on success, else discard it.

    Returns (success, failure mode).
    """
    obs, _ = env.reset(seed=seed)
    # The layout this seed gave the task's object groups (metres, planar), for pretraining's layout objective.
    layout = {group: [float(v) for v in offset] for group, offset in env.object_offsets.items()}
    expert = sim.make_expert(env, noise=noise, seed=seed)
    mask_rng = np.random.default_rng(seed)
    writer = EpisodeLogWriter(path, meta)
    try:
        t, info, terminated, truncated = 0, {}, False, False
        while not (terminated or truncated):
            action, clean_action = expert.act_labelled(obs)
            masks = _proposals(env, proposals, mask_rng) if proposals != "none" else None  # masks of s_t
            next_obs, reward, terminated, truncated, info = env.step(action)
            step_info = {k: info[k] for k in STEP_INFO_KEYS if k in info}
            step_info[EXPERT_ACTION_KEY] = clean_action.tolist()  # the label pretraining clones (DART)
            writer.write_step(t, obs, action, reward, False, step_info)
            if masks is not None:
                writer.write_proposals(t, masks)
            obs, t = next_obs, t + 1
        success = bool(info.get("success"))
        failure_mode = info.get("failure_mode")
        if not success:
            writer.discard()
            return False, failure_mode
        writer.write_final_observation(obs)
        if proposals != "none":
            writer.write_proposals(t, _proposals(env, proposals, mask_rng))
        episode_info = {key: meta[key] for key in ("task", "seed", "noise", "proposals", "randomize_range")}
        info = {**episode_info, "expert": "scripted", "layout": layout}
        writer.close(bool(terminated), bool(truncated), success=True, info=info)
        return True, None
    except BaseException:
        writer.discard()
        raise


def record_demos(
    task: str,
    n: int,
    out_dir: str | Path,
    seed: int = 0,
    noise: float = DEFAULT_NOISE,
    proposals: ProposalMode = "noisy",
    max_failures: int | None = None,
    progress: Callable[[int, int], None] | None = None,
    **task_options: object,
) -> DemoRecording:
    """Make `out_dir` hold n successful expert demonstrations of `task` (recording only the missing ones).

    Seeds run seed, seed + 1, ... (after the last seed already in the folder); each seed sets the
    object layout, the expert's action noise and the proposal noise. `task_options` are TaskConfig
    fields (image_size, patch_size, randomize_range, ...). `progress(recorded, discarded)` is called
    after every attempt. Raises RuntimeError after `max_failures` failed attempts (default max(20, 2n)).
    """
    out_dir = Path(out_dir)
    if proposals not in PROPOSAL_MODES:
        raise ValueError(f"proposals must be one of {PROPOSAL_MODES}, got {proposals!r}")
    existing, last_seed = _existing(out_dir, task)
    next_seed = seed if last_seed is None else max(seed, last_seed + 1)
    max_failures = max(20, 2 * n) if max_failures is None else max_failures
    env = sim.make(task, **task_options)
    randomize_range = env.config.randomize_range
    index, recorded, discarded, seeds = len(existing), 0, 0, []
    try:
        while index < n:
            path = episode_log_path(out_dir, index, demo_prefix(task))
            meta = {
                "episode_id": f"{task}-demo-{next_seed}",
                "task": task,
                "method": "scripted-expert",
                "is_demonstration": True,
                "seed": next_seed,
                "noise": noise,
                "proposals": proposals,
                "randomize_range": randomize_range,
            }
            success, failure_mode = record_episode(env, path, meta, next_seed, noise, proposals)
            if success:
                index, recorded = index + 1, recorded + 1
                seeds.append(next_seed)
            else:
                discarded += 1
                if discarded >= max_failures:
                    raise RuntimeError(
                        f"the {task} expert failed {discarded} times (last: {failure_mode}) while recording "
                        f"{recorded} of {n - len(existing)} demonstrations; lower --noise or check the task"
                    )
            next_seed += 1
            if progress is not None:
                progress(recorded, discarded)
    finally:
        env.close()
    return DemoRecording(paths=existing_demos(out_dir, task), recorded=recorded, discarded=discarded, seeds=seeds)
