"""`graft bench fit` on a tiny model: every variant trains and is scored on the held-out episodes."""

from __future__ import annotations

import math

import numpy as np
import pytest

from graft_core.bench.fit_bench import VARIANTS, format_fit_table, run_fit_benchmark, select_variants
from graft_core.synthetic import synthetic_episode
from tests.tiny_config import tiny_run_config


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
    with pytest.raises(ValueError, match=r"no fit variant \[9\]"):
        select_variants([9])
