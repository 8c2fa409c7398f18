"""Replay windows, routing of interventions, proposal masks and balanced sampling on toy episodes."""

from __future__ import annotations

import threading
import zlib

import numpy as np
import pytest
import torch

from graft_core.config import ReplayConfig
from graft_core.replay import (
    FrameStore,
    ReplayBuffers,
    episode_windows,
    sample_balanced,
    sample_proposal_demo,
)
from graft_core.replay.windows import takeover_after
from graft_core.types import EpisodeRecord, ProposalMasks

H, A, V, K, P = 10, 7, 2, 4, 16


def make_episode(
    eid: str,
    length: int,
    *,
    terminated: bool,
    success: bool = False,
    interventions: tuple[int, ...] = (),
    proposal_steps: tuple[int, ...] = (),
    demo: bool = False,
) -> EpisodeRecord:
    rng = np.random.default_rng(zlib.crc32(eid.encode()))
    obs = [
        {
            "images": {
                "side": np.full((8, 8, 3), t % 256, np.uint8),
                "wrist": np.full((8, 8, 3), (t + 100) % 256, np.uint8),
            },
            "instruction": f"task {eid}",
            "state": np.full(8, t, np.float32),
        }
        for t in range(length + 1)
    ]
    # Action t carries its step index in dim 0, so a window's actions can be traced back.
    actions = rng.uniform(-1, 1, (length, A)).astype(np.float32)
    actions[:, 0] = np.arange(length) / max(length, 1)
    rewards = np.zeros(length, np.float32)
    if success:
        rewards[-1] = 1.0
    h = np.zeros(length, bool)
    h[list(interventions)] = True
    proposals = {}
    for t in proposal_steps:
        valid = np.zeros((V, K), bool)
        valid[0, :2] = True
        proposals[t] = ProposalMasks(masks=np.full((V, K, P), 0.5, np.float32), valid=valid)
    return EpisodeRecord(
        episode_id=eid,
        observations=obs,
        actions=actions,
        rewards=rewards,
        interventions=h,
        terminated=terminated,
        truncated=not terminated,
        is_demonstration=demo,
        proposals=proposals,
        success=success,
    )


def buffers(**kw) -> ReplayBuffers:
    return ReplayBuffers(ReplayConfig(horizon=H), num_views=V, max_proposals=K, num_patches=P, **kw)


def test_terminated_episode_keeps_padded_end_windows_without_bootstrap():
    ep = make_episode("term", 25, terminated=True, success=True)
    ws = episode_windows(ep, H)
    assert len(ws) == 25  # one window per executed step
    assert [w.obs_key for w in ws] == [("term", j) for j in range(25)]
    # Full windows that end before the terminal step bootstrap; those reaching it do not.
    assert [w.bootstrap for w in ws] == [1.0] * 15 + [0.0] * 10
    assert ws[14].next_obs_key == ("term", 24) and ws[14].ret == 0.0
    # The sparse success reward lands in every window whose span covers the last step.
    assert [w.ret for w in ws] == [0.0] * 15 + [1.0] * 10
    last = ws[-1]
    assert last.next_obs_key == ("term", 25)  # the terminal observation
    assert last.actions.shape == (H, A)
    np.testing.assert_array_equal(last.actions, np.repeat(ep.actions[-1:], H, axis=0))
    np.testing.assert_array_equal(ws[20].actions[:5], ep.actions[20:25])
    np.testing.assert_array_equal(ws[20].actions[5:], np.repeat(ep.actions[-1:], 5, axis=0))


def test_truncated_episode_drops_windows_past_the_end():
    ep = make_episode("trunc", 25, terminated=False)
    ws = episode_windows(ep, H)
    assert len(ws) == 25 - H + 1
    assert ws[-1].obs_key == ("trunc", 15) and ws[-1].next_obs_key == ("trunc", 25)
    assert all(w.bootstrap == 1.0 for w in ws)
    np.testing.assert_array_equal(ws[-1].actions, ep.actions[15:25])
    assert episode_windows(make_episode("short", H - 1, terminated=False), H) == []


def test_window_return_is_undiscounted_sum_inside_window():
    ep = make_episode("r", 12, terminated=False)
    ep.rewards[[3, 5]] = 1.0
    ws = episode_windows(ep, H)
    assert [w.ret for w in ws] == [2.0, 2.0, 2.0]


def test_intervention_windows_go_to_demo_buffer_only_when_they_span_a_correction():
    # A takeover at step 12 (h = 1 on steps 12, 13); the policy drives again from step 14.
    ep = make_episode("int", 30, terminated=True, interventions=(12, 13))
    ep.rewards[:] = 0.0
    ep.rewards[29] = 1.0
    ws = episode_windows(ep, H)
    flagged = [w.obs_key[1] for w in ws if w.has_intervention]
    assert flagged == list(range(3, 14))  # windows j with j <= 13 and j + H - 1 >= 12
    # Executed (the person's) actions are kept as they are, and the bootstrap runs across the takeover.
    np.testing.assert_array_equal(ws[5].actions, ep.actions[5:15])
    assert ws[5].bootstrap == 1.0 and ws[5].next_obs_key == ("int", 15)

    rb = buffers()
    assert rb.add_online_episode(ep) == 30
    assert rb.num_online == 30 and rb.num_demo == len(flagged)
    demo_starts = {w.obs_key[1] for w in rb.demo.sample(200, np.random.default_rng(0))}
    assert demo_starts <= set(flagged)
    # With takeovers ending the policy's attempt only windows that start on the person's steps hold one.
    cut = episode_windows(ep, H, takeover_ends_attempt=True)
    assert [w.obs_key[1] for w in cut if w.has_intervention] == [12, 13]
    rb = ReplayBuffers(ReplayConfig(horizon=H, takeover_ends_attempt=True), num_views=V, max_proposals=K, num_patches=P)
    rb.add_online_episode(ep)
    assert rb.num_online == 30 and rb.num_demo == 2
    # demo_windows "human_start": the full windows stay online, only those starting on steps 12, 13 are cloned.
    rb = ReplayBuffers(ReplayConfig(horizon=H, demo_windows="human_start"), num_views=V, max_proposals=K, num_patches=P)
    rb.add_online_episode(ep)
    assert rb.num_online == 30 and rb.num_demo == 2
    assert {w.obs_key[1] for w in rb.demo.sample(50, np.random.default_rng(0))} == {12, 13}
    bad = ReplayBuffers(ReplayConfig(horizon=H, demo_windows="policy"), num_views=V, max_proposals=K, num_patches=P)
    with pytest.raises(ValueError, match="demo_windows"):
        bad.add_online_episode(ep)
    assert bad.num_online == 0 and bad.num_demo == 0  # refused before any buffer changed


def test_successes_to_demo_clones_only_autonomous_successes():
    config = ReplayConfig(horizon=H, successes_to_demo=True)
    rb = ReplayBuffers(config, num_views=V, max_proposals=K, num_patches=P)
    assert rb.add_online_episode(make_episode("auto", 20, terminated=True, success=True)) == 20
    assert rb.num_online == 20 and rb.num_demo == 20  # every window of the autonomous success
    rb.add_online_episode(make_episode("fail", 20, terminated=True))
    assert rb.num_online == 40 and rb.num_demo == 20  # a failure is not cloned
    helped = make_episode("helped", 30, terminated=True, success=True, interventions=(12, 13))
    rb.add_online_episode(helped)
    flagged = sum(w.has_intervention for w in episode_windows(helped, H))
    assert rb.num_demo == 20 + flagged  # a success with a takeover: only its intervention windows, as before
    plain = buffers()
    plain.add_online_episode(make_episode("auto", 20, terminated=True, success=True))
    assert plain.num_demo == 0  # off by default (the paper)


def test_a_takeover_ends_the_policys_attempt_with_no_value():
    ep = make_episode("cut", 30, terminated=True, interventions=tuple(range(12, 20)))
    ep.rewards[:] = 0.0
    ep.rewards[29] = 1.0  # the episode succeeds after the hand-back
    ws = {w.obs_key[1]: w for w in episode_windows(ep, H, takeover_ends_attempt=True)}
    assert len(ws) == 30
    # Policy windows that reach the takeover (j + H >= 12) end there: padded, worthless, no bootstrap.
    for j in range(2, 12):
        w = ws[j]
        assert w.next_obs_key == ("cut", 12) and w.bootstrap == 0.0 and w.ret == 0.0
        assert not w.has_intervention
        np.testing.assert_array_equal(w.actions[: 12 - j], ep.actions[j:12])
        np.testing.assert_array_equal(w.actions[12 - j :], np.repeat(ep.actions[11:12], H - (12 - j), axis=0))
    # Earlier policy windows and the person's windows bootstrap as usual.
    assert ws[1].next_obs_key == ("cut", 11) and ws[1].bootstrap == 1.0
    assert ws[12].next_obs_key == ("cut", 22) and ws[12].bootstrap == 1.0 and ws[12].has_intervention
    np.testing.assert_array_equal(ws[15].actions, ep.actions[15:25])
    # After the hand-back the policy's windows run to the successful end and keep its reward.
    assert ws[20].ret == 1.0 and ws[20].bootstrap == 0.0 and not ws[20].has_intervention


def test_takeover_cuts_in_a_truncated_episode_with_two_takeovers():
    # Takeovers at steps 5 and 15 (h = 1 on 5-7 and 15-24); the time limit ends the episode at step 25.
    ep = make_episode("two", 25, terminated=False, interventions=(5, 6, 7, *range(15, 25)))
    ws = {w.obs_key[1]: w for w in episode_windows(ep, H, takeover_ends_attempt=True)}
    # Policy windows before each takeover are cut there, even those a time limit would otherwise drop.
    assert all(ws[j].next_obs_key == ("two", 5) and ws[j].bootstrap == 0.0 for j in range(0, 5))
    assert all(ws[j].next_obs_key == ("two", 15) and ws[j].bootstrap == 0.0 for j in range(8, 15))
    # The person's windows run on as usual, across the hand-back and into the next takeover.
    assert ws[5].next_obs_key == ("two", 15) and ws[5].bootstrap == 1.0 and ws[5].has_intervention
    assert ws[15].next_obs_key == ("two", 25) and ws[15].bootstrap == 1.0
    assert sorted(ws) == [*range(0, 16)]  # windows 16-24 would run past the time limit
    assert [j for j, w in ws.items() if w.has_intervention] == [5, 6, 7, 15]


def test_a_cut_off_episode_ends_its_attempt_worthless_when_truncation_ends_it():
    ep = make_episode("stall", 25, terminated=False)  # the time limit cuts it at step 25, nothing earned
    bootstrapped = episode_windows(ep, H)
    assert len(bootstrapped) == 25 - H + 1 and bootstrapped[-1].bootstrap == 1.0  # the default: s_25 bootstraps
    ws = {w.obs_key[1]: w for w in episode_windows(ep, H, truncation_ends_attempt=True)}
    assert sorted(ws) == list(range(25))  # cut like a terminated episode: no window is dropped
    for j in range(25 - H, 25):  # every window that reaches the cut ends there, worthless
        w = ws[j]
        assert w.next_obs_key == ("stall", 25) and w.bootstrap == 0.0 and w.ret == 0.0 and w.mc_return == 0.0
        np.testing.assert_array_equal(w.actions[: 25 - j], ep.actions[j:25])
        np.testing.assert_array_equal(w.actions[25 - j :], np.repeat(ep.actions[24:25], H - (25 - j), axis=0))
    assert ws[25 - H - 1].bootstrap == 1.0 and ws[25 - H - 1].next_obs_key == ("stall", 25 - 1)
    # A terminated episode is cut so already; the replay buffers take the setting from their config.
    ended = make_episode("ended", 25, terminated=True, success=True)

    def ends(windows):
        return [(w.next_obs_key, w.bootstrap, w.ret, w.mc_return) for w in windows]

    assert ends(episode_windows(ended, H, truncation_ends_attempt=True)) == ends(episode_windows(ended, H))
    config = ReplayConfig(horizon=H, truncation_ends_attempt=True)
    rb = ReplayBuffers(config, num_views=V, max_proposals=K, num_patches=P)
    assert rb.add_online_episode(ep) == 25 and buffers().add_online_episode(ep) == 25 - H + 1


def test_takeover_steps_are_the_starts_of_each_intervention():
    h = np.zeros(12, bool)
    h[[0, 1, 5, 6, 9]] = True
    assert takeover_after(h).tolist() == [0, 5, 5, 5, 5, 5, 9, 9, 9, 9, 12, 12]


def test_demonstration_goes_to_demo_and_frames_are_batched():
    rb = buffers()
    demo = make_episode("demo", 20, terminated=True, success=True, demo=True)
    assert rb.add_demonstration(demo) == 20
    assert rb.num_demo == 20 and rb.num_online == 0 and not rb.ready(1)
    with pytest.raises(ValueError, match="demonstration"):
        rb.add_online_episode(demo)
    with pytest.raises(ValueError, match="already"):
        rb.add_demonstration(demo)
    assert len(rb.frames) == 21 and ("demo", 20) in rb.frames
    got = rb.frames.get([("demo", 3), ("demo", 20), ("demo", 3)])
    assert got["images"]["side"].shape == (3, 8, 8, 3) and got["images"]["side"].dtype == np.uint8
    assert got["images"]["wrist"][1, 0, 0, 0] == 120
    assert got["state"].dtype == np.float32 and got["state"][:, 0].tolist() == [3.0, 20.0, 3.0]
    assert got["instruction"] == ["task demo"] * 3
    with pytest.raises(KeyError):
        rb.frames.get([("nope", 0)])


def test_proposal_keys_and_annotation_update_the_proposal_valid_set():
    rb = buffers()
    rb.add_demonstration(make_episode("d", 15, terminated=True, proposal_steps=(0, 4), demo=True))
    ws = episode_windows(make_episode("d", 15, terminated=True, proposal_steps=(0, 4)), H)
    assert [j for j, w in enumerate(ws) if w.proposal_key is not None] == [0, 4]
    assert ws[4].proposal_key == ("d", 4)
    assert rb.proposal_valid_demo_count == 2

    batch = sample_proposal_demo(rb, 16, torch.Generator().manual_seed(0))
    assert batch is not None and set(k[1] for k in batch.obs_keys) <= {0, 4}
    assert batch.masks.shape == (16, V, K, P) and bool(batch.mask_valid[:, 0, :2].all())
    assert not bool(batch.mask_valid[:, 1].any())

    # A person annotates frame 7 and clears frame 0: the proposal-valid set follows.
    valid = np.zeros((V, K), bool)
    valid[1, 0] = True
    rb.set_proposals(("d", 7), ProposalMasks(np.ones((V, K, P), np.float32), valid))
    rb.set_proposals(("d", 0), ProposalMasks(np.zeros((V, K, P), np.float32), np.zeros((V, K), bool)))
    assert rb.proposal_valid_demo_count == 2
    batch = sample_proposal_demo(rb, 32, np.random.default_rng(1))
    assert {k[1] for k in batch.obs_keys} == {4, 7}
    rows7 = [i for i, k in enumerate(batch.obs_keys) if k == ("d", 7)]
    assert batch.masks[rows7, 1, 0].eq(1.0).all() and batch.mask_valid[rows7].sum() == len(rows7)

    empty = buffers()
    empty.add_demonstration(make_episode("e", 12, terminated=True, demo=True))
    assert sample_proposal_demo(empty, 4, np.random.default_rng(0)) is None


def test_frame_store_proposals_pad_and_default_to_zero():
    fs = FrameStore()
    fs.add_episode(make_episode("f", 5, terminated=True, proposal_steps=(2,)))
    masks, valid = fs.proposals([("f", 2), ("f", 1), None], V, K + 2, P)
    assert masks.shape == (3, V, K + 2, P) and valid.shape == (3, V, K + 2)
    assert valid[0].sum() == 2 and not valid[1:].any() and masks[1:].sum() == 0
    with pytest.raises(ValueError):
        fs.proposals([("f", 2)], V, K - 1, P)


def _filled_buffers() -> ReplayBuffers:
    rb = buffers()
    rb.add_demonstration(make_episode("demo", 20, terminated=True, success=True, demo=True))
    rb.add_online_episode(make_episode("on0", 30, terminated=False))
    rb.add_online_episode(make_episode("on1", 25, terminated=True, interventions=(20,)))
    return rb


@pytest.mark.parametrize("batch_size", [64, 7])
def test_balanced_sampling_proportions_shapes_and_values(batch_size):
    rb = _filled_buffers()
    assert rb.ready(40) and not rb.ready(1000)
    batch = sample_balanced(rb, batch_size, torch.Generator().manual_seed(3))
    n_demo = batch_size // 2
    assert len(batch) == batch_size
    assert int(batch.from_demo.sum()) == n_demo
    assert batch.from_demo.tolist() == [False] * (batch_size - n_demo) + [True] * n_demo
    assert batch.actions.shape == (batch_size, H, A) and batch.actions.dtype == torch.float32
    assert batch.actions.abs().max() <= 1.0
    assert batch.returns.shape == batch.bootstrap.shape == (batch_size,)
    assert batch.masks.shape == (batch_size, V, K, P) and batch.mask_valid.shape == (batch_size, V, K)
    online_eps = {k[0] for k in batch.obs_keys[: batch_size - n_demo]}
    assert online_eps <= {"on0", "on1"}
    demo_eps = {k[0] for k in batch.obs_keys[batch_size - n_demo :]}
    assert demo_eps <= {"demo", "on1"}  # on1's intervention windows are demo windows too


def _demonstration_beside_corrections(rb: ReplayBuffers) -> ReplayBuffers:
    """One 12-window demonstration, and four episodes whose person's windows far outnumber it."""
    rb.add_demonstration(make_episode("demo", 12, terminated=True, success=True, demo=True))
    for i in range(4):
        rb.add_online_episode(make_episode(f"on{i}", 60, terminated=True, interventions=tuple(range(10, 60))))
    return rb


def test_recorded_demo_share_keeps_the_demonstrations_in_the_demo_half():
    config = ReplayConfig(horizon=H, recorded_demo_share=0.5)
    rb = _demonstration_beside_corrections(ReplayBuffers(config, num_views=V, max_proposals=K, num_patches=P))
    assert rb.demo.recorded_count == 12 and rb.num_demo > 10 * 12
    batch = sample_balanced(rb, 64, torch.Generator().manual_seed(0))
    demo_rows = [k[0] for k in batch.obs_keys[32:]]
    assert demo_rows[:16] == ["demo"] * 16  # the recorded share, drawn first
    assert demo_rows[16:].count("demo") < 8  # the rest uniform over the buffer, where corrections dominate
    assert batch.from_demo.tolist() == [False] * 32 + [True] * 32

    paper = _demonstration_beside_corrections(buffers())  # share 0, the paper: uniform over the demo buffer
    uniform = sample_balanced(paper, 64, torch.Generator().manual_seed(0))
    assert [k[0] for k in uniform.obs_keys[32:]].count("demo") < 8
    with pytest.raises(ValueError, match="not both"):
        rb.demo.sample(4, torch.Generator(), proposal_only=True, recorded_only=True)


def test_balanced_sampling_is_reproducible_with_a_seed():
    rb = _filled_buffers()
    for make_gen in (lambda: torch.Generator().manual_seed(5), lambda: np.random.default_rng(5)):
        a, b = sample_balanced(rb, 32, make_gen()), sample_balanced(rb, 32, make_gen())
        assert a.obs_keys == b.obs_keys and torch.equal(a.actions, b.actions)
    c = sample_balanced(rb, 32, torch.Generator().manual_seed(6))
    assert c.obs_keys != a.obs_keys


def test_empty_demo_buffer_is_a_clear_error():
    rb = buffers()
    rb.add_online_episode(make_episode("on", 30, terminated=False))
    with pytest.raises(ValueError, match="demonstration buffer is empty"):
        sample_balanced(rb, 8, np.random.default_rng(0))
    assert len(sample_balanced(rb, 1, np.random.default_rng(0))) == 1


def test_actor_thread_adds_while_learner_samples():
    rb = _filled_buffers()
    errors: list[BaseException] = []
    sampled = threading.Semaphore(0)  # released once per batch the learner side has drawn

    def actor() -> None:
        try:
            for i in range(20):
                # Each episode goes in only after another batch was drawn, so adding and sampling interleave.
                if not sampled.acquire(timeout=60):
                    raise TimeoutError("the sampling loop stopped drawing batches")
                rb.add_online_episode(make_episode(f"live{i}", 15, terminated=True, interventions=(i % 15,)))
        except BaseException as err:  # surfaced below: a thread's exception does not fail the test
            errors.append(err)

    thread = threading.Thread(target=actor, daemon=True)
    thread.start()
    gen = np.random.default_rng(0)
    batches = 0
    while thread.is_alive():
        batch = sample_balanced(rb, 16, gen)
        assert all(k in rb.frames for k in batch.obs_keys + batch.next_obs_keys)
        batches += 1
        sampled.release()
    thread.join()
    assert not errors
    assert batches >= 20, batches
    assert rb.num_online == (30 - H + 1) + 25 + 20 * 15
