"""The learner of Algorithm 1 on a tiny model: what it trains, the cache's exactness, publication."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from graft_core.learner import Learner
from graft_core.model.obs import batch_from_frames
from graft_core.model.policy import GraftPolicy
from graft_core.replay.buffer import ReplayBuffers
from graft_core.synthetic import synthetic_episode
from tests.tiny_config import tiny_run_config


def _buffers(cfg, seed=0, online_episodes=2):
    rng = np.random.default_rng(seed)
    buffers = ReplayBuffers.from_run_config(cfg)
    pc = cfg.model.prefix
    for i in range(2):
        buffers.add_demonstration(synthetic_episode(f"d{i}", 12, pc, rng, demonstration=True, proposal_every=3))
    for i in range(online_episodes):
        buffers.add_online_episode(
            synthetic_episode(f"o{i}", 12, pc, rng, success=i % 2 == 0, intervention_steps=(2, 5))
        )
    return buffers


def _learner(cfg, seed=0):
    torch.manual_seed(seed)
    policy = GraftPolicy(cfg.model)
    return Learner(policy, _buffers(cfg, seed), cfg)


def test_not_ready_until_min_online_windows():
    cfg = tiny_run_config("graft")
    cfg = dataclasses.replace(cfg, replay=dataclasses.replace(cfg.replay, min_online_windows=100))
    learner = _learner(cfg)
    rng = np.random.default_rng(1)
    while learner.buffers.num_online < 99:  # one window per executed step
        left = 99 - learner.buffers.num_online
        episode = synthetic_episode(f"x{learner.buffers.num_online}", min(12, left), cfg.model.prefix, rng)
        learner.buffers.add_online_episode(episode)
    assert learner.buffers.num_online == 99 and not learner.ready()
    learner.buffers.add_online_episode(synthetic_episode("last", 1, cfg.model.prefix, rng))
    assert learner.buffers.num_online == 100 and learner.ready()


@pytest.mark.parametrize("method", ["rl-fm", "rl-cp", "graft"])
def test_updates_change_only_trainable_parameters(method):
    learner = _learner(tiny_run_config(method))
    assert learner.ready()
    prefix_before = {k: v.clone() for k, v in learner.policy.prefix.state_dict().items()}
    trainable_before = learner.policy.trainable_state_dict()
    critic_before = [p.clone() for p in learner.critic.parameters()]
    for _ in range(3):
        stats = learner.step()
    assert np.isfinite(list(stats.metrics.values())).all()
    for name, value in learner.policy.prefix.state_dict().items():
        assert torch.equal(value, prefix_before[name]), f"prefix weight {name} changed"
    assert all(p.grad is None for p in learner.policy.prefix.parameters())
    changed = [k for k, v in learner.policy.trainable_state_dict().items() if not torch.equal(v, trainable_before[k])]
    assert changed, "no trainable weight moved"
    assert any(not torch.equal(a, b) for a, b in zip(critic_before, learner.critic.parameters(), strict=True))


@pytest.mark.parametrize("method", ["rl-cp", "graft"])
def test_cache_on_equals_cache_off(method):
    base = tiny_run_config(method)
    results = []
    for enabled in (False, True):
        cfg = dataclasses.replace(base, cache=dataclasses.replace(base.cache, enabled=enabled, storage_dtype="float32"))
        learner = _learner(cfg, seed=3)
        for _ in range(4):
            learner.step()
        results.append(
            (learner.policy.trainable_state_dict(), [p.detach().clone() for p in learner.critic.parameters()])
        )
        if enabled:
            assert learner.prefix_source.cache.stats()["hits"] > 0
    (policy_off, critic_off), (policy_on, critic_on) = results
    for name in policy_off:
        torch.testing.assert_close(policy_on[name], policy_off[name], atol=1e-5, rtol=0)
    for a, b in zip(critic_off, critic_on, strict=True):
        torch.testing.assert_close(a, b, atol=1e-5, rtol=0)


def test_publishes_every_p_iterations_and_snapshot_loads():
    cfg = tiny_run_config("graft")  # publish_period = 2
    learner = _learner(cfg)
    learner.step()
    assert learner.publisher.latest() is None
    learner.step()
    snapshot = learner.publisher.latest()
    assert snapshot is not None and snapshot.version == 2
    assert learner.publisher.latest(newer_than=2) is None
    # The snapshot is every trainable weight of the learner as it was at iteration 2.
    published = {k: v.clone() for k, v in snapshot.state.items()}
    at_publish = learner.policy.trainable_state_dict()
    assert set(published) == set(at_publish)
    for name, value in at_publish.items():
        assert torch.equal(published[name], value), name
    actor_policy = GraftPolicy(cfg.model)
    actor_policy.load_trainable_state_dict(snapshot.state)
    learner.step()  # later updates do not leak into the published copy
    after = learner.policy.trainable_state_dict()
    changed = [name for name in after if not torch.equal(after[name], published[name])]
    assert changed, "the third update changed no weight, so the check below would prove nothing"
    actor_state = actor_policy.state_dict()
    for name, value in published.items():
        assert torch.equal(snapshot.state[name], value), name
        assert torch.equal(actor_state[name], value), name


def test_grounding_update_trains_anchors_only():
    cfg = tiny_run_config("graft")
    learner = _learner(cfg)
    assert learner.buffers.proposal_valid_demo_count > 0
    before = learner.policy.trainable_state_dict()
    info = learner.grounding_update()
    assert info["ground/total"] > 0
    after = learner.policy.trainable_state_dict()
    moved = {k for k in before if not torch.equal(before[k], after[k])}
    assert moved and all(k.startswith("anchors.") for k in moved), moved


def test_grounding_runs_every_g_iterations():
    cfg = tiny_run_config("graft-union")  # grounding period = 2
    learner = _learner(cfg)
    first, second = learner.step(), learner.step()
    assert "ground/total" not in first.metrics
    assert "ground/total" in second.metrics
    no_anchor = _learner(tiny_run_config("rl-cp"))
    assert not any(k.startswith("ground/") for k in [*no_anchor.step().metrics, *no_anchor.step().metrics])


def test_state_dict_resumes_exactly():
    cfg = tiny_run_config("graft")
    a = _learner(cfg, seed=5)
    a.step()
    saved = a.state_dict()
    a.step()
    b = _learner(cfg, seed=5)
    b.load_state_dict(saved)
    assert b.iteration == 1
    b.step()
    for name, value in a.policy.trainable_state_dict().items():
        torch.testing.assert_close(b.policy.trainable_state_dict()[name], value, atol=1e-6, rtol=0)


def test_a_resumed_learner_publishes_above_every_logged_version():
    cfg = tiny_run_config("graft")  # publish_period = 2
    a = _learner(cfg, seed=5)
    a.step()
    saved = a.state_dict()  # the checkpoint a crash leaves: iteration 1
    for _ in range(3):
        a.step()  # the actor ran episodes on version 4, whose checkpoint was never written
    b = _learner(cfg, seed=5)
    b.load_state_dict(saved)
    b.version_above(4)
    b.publish()
    assert b.publisher.latest().version == 5, "the resumed weights must not reuse version 4"
    b.step()  # iteration 2: published every P = 2 iterations, under the offset
    assert (b.iteration, b.publisher.latest().version) == (2, 6)
    c = _learner(cfg, seed=5)
    c.load_state_dict(b.state_dict())  # the offset travels with the checkpoint
    assert c.version == 6
    c.version_above(6)  # the newest logged version is this checkpoint's own weights: nothing to skip
    assert c.version == 6 and c.version_offset == 4


@pytest.mark.parametrize("bf16_hardware", [False, True], ids=["no-bf16-hardware", "bf16-hardware"])
def test_bf16_cache_computes_misses_in_bf16_close_to_fp32(bf16_hardware, monkeypatch):
    monkeypatch.setattr("graft_core.prefix_source.bf16_autocast_is_fast", lambda device_type="cpu": bf16_hardware)
    cfg = tiny_run_config("graft")  # default cache: bf16 storage
    learner = _learner(cfg, seed=4)
    assert learner.prefix_source.fresh.bf16 and learner.prefix_source.fresh.autocast == bf16_hardware
    keys = list(learner.buffers.frames.keys())[:6]
    first = learner.prefix_source.get(keys)  # all misses: bf16 autocast, or fp32 rounded to bf16
    again = learner.prefix_source.get(keys)  # all hits, read back from bf16 slabs
    with torch.no_grad():
        reference = learner.policy.encode(batch_from_frames(learner.buffers.frames.get(keys), cfg.model.prefix))
    for name, value in first.to_tensors().items():
        assert value.dtype == again.to_tensors()[name].dtype
        if value.dtype == torch.bool:
            assert torch.equal(value, reference.to_tensors()[name])
            continue
        assert value.dtype == torch.float32
        torch.testing.assert_close(value, again.to_tensors()[name], atol=0, rtol=0)  # a miss and its hit agree
        ref = reference.to_tensors()[name]
        assert (value - ref).norm() / ref.norm().clamp_min(1e-6) < 3e-2, name


def test_q_warmup_keeps_the_actor_update_to_behaviour_cloning():
    cfg = tiny_run_config("rl-cp")
    cfg = dataclasses.replace(cfg, learner=dataclasses.replace(cfg.learner, q_warmup=2, lambda_gen=0.0))
    learner = _learner(cfg)
    losses_bc_only = []
    for _ in range(3):
        m = learner.step().metrics
        losses_bc_only.append(abs(m["actor/loss"] - cfg.learner.lambda_bc * m["actor/bc"]) < 1e-5)
    # The first two iterations ignore Q; from the third the actor loss carries -lambda_q Q as well.
    assert losses_bc_only == [True, True, False]
    assert abs(m["actor/loss"] - (cfg.learner.lambda_bc * m["actor/bc"] - cfg.learner.lambda_q * m["actor/q"])) < 1e-4


def test_bc_source_demo_clones_only_demonstration_buffer_rows():
    cfg = tiny_run_config("rl-cp")
    batch_rows = torch.tensor([False, False, True, True])
    batch = dataclasses.make_dataclass("Rows", ["from_demo"])(batch_rows)
    assert _learner(cfg)._bc_rows(batch) is None  # eq. (actor_objective): every row
    demo_cfg = dataclasses.replace(cfg, learner=dataclasses.replace(cfg.learner, bc_source="demo"))
    learner = _learner(demo_cfg)
    assert torch.equal(learner._bc_rows(batch), batch_rows)
    assert np.isfinite(list(learner.step().metrics.values())).all()
    bad = dataclasses.replace(cfg, learner=dataclasses.replace(cfg.learner, bc_source="online"))
    with pytest.raises(ValueError, match="bc_source"):
        _learner(bad).step()


def test_critic_action_noise_jitters_every_chunk_the_critics_read():
    cfg = tiny_run_config("rl-cp")
    clean = _learner(cfg)
    actions = torch.rand(64, cfg.model.expert.horizon, cfg.model.expert.action_dim) * 2 - 1
    assert torch.equal(clean._critic_actions(actions), actions)
    noisy_cfg = dataclasses.replace(cfg, learner=dataclasses.replace(cfg.learner, critic_action_noise=0.1))
    noisy = _learner(noisy_cfg)
    jitter = noisy._critic_actions(actions) - actions
    assert 0.09 < float(jitter.std()) < 0.11 and abs(float(jitter.mean())) < 0.01
    assert not torch.equal(noisy._critic_actions(actions), noisy._critic_actions(actions))  # fresh each call
    # Every chunk a critic reads goes through it: a' once for the batch's targets, the data's chunk in each critic
    # update, pi(s) in the actor's.
    calls = []
    jitter_fn = noisy._critic_actions
    noisy._critic_actions = lambda a: calls.append(a.shape) or jitter_fn(a)
    assert np.isfinite(list(noisy.step().metrics.values())).all()
    assert len(calls) == 1 + cfg.learner.critic_updates + cfg.learner.actor_updates
    # The jitter has its own stream: after one iteration each, the head's noise is where it is without jitter.
    clean.step()
    assert torch.equal(noisy.noise.get_state(), clean.noise.get_state())


@pytest.mark.parametrize(("method", "key"), [("rl-cp", "cm/loss"), ("rl-fm", "fm/loss")])
def test_the_heads_generative_loss_joins_the_actor_update_only_when_weighted(method, key):
    cfg = tiny_run_config(method)
    assert cfg.learner.lambda_gen == 0.0
    assert key not in _learner(cfg).step().metrics
    cfg = dataclasses.replace(cfg, learner=dataclasses.replace(cfg.learner, lambda_gen=2.0))
    m = _learner(cfg).step().metrics
    expected = cfg.learner.lambda_bc * m["actor/bc"] - cfg.learner.lambda_q * m["actor/q"] + 2.0 * m["actor/gen"]
    assert key in m and abs(m["actor/loss"] - expected) < 1e-4


def test_the_critics_initial_weights_follow_the_seed():
    def critic_weights(seed, global_seed):
        cfg = dataclasses.replace(tiny_run_config("rl-cp"), seed=seed)
        torch.manual_seed(0)
        policy = GraftPolicy(cfg.model)
        torch.manual_seed(global_seed)  # whatever the global generator holds, the run's seed decides
        return torch.cat([p.flatten() for p in Learner(policy, _buffers(cfg), cfg).critic.parameters()])

    assert torch.equal(critic_weights(3, 0), critic_weights(3, 99))
    assert not torch.equal(critic_weights(3, 0), critic_weights(4, 0))


def test_conservative_penalty_is_off_by_default_and_widens_the_data_margin_when_on():
    cfg = tiny_run_config("rl-cp")
    assert "critic/conservative_gap" not in _learner(cfg).step().metrics
    on = dataclasses.replace(cfg, learner=dataclasses.replace(cfg.learner, conservative_alpha=5.0, actor_lr=0.0))
    learner = _learner(on)
    gaps = [learner.step().metrics["critic/conservative_gap"] for _ in range(30)]
    assert all(np.isfinite(gaps))
    assert np.mean(gaps[-5:]) < np.mean(gaps[:5])  # Q off the data falls relative to Q on it


def test_critics_can_read_the_view_tokens():
    cfg = tiny_run_config("graft")
    cfg = dataclasses.replace(cfg, learner=dataclasses.replace(cfg.learner, critic_input="view_tokens"))
    learner = _learner(cfg)
    readers_before = [p.clone() for p in learner.critic.readers.parameters()]
    assert readers_before, "a token-reading critic projects each token with its own weights"
    stats = learner.step()
    assert np.isfinite(list(stats.metrics.values())).all()
    assert any(not torch.equal(a, b) for a, b in zip(readers_before, learner.critic.readers.parameters(), strict=True))


def test_without_rotation_grad_keeps_values_and_stops_only_the_rotations_gradient():
    from graft_core.learner import without_rotation_grad

    actions = torch.randn(2, 3, 7, requires_grad=True)
    out = without_rotation_grad(actions)
    assert torch.equal(out, actions)
    out.sum().backward()
    expected = torch.ones(7)
    expected[3:6] = 0.0
    assert torch.equal(actions.grad, expected.expand(2, 3, 7))


@pytest.mark.parametrize(
    "wrapper, setting, value",
    [("without_rotation_grad", "q_through_rotation", False), ("with_centred_grad", "q_centred_gradient", True)],
)
def test_q_chunk_options_route_the_actors_q_chunk_through_their_wrapper(monkeypatch, wrapper, setting, value):
    import graft_core.learner as learner_module

    calls = []
    real = getattr(learner_module, wrapper)
    monkeypatch.setattr(learner_module, wrapper, lambda a: calls.append(a.shape) or real(a))
    cfg = tiny_run_config("rl-cp")
    on_metrics = _learner(cfg).step().metrics
    assert calls == []  # the paper's default: Q's gradient reaches every component unchanged
    changed = dataclasses.replace(cfg, learner=dataclasses.replace(cfg.learner, **{setting: value}))
    changed_metrics = _learner(changed).step().metrics
    assert len(calls) == 1 and calls[0][-1] == 7
    # The same values on the first step (only gradients differ), so the loss is unchanged.
    assert changed_metrics["actor/loss"] == pytest.approx(on_metrics["actor/loss"], abs=1e-6)


def test_centred_gradient_keeps_values_and_removes_the_batch_mean():
    from graft_core.learner import with_centred_grad

    actions = torch.randn(4, 3, 7, requires_grad=True)
    out = with_centred_grad(actions)
    assert torch.equal(out, actions)
    weights = torch.randn(4, 3, 7)
    (out * weights).sum().backward()
    assert torch.allclose(actions.grad, weights - weights.mean(dim=0, keepdim=True))
    assert torch.allclose(actions.grad.sum(dim=0), torch.zeros(3, 7), atol=1e-6)
