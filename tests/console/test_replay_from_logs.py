"""The replay buffer rebuilt from a run's logs alone is the one the learner filled while the run went."""

from __future__ import annotations

import numpy as np
import pytest

from console.run.factory import RunSpec, build_run, replay_from_logs
from graft_core.episode_log import load_episodes
from graft_core.replay.buffer import WindowBuffer
from tests.console.helpers import OVERRIDES, tiny_prior

pytestmark = pytest.mark.slow


def _rows(buffer: WindowBuffer) -> list[tuple]:
    return [
        (w.obs_key, w.next_obs_key, w.ret, w.bootstrap, w.has_intervention, w.proposal_key, w.actions.tobytes())
        for w in buffer.windows()
    ]


def test_replay_rebuilt_from_logs_matches_the_live_replay(tmp_path):
    spec = RunSpec(
        task="petri_dish_delid",
        method="graft",
        prior_dir=str(tiny_prior(tmp_path / "prior")),
        num_demos=2,
        learner="thread",  # the test reads the live replay
        overrides=OVERRIDES,
    )
    run = build_run(spec, tmp_path / "run")
    run.env.max_steps = 25
    # The task says "unlikely to recover" on steps 4-9 of every episode, so the simulated human takes over
    # and intervention windows enter the demo buffer beside the demonstrations'.
    run.human.recoverable = lambda: not 4 <= run.env.steps < 10
    demo_windows_at_start = run.runtime.learner.learner.buffers.num_demo
    run.runtime.run(max_env_steps=75)
    live = run.runtime.learner.learner.buffers
    assert live.num_online > 0 and live.num_demo > demo_windows_at_start, "no intervention windows to rebuild"

    episodes, errors = load_episodes(run.run_dir / "episodes")
    assert not errors and len(episodes) == 3
    rebuilt = replay_from_logs(spec, run.run_dir, run.config, episodes)
    assert rebuilt.sizes() == live.sizes()
    assert _rows(rebuilt.online) == _rows(live.online)
    assert _rows(rebuilt.demo) == _rows(live.demo)
    keys = live.frames.keys()
    assert rebuilt.frames.keys() == keys
    rebuilt_frames, live_frames = rebuilt.frames.get(keys), live.frames.get(keys)
    np.testing.assert_array_equal(rebuilt_frames["state"], live_frames["state"])
    for view, images in live_frames["images"].items():
        np.testing.assert_array_equal(rebuilt_frames["images"][view], images)  # the logs' images are lossless
    shape = (live.num_views, live.max_proposals, live.num_patches)
    live_masks, live_valid = live.frames.proposals(keys, *shape)  # (B, V, K, P), (B, V, K)
    rebuilt_masks, rebuilt_valid = rebuilt.frames.proposals(keys, *shape)
    assert live_valid.any(), "the demonstrations' proposal masks are missing"
    np.testing.assert_array_equal(rebuilt_valid, live_valid)
    np.testing.assert_array_equal(rebuilt_masks, live_masks)
