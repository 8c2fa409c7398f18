"""Algorithm 1's critic wiring as the learner builds it, on replay whose windows are known in advance.

Eq. (critic_target): y = r + gamma m min_i Q_target_i(s', a'), a' ~ pi(s'); eq. (critic_objective):
every online critic regresses Q_phi(s, a) on y; then the Polyak step target <- target + tau (online - target).
The expected returns and bootstrap masks are written out here from the episodes' rewards and end flags
(the window rules of the paper), not read back from the replay code, so a sampler or learner that drops
or overwrites them is caught.
"""

from __future__ import annotations

import copy
import dataclasses

import numpy as np
import pytest
import torch

from graft_core import learner as learner_module
from graft_core import losses
from graft_core.learner import Learner
from graft_core.model.policy import GraftPolicy
from graft_core.replay.buffer import ReplayBuffers
from graft_core.replay.sampler import make_batch, sample_balanced
from graft_core.synthetic import synthetic_episode
from tests.tiny_config import tiny_run_config

GAMMA = 0.9  # not the paper's 0.98, so a learner that reads a hard-coded discount is caught
TAU = 0.25  # not the default 0.005: the Polyak step is large enough to see
BATCH = 32


def wiring_config(method: str = "graft"):
    cfg = tiny_run_config(method)
    critic = dataclasses.replace(cfg.model.critic, polyak_tau=TAU)
    return dataclasses.replace(
        cfg,
        model=dataclasses.replace(cfg.model, critic=critic),
        replay=dataclasses.replace(cfg.replay, gamma=GAMMA, batch_size=BATCH),
        # fp32, no cache: the prefix outputs of s and s' recomputed here match the learner's exactly
        cache=dataclasses.replace(cfg.cache, enabled=False),
    )


def known_episode(cfg, episode_id: str, length: int, rng, terminated: bool, demonstration: bool = False):
    """A synthetic episode with a distinct known reward at every step, terminated or truncated."""
    episode = synthetic_episode(
        episode_id, length, cfg.model.prefix, rng, success=terminated, demonstration=demonstration
    )
    rewards = np.round(rng.uniform(0.05, 1.0, length), 3).astype(np.float32)
    return dataclasses.replace(episode, rewards=rewards, terminated=terminated, truncated=not terminated)


def expected_windows(episode, horizon: int) -> dict:
    """obs key -> (R_j, m_j, next obs key), from the paper's window rules.

    R_j sums r_j .. r_{end-1}. Terminated: a window reaching the end (j + H >= T) ends at s_T with m = 0.
    Truncated: a window ending exactly at T keeps m = 1; one running past T does not exist.
    """
    t_len, eid = episode.length, episode.episode_id
    out = {}
    for j in range(t_len):
        if episode.terminated and j + horizon >= t_len:
            end, m = t_len, 0.0
        elif j + horizon <= t_len:
            end, m = j + horizon, 1.0
        else:
            continue
        out[(eid, j)] = (float(np.sum(episode.rewards[j:end], dtype=np.float64)), m, (eid, end))
    return out


def known_replay(cfg, seed: int = 0, short: bool = False):
    """Buffers of terminated and truncated episodes (or, `short`, only terminated episodes shorter than H,
    whose every window has m = 0) and the expected windows of every one of them."""
    rng = np.random.default_rng(seed)
    horizon = cfg.replay.horizon
    buffers = ReplayBuffers.from_run_config(cfg)
    expected = {}
    if short:
        demos = [known_episode(cfg, f"d{i}", horizon - 3 + i, rng, True, demonstration=True) for i in range(2)]
        online = [known_episode(cfg, f"o{i}", horizon - 4 + i, rng, True) for i in range(3)]
    else:
        demos = [known_episode(cfg, f"d{i}", 14, rng, True, demonstration=True) for i in range(2)]
        online = [known_episode(cfg, f"o{i}", 13 + i, rng, i % 2 == 0) for i in range(3)]
    for episode in demos:
        buffers.add_demonstration(episode)
        expected.update(expected_windows(episode, horizon))
    for episode in online:
        buffers.add_online_episode(episode)
        expected.update(expected_windows(episode, horizon))
    return buffers, expected


def make_learner(cfg, seed: int = 0, short: bool = False):
    torch.manual_seed(seed)
    buffers, expected = known_replay(cfg, seed, short)
    learner = Learner(GraftPolicy(cfg.model), buffers, cfg)
    assert learner.ready()
    return learner, expected


class Calls:
    """Wraps a function of a module, recording each call's arguments and result."""

    def __init__(self, monkeypatch, module, name: str) -> None:
        self.calls: list[tuple[tuple, object]] = []
        inner = getattr(module, name)

        def wrapper(*args, **kwargs):
            assert not kwargs, f"{name} called with keywords {sorted(kwargs)}: update this test's capture"
            result = inner(*args)
            self.calls.append((args, result))
            return result

        monkeypatch.setattr(module, name, wrapper)


def assert_batch_matches(batch, expected) -> None:
    rets = [expected[key][0] for key in batch.obs_keys]
    masks = [expected[key][1] for key in batch.obs_keys]
    assert batch.next_obs_keys == [expected[key][2] for key in batch.obs_keys]
    torch.testing.assert_close(batch.returns, torch.tensor(rets, dtype=torch.float32), atol=1e-6, rtol=0)
    assert batch.bootstrap.tolist() == masks


# ----- the batch: the windows' own R and m ------------------------------------------------------------------
def test_make_batch_carries_each_windows_return_and_mask():
    cfg = wiring_config()
    buffers, expected = known_replay(cfg)
    windows = buffers.online.windows() + buffers.demo.windows()
    assert {w.bootstrap for w in windows} == {0.0, 1.0}
    batch = make_batch(buffers, windows, [False] * len(windows))
    assert_batch_matches(batch, expected)
    balanced = sample_balanced(buffers, BATCH, np.random.default_rng(3))
    assert_batch_matches(balanced, expected)
    assert 0.0 in balanced.bootstrap.tolist() and 1.0 in balanced.bootstrap.tolist()


def test_the_critic_target_is_built_from_the_sampled_windows_values(monkeypatch):
    cfg = wiring_config()
    learner, expected = make_learner(cfg)
    sampled = Calls(monkeypatch, learner_module, "sample_balanced")
    targets = Calls(monkeypatch, losses, "critic_target")
    learner.step()
    [((buffers, batch_size, _), batch)] = sampled.calls
    assert buffers is learner.buffers and batch_size == BATCH
    assert_batch_matches(batch, expected)
    assert {0.0, 1.0} <= set(batch.bootstrap.tolist()), "the batch must hold both kinds of window"
    assert len(targets.calls) == cfg.learner.critic_updates
    for (rewards, bootstrap, next_q, gamma), _ in targets.calls:
        assert torch.equal(rewards, batch.returns)
        assert torch.equal(bootstrap, batch.bootstrap)
        assert next_q.shape == (cfg.model.critic.num_critics, BATCH)
        assert gamma == GAMMA


# ----- m = 0 everywhere: y = R -------------------------------------------------------------------------------
def test_with_every_mask_zero_the_critics_regress_on_the_returns(monkeypatch):
    cfg = wiring_config()
    learner, expected = make_learner(cfg, short=True)
    with torch.no_grad():  # target critics worth 1000 everywhere: any bootstrap would show
        for net in learner.critic_target.nets:
            net[-1].weight.zero_()
            net[-1].bias.fill_(1000.0)
    sampled = Calls(monkeypatch, learner_module, "sample_balanced")
    regressed = Calls(monkeypatch, losses, "critic_loss")
    learner.critic_step()
    [(_, batch)] = sampled.calls
    assert_batch_matches(batch, expected)
    assert batch.bootstrap.tolist() == [0.0] * BATCH
    assert len(regressed.calls) == cfg.learner.critic_updates
    for (_, target), _ in regressed.calls:
        assert torch.equal(target, batch.returns)


# ----- the next-state value: target critics, at s', a' ~ pi(s'), min over the twins ------------------------
def test_the_next_state_value_is_the_min_of_the_target_critics_at_s_prime(monkeypatch):
    cfg = wiring_config()
    learner, expected = make_learner(cfg)
    num_critics = cfg.model.critic.num_critics
    assert num_critics == 2
    rows = torch.arange(BATCH, dtype=torch.float32)
    # Twins that disagree, each the lower on alternate rows, so only the minimum gives `low` on every row.
    low = 0.5 + 0.1 * rows
    high = low + 2.0
    designed = torch.stack([torch.where(rows % 2 == 0, low, high), torch.where(rows % 2 == 0, high, low)])
    seen = []

    def target_hook(module, args, output):
        seen.append(tuple(a.detach().clone() for a in args))
        assert output.shape == designed.shape
        return designed.clone()

    def online_hook(module, args, output):
        seen.append("online")

    learner.critic_target.register_forward_hook(target_hook)
    noise_state = learner.noise.get_state()
    sampled = Calls(monkeypatch, learner_module, "sample_balanced")
    regressed = Calls(monkeypatch, losses, "critic_loss")
    online_before = copy.deepcopy(learner.critic)
    learner.critic.register_forward_hook(online_hook)
    learner.critic_step()

    [(_, batch)] = sampled.calls
    assert_batch_matches(batch, expected)
    # Each critic update reads the target critics once, then the online critics at (s, a).
    assert [s == "online" for s in seen] == [False, True] * cfg.learner.critic_updates
    obs, state, actions = seen[0]
    with torch.no_grad():
        prefix_next = learner.prefix_source.get(batch.next_obs_keys)
        prefix_s = learner.prefix_source.get(batch.obs_keys)
        raw_next = torch.as_tensor(learner.buffers.frames.states(batch.next_obs_keys))
        raw_s = torch.as_tensor(learner.buffers.frames.states(batch.obs_keys))
        generator = torch.Generator().manual_seed(0)
        generator.set_state(noise_state)
        a_next = learner.policy.act(prefix_next, raw_next, generator=generator).actions
        norm = learner.policy.head.expert.state_norm
    torch.testing.assert_close(obs, prefix_next.context, atol=1e-5, rtol=0)  # s', not s
    assert not torch.allclose(obs, prefix_s.context, atol=1e-3)
    torch.testing.assert_close(state, norm(raw_next), atol=1e-6, rtol=0)
    assert not torch.allclose(state, norm(raw_s), atol=1e-3)
    torch.testing.assert_close(actions, a_next, atol=1e-5, rtol=0)  # a' ~ pi(s'), the learner's noise stream
    assert not torch.allclose(actions, batch.actions, atol=1e-3)

    returns, masks = batch.returns, batch.bootstrap
    y = returns + GAMMA * masks * low
    for (_, target), _ in regressed.calls:
        torch.testing.assert_close(target, y, atol=1e-6, rtol=0)
    # The first update's prediction is the online critics (before any step) at (s, a) of the batch.
    (q_first, _), _ = regressed.calls[0]
    with torch.no_grad():
        q_expected = online_before(prefix_s.context, norm(raw_s), batch.actions)
    torch.testing.assert_close(q_first, q_expected, atol=1e-5, rtol=0)
    assert q_first.requires_grad


def test_the_target_critics_weights_reach_the_target_and_the_online_ones_do_not(monkeypatch):
    """Target critics set to constants c_i: y = R + gamma m min_i c_i, whatever the online critics say."""
    cfg = wiring_config()
    learner, expected = make_learner(cfg)
    with torch.no_grad():
        for net, value in zip(learner.critic_target.nets, (3.0, -2.0), strict=True):
            net[-1].weight.zero_()
            net[-1].bias.fill_(value)
        for net in learner.critic.nets:  # online critics far from both
            net[-1].bias.fill_(50.0)
    sampled = Calls(monkeypatch, learner_module, "sample_balanced")
    regressed = Calls(monkeypatch, losses, "critic_loss")
    learner.critic_step()
    [(_, batch)] = sampled.calls
    assert_batch_matches(batch, expected)
    (_, target), _ = regressed.calls[0]
    torch.testing.assert_close(target, batch.returns + GAMMA * batch.bootstrap * -2.0, atol=1e-6, rtol=0)


# ----- Polyak: exactly tau of the way, once per iteration, after the critic updates --------------------------
@pytest.mark.parametrize("entry", ["critic_step", "step"])
def test_polyak_moves_the_targets_by_exactly_tau(entry):
    cfg = wiring_config()
    learner, _ = make_learner(cfg)
    with torch.no_grad():
        for i, p in enumerate(learner.critic_target.parameters()):
            p.copy_(torch.linspace(-1.0, 1.0, p.numel()).view_as(p) + 0.01 * i)  # distinct known values
    before = [p.detach().clone() for p in learner.critic_target.parameters()]
    online_before = [p.detach().clone() for p in learner.critic.parameters()]
    getattr(learner, entry)()
    online_after = [p.detach().clone() for p in learner.critic.parameters()]
    assert all(not torch.equal(a, b) for a, b in zip(online_before, online_after, strict=True)), "critics unmoved"
    for t0, online, t1 in zip(before, online_after, learner.critic_target.parameters(), strict=True):
        torch.testing.assert_close(t1, t0 + TAU * (online - t0), atol=1e-6, rtol=0)
    assert all(not p.requires_grad for p in learner.critic_target.parameters())
