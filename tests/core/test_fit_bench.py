"""`graft bench fit` on a tiny model: every variant trains and is scored on the held-out episodes."""

from __future__ import annotations

import dataclasses
import math
from types import SimpleNamespace

import numpy as np
import pytest
import torch

from console.bench.fit_bench import (
    VARIANTS,
    first_windows,
    format_fit_table,
    layout_gain,
    run_fit_benchmark,
    select_variants,
)
from graft_core.synthetic import synthetic_episode
from tests.tiny_config import tiny_run_config


@pytest.mark.slow  # 2.1 s of the fast tier's minute
def test_every_variant_is_scored_at_each_evaluation_step():
    model_cfg = tiny_run_config("graft").model
    rng = np.random.default_rng(0)
    episodes = [synthetic_episode(f"d{i}", 12, model_cfg.prefix, rng, demonstration=True) for i in range(3)]
    rows = run_fit_benchmark(episodes[:2], episodes[2:], steps=2, eval_every=1, num_threads=1, model_cfg=model_cfg)
    assert [(r["variant"], r["step"]) for r in rows] == [(v.name, s) for v in VARIANTS for s in (1, 2)]
    for row in rows:
        assert all(math.isfinite(row[k]) and row[k] >= 0 for k in ("train_bc", "held_mse", "held_gripper"))
    # The variants differ in what they train, so their held-out errors differ after the same steps.
    assert len({round(r["held_mse"], 6) for r in rows if r["step"] == 2}) == len(VARIANTS)
    assert format_fit_table(rows).count("\n") == len(rows) + 1


def test_variants_are_chosen_by_number_and_a_wrong_number_is_named():
    assert select_variants(None) == VARIANTS
    assert select_variants([3, 1]) == (VARIANTS[2], VARIANTS[0])
    with pytest.raises(ValueError, match=rf"no fit variant \[{len(VARIANTS) + 1}\]"):
        select_variants([len(VARIANTS) + 1])


def _prior_answering(outputs: torch.Tensor) -> SimpleNamespace:
    """Stands in for a prior whose consistency head outputs `outputs` (E, H, A) for the E first windows."""
    head = SimpleNamespace(sample=lambda *args: SimpleNamespace(raw=outputs))
    return SimpleNamespace(prefix=lambda obs: obs, consistency_head=head, eval=lambda: None, train=lambda: None)


def test_layout_gain_is_the_slope_of_the_first_moves_on_the_demonstrated_ones():
    model_cfg = tiny_run_config("graft").model
    rng = np.random.default_rng(0)
    episodes = []
    for i in range(6):
        episode = synthetic_episode(f"d{i}", 12, model_cfg.prefix, rng, demonstration=True)
        episodes.append(dataclasses.replace(episode, expert_actions=rng.uniform(-1, 1, (12, 7)).astype(np.float32)))
    firsts = first_windows(episodes, model_cfg)
    shown = firsts.chunks  # (E, H, A): each episode's first H expert actions
    assert torch.equal(
        shown, torch.from_numpy(np.stack([e.expert_actions[: model_cfg.expert.horizon] for e in episodes]))
    )
    assert layout_gain(_prior_answering(shown), firsts) == pytest.approx(1.0)
    assert layout_gain(_prior_answering(0.5 * shown + 0.2), firsts) == pytest.approx(0.5)
    same_move = shown.mean(0, keepdim=True).expand_as(shown)  # one first move whatever the episode
    assert layout_gain(_prior_answering(same_move), firsts) == pytest.approx(0.0, abs=1e-6)
    # Only the planar actions count: z, rotation and gripper may do anything.
    other = shown.clone()
    other[..., 2:] = torch.randn_like(other[..., 2:])
    assert layout_gain(_prior_answering(other), firsts) == pytest.approx(1.0)


def test_layout_gains_are_reported_when_the_demonstrations_carry_expert_labels():
    model_cfg = tiny_run_config("graft").model
    rng = np.random.default_rng(1)
    episodes = [
        dataclasses.replace(
            synthetic_episode(f"d{i}", 12, model_cfg.prefix, rng, demonstration=True),
            expert_actions=rng.uniform(-1, 1, (12, 7)).astype(np.float32),
        )
        for i in range(4)
    ]
    rows = run_fit_benchmark(
        episodes[:2], episodes[2:], steps=1, eval_every=1, variants=VARIANTS[:1], num_threads=1, model_cfg=model_cfg
    )
    assert all(math.isfinite(rows[0][k]) for k in ("gain_held", "gain_train"))
    assert "n/a" not in format_fit_table(rows)
