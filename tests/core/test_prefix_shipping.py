"""The actor's prefix pass of every frame travels with its episode: the learner's cache stores it, and no
update runs the prefix for a frame the actor saw."""

from __future__ import annotations

import numpy as np
import torch

from graft_core.prefix_source import FreshPrefix
from graft_core.replay.windows import frame_key
from graft_core.runtime.shipping import pack_episode, unpack_episode
from graft_core.synthetic import synthetic_episode
from tests.core.test_runtime import _runtime
from tests.tiny_config import tiny_run_config

DEMO_FRAMES = 2 * 13  # test_runtime's two 12-step demonstrations: the frames no actor ever saw


def _run(tmp_path, ship: str | None, steps: int = 40):
    runtime = _runtime(tmp_path, with_human=False, ratio=0.5, ship_prefix_dtype=ship)
    rows = runtime.run(max_env_steps=steps)
    return runtime.learner.learner, rows


def test_shipped_frames_are_in_the_cache_and_no_update_runs_the_prefix_for_them(tmp_path):
    learner, rows = _run(tmp_path, ship="bfloat16")
    stats = learner.prefix_source.cache.stats()
    online_frames = sum(r["length"] + 1 for r in rows)
    assert stats["supplied"] == online_frames  # every observation of every finished episode, s_0 .. s_T
    assert learner.iteration > 0
    # The only frames updates had to run the prefix for are the demonstrations'.
    assert stats["misses"] <= DEMO_FRAMES
    # What the actor shipped is what the learner would have computed (bf16 values of the same pass).
    keys = [frame_key("ep000000", t) for t in range(rows[0]["length"] + 1)]
    cached = learner.prefix_source.get(keys).to_tensors()
    own = FreshPrefix(learner.policy, learner.buffers.frames, bf16=True).get(keys).to_tensors()
    for name, value in own.items():
        torch.testing.assert_close(cached[name].float(), value.float(), rtol=1e-2, atol=1e-2, msg=name)


def test_without_shipping_the_learner_runs_the_prefix_itself(tmp_path):
    learner, rows = _run(tmp_path, ship=None)
    stats = learner.prefix_source.cache.stats()
    assert stats["supplied"] == 0 and stats["misses"] > DEMO_FRAMES


def test_a_shipped_prefix_crosses_the_process_boundary_with_its_episode():
    cfg = tiny_run_config("graft")
    record = synthetic_episode("ep7", 4, cfg.model.prefix, np.random.default_rng(1))
    record.prefix = {"k/0": torch.randn(5, 1, 3, 2).to(torch.bfloat16), "pad_mask": torch.ones(5, 3, dtype=torch.bool)}
    back = unpack_episode(pack_episode(record))
    assert back.prefix.keys() == record.prefix.keys()
    for name, value in record.prefix.items():
        assert torch.equal(back.prefix[name], value) and back.prefix[name].dtype == value.dtype
