"""Is a policy's miss at an object its sampling noise or its aim? Many chunks drawn at the same moments.

The policy samples each chunk from noise, so where a press or a grasp lands has two parts: the spread of
the chunk over noise draws from one observation, and where the draws' mean aims. The probe runs the frozen
policy's evaluation episodes as `graft eval` does and, at every replan while the tool centre point (TCP) is
within a distance of a named object, draws more chunks from that same observation with a generator of its
own (so the episode runs exactly as it would without the probe). Per replan it reads the TCP displacement
that the executed part of each draw would command (the actions' translation times the task's scale), its
standard deviation over the draws, and where the draws' mean would bring the TCP against the object.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import torch

from console.run.evaluation import EVAL_SEED, evaluate
from graft_core.model.policy import GraftPolicy
from graft_core.runtime.actor import ChunkActor
from sim.base_task import TRANSLATION_SCALE

TRANSLATION_MM = TRANSLATION_SCALE * 1000  # mm of TCP motion per unit of a translation action


@dataclass
class DrawRows:
    """Per replan near the object: episode, the draws' sd of the commanded move (3,) mm, and the TCP after
    the draws' mean move less the object's position (3,) mm."""

    episodes: list[int] = field(default_factory=list)
    move_sd_mm: list[np.ndarray] = field(default_factory=list)
    aim_mm: list[np.ndarray] = field(default_factory=list)


def executed_moves(actions: np.ndarray, execute_steps: int) -> np.ndarray:
    """actions (K, H, A) in the env's units -> (K, 3) mm: the TCP translation their first e actions command."""
    return actions[:, :execute_steps, :3].sum(axis=1) * TRANSLATION_MM


def summarise(rows: DrawRows) -> dict:
    """Medians over the replans: the draws' sd per axis, |aim| per axis; and at each episode's last replan
    near the object, |aim| per axis (median) and its sd over episodes."""
    if not rows.episodes:
        return {"replans": 0, "episodes_near": 0}
    last = {episode: aim for episode, aim in zip(rows.episodes, rows.aim_mm, strict=True)}  # the last wins
    final = np.array(list(last.values()), dtype=float)  # (E, 3)
    sd, aim = np.array(rows.move_sd_mm, dtype=float), np.array(rows.aim_mm, dtype=float)  # (R, 3) each
    return {
        "replans": len(rows.episodes),
        "episodes_near": len(last),
        "median_draw_sd_mm": np.round(np.median(sd, axis=0), 3).tolist(),
        "median_abs_aim_mm": np.round(np.median(np.abs(aim), axis=0), 2).tolist(),
        "last_replan_median_abs_aim_mm": np.round(np.median(np.abs(final), axis=0), 2).tolist(),
        "last_replan_aim_sd_over_episodes_mm": np.round(final.std(axis=0), 2).tolist(),
    }


def probe_draws(
    policy: GraftPolicy,
    task: str,
    object_name: str,
    within_mm: float,
    episodes: int,
    draws: int = 16,
    seed: int = EVAL_SEED,
) -> tuple[dict, DrawRows]:
    """Evaluate `policy` on `episodes` episodes of `task` (seeds from `seed`) and probe every replan made
    with the TCP within `within_mm` of `object_name` (one of the task's `object_positions()`): `draws`
    chunks from the same observation. Returns (the evaluation's figures, the per-replan rows)."""
    if draws < 2:
        raise ValueError(f"draws must be at least 2 to have a spread, got {draws}")
    where: dict = {}
    rows = DrawRows()

    def watch(episode: int, env) -> None:
        positions = env.object_positions()
        if object_name not in positions:
            raise ValueError(f"{task} has no object {object_name!r}; it has {sorted(positions)}")
        tcp = env.arm_state().tcp_pos_world
        where.update(episode=episode, tcp=tcp.copy(), target=positions[object_name].copy())
        where["near"] = float(np.linalg.norm(positions[object_name] - tcp)) * 1000 <= within_mm

    class DrawingActor(ChunkActor):
        def _plan(self, obs: dict):
            info = super()._plan(obs)
            if where.get("near"):
                generator = torch.Generator().manual_seed(seed + len(rows.episodes))  # its own: the run's untouched
                batch, prefix = self._encoded_prefix(obs)
                state = batch.state.repeat_interleave(draws, dim=0)  # (K, S)
                actions = self.policy.act(prefix.repeat_interleave(draws), state, generator=generator).actions
                moves = executed_moves(actions.cpu().numpy(), self.execute_steps)  # (K, 3) mm
                rows.episodes.append(int(where["episode"]))
                rows.move_sd_mm.append(moves.std(axis=0))
                rows.aim_mm.append((where["tcp"] - where["target"]) * 1000 + moves.mean(axis=0))
            return info

    result = evaluate(
        policy, task, episodes, seed, make_actor=lambda e: DrawingActor(policy, e, seed=seed), watch=watch
    )
    figures = {
        "task": task,
        "object": object_name,
        "within_mm": within_mm,
        "draws": draws,
        "episodes": episodes,
        "successes": result.successes,
        "failure_modes": result.failure_modes,
        "lengths": result.lengths,
        **summarise(rows),
    }
    return figures, rows
