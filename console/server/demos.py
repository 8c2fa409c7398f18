"""Demonstrations for a new console run when no recorder module is installed: the scripted expert, logged to MCAP."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import sim
from graft_core.checkpoint import read_config
from graft_core.episode_log import episode_log_path, list_episode_logs
from graft_core.runtime.recorder import EpisodeRecorder
from graft_core.types import ProposalMasks


def recorder_installed() -> bool:
    return importlib.util.find_spec("console.demo_recorder") is not None


def record_expert_demos(
    task: str, count: int, out_dir: Path, seed: int, prior_dir: str, max_steps: int | None = None
) -> list[Path]:
    """`count` successful expert episodes in `out_dir`, each with segmentation proposal masks on every frame."""
    prefix = read_config(prior_dir)["model"]["prefix"]
    env = sim.make(
        task, image_size=int(prefix["image_size"]), patch_size=int(prefix["patch_size"]), max_steps=max_steps
    )
    out_dir.mkdir(parents=True, exist_ok=True)
    index, attempt = len(list_episode_logs(out_dir)), 0
    try:
        while index < count and attempt < 4 * count:
            episode_seed = seed + attempt
            attempt += 1
            obs, _ = env.reset(seed=episode_seed)
            expert = sim.make_expert(env, noise=0.0, seed=episode_seed)
            meta = {"task": task, "method": "expert", "seed": episode_seed, "instruction": env.instruction}
            recorder = EpisodeRecorder(f"demo{index:03d}", obs, episode_log_path(out_dir, index, "demo"), meta, True)
            done, info = False, {}
            while not done:
                recorder.add_proposals(ProposalMasks(*env.proposal_masks()))
                action = expert.act(obs)
                obs, reward, terminated, truncated, info = env.step(action)
                recorder.step(action, reward, True, obs, {"success": bool(info.get("success"))})
                done = terminated or truncated
            if not info.get("success"):
                recorder.discard()
                continue
            recorder.finish(bool(terminated), bool(truncated), True, None, {"expert": True})
            index += 1
    finally:
        env.close()
    return list_episode_logs(out_dir)


def episode_masks_shape(prior_dir: str, views: int = 2, proposals: int = 4) -> tuple[int, int, int]:
    prefix = read_config(prior_dir)["model"]["prefix"]
    grid = int(prefix["image_size"]) // int(prefix["patch_size"])
    return views, proposals, grid * grid


__all__ = ["episode_masks_shape", "record_expert_demos", "recorder_installed"]
