"""Open-loop fit of a policy to the scripted expert: its predicted chunks against the expert's actions.

The expert (no noise) drives every episode, so the policy is queried on the expert's own states, as
in behaviour cloning; at every `every`-th step the policy's chunk (H, A) is compared with the H actions
the expert then takes (the tail padded with the last action, as demonstration windows are). The error
per action dimension, beside the expert's mean action magnitude, shows what a prior has not learnt,
which closed-loop success alone does not (a chunk can fail on one dimension: the gripper's timing, say).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

import sim
from graft_core.model.obs import batch_from_observations
from graft_core.model.policy import GraftPolicy

ACTION_NAMES = ("x", "y", "z", "rx", "ry", "rz", "gripper")


@dataclass
class OpenLoopFit:
    task: str
    episodes: int
    queries: int  # chunks compared
    rms_error: np.ndarray  # (A,) root-mean-square error of the predicted chunks per action dimension
    mean_abs_action: np.ndarray  # (A,) the expert's mean |action| over the same steps


def open_loop_fit(
    policy: GraftPolicy, task: str, episodes: int, seed: int = 1_000_000, randomize_range: float = 0.03, every: int = 5
) -> OpenLoopFit:
    cfg = policy.cfg.prefix
    horizon = policy.cfg.expert.horizon
    env = sim.make(task, image_size=cfg.image_size, patch_size=cfg.patch_size, randomize_range=randomize_range)
    generator = torch.Generator().manual_seed(seed)
    errors, magnitudes = [], []
    for episode in range(episodes):
        obs, _ = env.reset(seed=seed + episode)
        expert = sim.make_expert(env, noise=0.0)
        observations, actions, done = [], [], False
        while not done:
            observations.append(obs)
            actions.append(expert.act(obs))
            obs, _, terminated, truncated, _ = env.step(actions[-1])
            done = terminated or truncated
        actions = np.asarray(actions)  # (T, A)
        for t in range(0, len(actions), every):
            target = actions[np.minimum(np.arange(t, t + horizon), len(actions) - 1)]  # (H, A)
            with torch.no_grad():
                chunk = policy.infer(batch_from_observations([observations[t]], cfg), generator).actions[0]
            errors.append(chunk.numpy() - target)
            magnitudes.append(np.abs(target))
    errors, magnitudes = np.asarray(errors), np.asarray(magnitudes)  # (N, H, A)
    return OpenLoopFit(
        task=task,
        episodes=episodes,
        queries=len(errors),
        rms_error=np.sqrt((errors**2).mean(axis=(0, 1))),
        mean_abs_action=magnitudes.mean(axis=(0, 1)),
    )
