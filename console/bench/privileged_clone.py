"""How far behaviour cloning gets when perception is solved: a clone that is given the true state.

An MLP maps the robot's state and the objects' true planar offsets (what a perfect encoder of the images
could give at best), optionally with a piece of task state the robot's state does not carry, to the
scripted expert's noiseless chunk, on demonstrations recorded as pretraining records them (expert action
noise, DART labels). Then it drives the task, with no images, on the evaluation seeds. It is no ceiling
for the image prior (its recipe gets more out of the same data on the Petri dish); what it tells is whether
cloning fails for want of information the robot's state and layout do not carry.
"""

from __future__ import annotations

import collections
from dataclasses import dataclass, field

import numpy as np
import torch
from torch import nn

import sim
from console.run.evaluation import EVAL_SEED

DEMO_SEED = 20_000  # clear of the adaptation demonstrations (10,000...) and of evaluation (EVAL_SEED...)


def _tip_content(env) -> list[float]:
    """Whether the pipette tip holds liquid (liquid transfer): the robot's state does not say."""
    return [float(env.tip_ul > 0)]


TASK_STATE = {"tip_content": ("liquid_transfer", _tip_content)}


@dataclass
class CloneResult:
    task: str
    extra: list[str]
    demos: int
    windows: int
    horizon: int
    replan: int
    train_steps: int
    final_loss: float
    episodes: int
    successes: int
    failure_modes: dict[str, int] = field(default_factory=dict)


def _features(obs: dict, info: dict, env, extra: list[str]) -> np.ndarray:
    offsets = np.concatenate([info["object_offsets"][k] for k in sorted(info["object_offsets"])])
    parts = [obs["state"], offsets] + [TASK_STATE[name][1](env) for name in extra]
    return np.concatenate(parts).astype(np.float32)


def privileged_clone(
    task: str,
    demos: int = 100,
    episodes: int = 30,
    horizon: int = 10,
    replan: int | None = None,
    steps: int = 6000,
    extra: list[str] | None = None,
    noise: float = 0.3,
    seed: int = 0,
) -> CloneResult:
    extra = list(extra or [])
    for name in extra:
        if name not in TASK_STATE:
            raise ValueError(f"unknown task state {name!r}; expected one of {sorted(TASK_STATE)}")
        if TASK_STATE[name][0] != task:
            raise ValueError(f"task state {name!r} belongs to {TASK_STATE[name][0]}, not {task}")
    replan = sim.TASKS[task].execute_steps if replan is None else replan  # the product's actor's e by default
    if not 1 <= replan <= horizon:
        raise ValueError(f"replan must be between 1 and the horizon ({horizon}), got {replan}")
    env = sim.make(task, render=False)
    inputs, chunks = [], []
    for episode in range(demos):
        obs, info = env.reset(seed=DEMO_SEED + episode)
        expert = sim.make_expert(env, noise=noise, seed=DEMO_SEED + episode)
        features, labels, done = [], [], False
        while not done:
            executed, clean = expert.act_labelled(obs)
            features.append(_features(obs, info, env, extra))
            labels.append(clean)
            obs, _, terminated, truncated, info = env.step(executed)
            done = terminated or truncated
        for j in range(len(features) - horizon + 1):
            inputs.append(features[j])
            chunks.append(np.stack(labels[j : j + horizon]))
    x = torch.from_numpy(np.stack(inputs))  # (W, F)
    y = torch.from_numpy(np.stack(chunks)).flatten(1)  # (W, H * A)
    mean, std = x.mean(0), x.std(0) + 1e-6
    generator = torch.Generator().manual_seed(seed)
    torch.manual_seed(seed)
    net = nn.Sequential(
        nn.Linear(x.shape[1], 512), nn.SiLU(), nn.Linear(512, 512), nn.SiLU(), nn.Linear(512, y.shape[1])
    )
    optimizer = torch.optim.Adam(net.parameters(), lr=1e-3)
    losses = []
    for _ in range(steps):
        batch = torch.randint(0, len(x), (128,), generator=generator)
        loss = (net((x[batch] - mean) / std) - y[batch]).pow(2).mean()
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        losses.append(float(loss.detach()))
    action_dim = y.shape[1] // horizon
    successes, failures = 0, collections.Counter()
    with torch.no_grad():
        for episode in range(episodes):
            obs, info = env.reset(seed=EVAL_SEED + episode)
            done, t = False, 0
            while not done:
                if t % replan == 0:
                    features = torch.from_numpy(_features(obs, info, env, extra))
                    chunk = net((features[None] - mean) / std)[0].view(horizon, action_dim).numpy()
                obs, _, terminated, truncated, info = env.step(np.clip(chunk[t % replan], -1.0, 1.0))
                done, t = terminated or truncated, t + 1
            successes += bool(info["success"])
            if not info["success"]:
                failures[info["failure_mode"]] += 1
    env.close()
    return CloneResult(
        task=task,
        extra=extra,
        demos=demos,
        windows=len(x),
        horizon=horizon,
        replan=replan,
        train_steps=steps,
        final_loss=float(np.mean(losses[-100:])) if losses else float("nan"),
        episodes=episodes,
        successes=successes,
        failure_modes=dict(failures),
    )
