"""Scripted experts, one per task, behind `make_expert(env)`."""

from __future__ import annotations

import importlib

import gymnasium as gym

from sim.experts.base import ScriptedExpert


def make_expert(env: gym.Env, noise: float = 0.0, seed: int | None = None) -> ScriptedExpert:
    """The scripted expert of `env`'s task (its `expert` fact). `noise` is the relative std of Gaussian noise
    on its motions."""
    task = env.unwrapped
    module, _, name = task.expert.partition(":")
    if not module or not name:
        raise ValueError(f"task {task.name!r} names no scripted expert")
    return getattr(importlib.import_module(module), name)(task, noise=noise, seed=seed)


__all__ = ["ScriptedExpert", "make_expert"]
