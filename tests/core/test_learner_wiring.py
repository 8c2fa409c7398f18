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
from graft_core.replay.sampler import make_batch, sample_balanced, sample_proposal_demo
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
    """Wraps a function of a module, recording each call's positional arguments and result (`calls`) and its
    keyword arguments (`keywords`)."""

    def __init__(self, monkeypatch, module, name: str) -> None:
        self.calls: list[tuple[tuple, object]] = []
        self.keywords: list[dict] = []
        inner = getattr(module, name)

        def wrapper(*args, **kwargs):
            result = inner(*args, **kwargs)
            self.calls.append((args, result))
            self.keywords.append(kwargs)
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
    # The target critics are read once for the batch (neither they nor the policy change between its critic
    # updates); then each critic update reads the online critics at (s, a).
    assert [s == "online" for s in seen] == [False] + [True] * cfg.learner.critic_updates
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


# ----- the actor update: eq. (actor_objective) trains the actor only; the head's loss sees the anchors -------
def test_the_actor_update_leaves_the_critics_gradients_as_their_own_update_left_them():
    cfg = wiring_config()
    learner, _ = make_learner(cfg)
    at_critic_step = []
    critic_step = learner.critic_opt.step

    def recording_step(*args, **kwargs):
        at_critic_step.append([p.grad.clone() for p in learner.critic.parameters()])
        return critic_step(*args, **kwargs)

    learner.critic_opt.step = recording_step
    trainable_before = learner.policy.trainable_state_dict()
    stats = learner.step()
    assert len(at_critic_step) == cfg.learner.critic_updates
    # Q(s, pi(s)) sent no gradient into the critics: they hold what their last update's backward left.
    for grad, param in zip(at_critic_step[-1], learner.critic.parameters(), strict=True):
        assert torch.equal(param.grad, grad)
    assert all(p.requires_grad for p in learner.critic.parameters())  # and they train again next iteration
    after = learner.policy.trainable_state_dict()
    assert any(not torch.equal(after[k], v) for k, v in trainable_before.items())
    assert 0.0 <= stats.seconds < 600.0 and stats.iteration == 1


def test_the_heads_generative_loss_reads_the_anchor_tokens_and_the_learners_noise(monkeypatch):
    cfg = wiring_config()
    cfg = dataclasses.replace(cfg, learner=dataclasses.replace(cfg.learner, lambda_gen=0.5))  # any weight > 0
    learner, _ = make_learner(cfg)
    sampled = Calls(monkeypatch, learner_module, "sample_balanced")
    generative = Calls(monkeypatch, learner.policy.head, "generative_loss")
    conditioned = Calls(monkeypatch, learner.policy, "condition")
    metrics = learner.step().metrics
    assert "cm/loss" in metrics and "actor/gen" in metrics
    [(_, batch)] = sampled.calls
    [((prefix, state, tokens, actions, generator), _)] = generative.calls
    assert generator is learner.noise
    assert torch.equal(actions, batch.actions)
    torch.testing.assert_close(state, torch.as_tensor(learner.buffers.frames.states(batch.obs_keys)))
    assert tokens is not None, "GRAFT's head is conditioned on its anchors"
    # The anchors of s the actor update computed (and pi(s) used), not a second conditioning or none.
    [((prefix_arg,), anchors)] = [c for c in conditioned.calls if c[0][0] is prefix]
    assert tokens is anchors.tokens
    torch.testing.assert_close(prefix.context, learner.prefix_source.get(batch.obs_keys).context, atol=1e-5, rtol=0)


def test_q_value_is_the_critics_mean_at_the_standardised_state():
    cfg = wiring_config()
    learner, _ = make_learner(cfg)
    keys = [w.obs_key for w in learner.buffers.online.windows()[:5]]
    prefix = learner.prefix_source.get(keys)
    state = torch.as_tensor(learner.buffers.frames.states(keys))
    actions = torch.rand(5, cfg.model.expert.horizon, cfg.model.expert.action_dim) * 2 - 1
    with torch.no_grad():
        q = learner.q_value(prefix, state, actions)
        expected = learner.critic(prefix.context, learner.policy.head.expert.state_norm(state), actions).mean(0)
    assert q.shape == (5,)
    torch.testing.assert_close(q, expected, atol=0, rtol=0)


# ----- the grounding update: eq. (grounding_loss) on proposal-valid demo windows ----------------------------
def test_the_grounding_update_scores_the_anchors_of_a_proposal_valid_demo_batch(monkeypatch):
    cfg = tiny_run_config("graft")
    torch.manual_seed(0)
    rng = np.random.default_rng(0)
    buffers = ReplayBuffers.from_run_config(cfg)
    for i in range(2):
        buffers.add_demonstration(
            synthetic_episode(f"d{i}", 12, cfg.model.prefix, rng, demonstration=True, proposal_every=3)
        )
    buffers.add_online_episode(synthetic_episode("o0", 12, cfg.model.prefix, rng))
    learner = Learner(GraftPolicy(cfg.model), buffers, cfg)
    sampled = Calls(monkeypatch, learner_module, "sample_proposal_demo")
    scored = Calls(monkeypatch, losses, "grounding_loss")
    conditioned = Calls(monkeypatch, learner.policy, "condition")
    info = learner.grounding_update()
    [((buffers_arg, batch_size, generator), batch)] = sampled.calls
    assert buffers_arg is learner.buffers and batch_size == cfg.replay.batch_size
    assert generator is learner.sampling  # the run's replay stream: reproducible from its seed
    [((attention, masks, valid, gcfg, views), (loss, _))] = scored.calls
    assert gcfg is cfg.grounding and views == learner.policy.prefix.views
    assert torch.equal(masks, batch.masks) and torch.equal(valid, batch.mask_valid) and bool(valid.any())
    [((prefix,), anchors)] = conditioned.calls
    assert attention is anchors.attention  # the raw anchor attention of the batch's own frames
    torch.testing.assert_close(prefix.context, learner.prefix_source.get(batch.obs_keys).context, atol=1e-5, rtol=0)
    assert info["ground/total"] == pytest.approx(float(loss.detach()))


# ----- configuration reaching the update ---------------------------------------------------------------------
def test_the_optimisers_use_the_configured_learning_rates():
    cfg = wiring_config()
    cfg = dataclasses.replace(cfg, learner=dataclasses.replace(cfg.learner, actor_lr=1.5e-4, critic_lr=7e-4))
    learner, _ = make_learner(cfg)
    assert [g["lr"] for g in learner.actor_opt.param_groups] == [1.5e-4]
    assert [g["lr"] for g in learner.critic_opt.param_groups] == [7e-4]


def test_bc_source_demo_reaches_the_actor_loss_as_the_batchs_demo_rows(monkeypatch):
    cfg = wiring_config("rl-cp")
    cfg = dataclasses.replace(cfg, learner=dataclasses.replace(cfg.learner, bc_source="demo"))
    learner, _ = make_learner(cfg)
    sampled = Calls(monkeypatch, learner_module, "sample_balanced")
    actor = Calls(monkeypatch, losses, "actor_loss")
    learner.step()
    [(_, batch)] = sampled.calls
    [(args, _)] = actor.calls
    assert len(args) == 8 and torch.equal(args[7], batch.from_demo) and 0 < int(batch.from_demo.sum()) < BATCH
    assert torch.equal(args[1], batch.actions)
    assert (args[3], args[4], args[6]) == (cfg.learner.lambda_bc, cfg.learner.lambda_q, cfg.learner.lambda_gen)


def test_anchors_without_a_grounding_objective_get_no_grounding_update():
    cfg = tiny_run_config("graft")
    cfg = dataclasses.replace(cfg, grounding=dataclasses.replace(cfg.grounding, objective="none"))
    learner, _ = make_learner(cfg)
    assert learner.policy.anchors is not None and not learner.grounding_on
    metrics = {k for _ in range(cfg.grounding.period) for k in learner.step().metrics}
    assert not any(k.startswith("ground/") for k in metrics)


def test_proposal_demo_batches_follow_the_callers_stream_and_are_demo_rows():
    cfg = tiny_run_config("graft")
    rng = np.random.default_rng(0)
    buffers = ReplayBuffers.from_run_config(cfg)
    for i in range(2):
        buffers.add_demonstration(
            synthetic_episode(f"d{i}", 12, cfg.model.prefix, rng, demonstration=True, proposal_every=2)
        )
    draws = [sample_proposal_demo(buffers, 6, np.random.default_rng(seed)) for seed in (5, 5, 6)]
    assert draws[0].obs_keys == draws[1].obs_keys != draws[2].obs_keys  # the generator alone decides the draw
    for batch in draws:
        assert batch.from_demo.tolist() == [True] * 6 and bool(batch.mask_valid.any(dim=(1, 2)).all())
    assert len(sample_proposal_demo(buffers, 1, np.random.default_rng(0))) == 1
    with pytest.raises(ValueError, match="batch_size must be >= 1, got 0"):
        sample_proposal_demo(buffers, 0, np.random.default_rng(0))
