"""Does a policy's end effector follow the objects, or go to the same place whatever the layout?

Over N episodes the task shifts its objects by planar offsets (one per object group). At every
`stride`-th step, the TCP's planar position of the episodes still running is regressed on all the
offsets jointly (least squares with an intercept); the gain of object k on axis a is the slope of
TCP_a on offset_{k,a}. A policy that servos to object k reaches gain 1 on it as it approaches (the
scripted expert does); a policy that ignores the images and replays a mean trajectory stays at 0.
Dimension legend: N episodes, K object groups, T steps.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

import sim

MIN_EXTRA_EPISODES = 3  # episodes beyond the regression's unknowns before a step is scored


@dataclass
class FollowTraces:
    objects: list[str]  # the K object groups, in offset order
    offsets: np.ndarray  # (N, K, 2) planar offsets drawn at reset, m
    tcp: list[np.ndarray]  # N arrays (T_n, 2): TCP planar position after each step, m
    successes: list[bool]


def record_traces(
    task: str,
    make_act: Callable[[object], Callable[[dict], np.ndarray]],
    episodes: int,
    seed: int,
    image_size: int,
    patch_size: int,
) -> FollowTraces:
    """Roll out `episodes` episodes from seeds seed, seed + 1, ...; `make_act(env)` returns the
    per-episode action function (called once per episode, after reset)."""
    env = sim.make(task, image_size=image_size, patch_size=patch_size)
    objects: list[str] = []
    offsets, traces, successes = [], [], []
    for episode in range(episodes):
        obs, _ = env.reset(seed=seed + episode)
        task_env = env.unwrapped
        objects = sorted(task_env.object_offsets)
        offsets.append(np.stack([task_env.object_offsets[k] for k in objects]))  # (K, 2)
        act = make_act(env)
        tcp, done, info = [], False, {}
        while not done:
            obs, _, terminated, truncated, info = env.step(act(obs))
            tcp.append(task_env.arm_state().tcp_pos_world[:2].copy())
            done = terminated or truncated
        traces.append(np.array(tcp))
        successes.append(bool(info.get("success")))
    env.close()
    return FollowTraces(objects, np.stack(offsets), traces, successes)


def follow_gains(tcp_xy: np.ndarray, offsets: np.ndarray) -> np.ndarray:
    """tcp_xy (N, 2), offsets (N, K, 2) -> gains (K, 2): slope of TCP axis a on object k's offset on a,
    from one joint least-squares fit per axis on every offset and an intercept."""
    n, k, _ = offsets.shape
    design = np.concatenate([offsets.reshape(n, 2 * k), np.ones((n, 1))], axis=1)  # (N, 2K + 1)
    if n < design.shape[1] + MIN_EXTRA_EPISODES:
        raise ValueError(f"{n} episodes cannot fit {design.shape[1]} unknowns with {MIN_EXTRA_EPISODES} to spare")
    coef, *_ = np.linalg.lstsq(design, tcp_xy, rcond=None)  # (2K + 1, 2)
    slopes = coef[: 2 * k].reshape(k, 2, 2)  # (K, offset axis, TCP axis)
    return np.stack([np.diagonal(slopes[i]) for i in range(k)])  # (K, 2)


def gains_over_time(traces: FollowTraces, stride: int = 10) -> list[dict]:
    """One row per scored step: the episodes still running and each object's gains (x, y)."""
    rows = []
    longest = max(len(t) for t in traces.tcp)
    for step in range(stride, longest + 1, stride):
        running = [i for i, t in enumerate(traces.tcp) if len(t) >= step]
        if len(running) < 2 * len(traces.objects) + 1 + MIN_EXTRA_EPISODES:
            break
        tcp = np.stack([traces.tcp[i][step - 1] for i in running])  # (N', 2)
        gains = follow_gains(tcp, traces.offsets[running])  # (K, 2)
        rows.append(
            {
                "step": step,
                "episodes": len(running),
                "gains": {o: g.tolist() for o, g in zip(traces.objects, gains, strict=True)},
            }
        )
    return rows
