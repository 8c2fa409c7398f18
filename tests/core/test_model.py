"""The model's shapes and contracts: prefix K/V, anchors, both heads, critics."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from graft_core.model.critics import TwinCritic
from graft_core.model.obs import batch_from_observations
from graft_core.model.policy import GraftPolicy
from graft_core.synthetic import synthetic_episode
from tests.tiny_config import tiny_run_config


def _obs(cfg, n=3, seed=0, instruction=None):
    ep = synthetic_episode("e", n, cfg.model.prefix, np.random.default_rng(seed))
    observations = ep.observations[:n]
    if instruction is not None:
        observations = [{**o, "instruction": instruction} for o in observations]
    return batch_from_observations(observations, cfg.model.prefix)


@pytest.mark.parametrize("method", ["rl-fm", "rl-cp", "graft-union", "graft"])
def test_sampled_chunks_have_shape_and_range(method):
    cfg = tiny_run_config(method)
    torch.manual_seed(0)
    policy = GraftPolicy(cfg.model)
    # Large state values push the raw output beyond the bounds; the chunk must still be clamped.
    obs = _obs(cfg, n=4)
    obs.state = obs.state * 50
    out = policy.infer(obs)
    assert out.actions.shape == (4, 10, 7)
    assert out.actions.abs().max() <= 1.0
    assert torch.isfinite(out.actions).all()
    attention = policy.patch_attention(out)
    patches = cfg.model.prefix.patches_per_view
    n = cfg.model.anchors.num_anchors if cfg.model.anchors.enabled else 1
    for view in cfg.model.prefix.views:
        assert attention[view].shape == (4, n, patches)


def test_prefix_kv_has_backbone_shape():
    cfg = tiny_run_config("graft")
    policy = GraftPolicy(cfg.model)
    prefix = policy.encode(_obs(cfg, n=2, instruction="open the dish"))
    pc = cfg.model.prefix
    assert len(prefix.keys) == pc.depth
    assert prefix.keys[0].shape == (2, pc.num_kv_heads, pc.num_tokens, pc.head_dim)
    assert prefix.view_tokens["side"].shape == (2, pc.patches_per_view, pc.width)
    assert prefix.context.shape == (2, pc.width)
    # Image tokens and the 4 text tokens (BOS + 3 words) are attended; text padding is masked out.
    assert prefix.pad_mask.sum(1).tolist() == [2 * pc.patches_per_view + 4] * 2


def test_anchor_attention_is_a_distribution_and_weights_follow_eq_reweighting():
    cfg = tiny_run_config("graft")
    policy = GraftPolicy(cfg.model)
    anchors = policy.condition(policy.encode(_obs(cfg)))
    for view in cfg.model.prefix.views:
        torch.testing.assert_close(anchors.attention[view].sum(-1), torch.ones(3, cfg.model.anchors.num_anchors))
        torch.testing.assert_close(anchors.weights[view].sum(-1), torch.ones(3))
    n_tokens = len(cfg.model.prefix.views) * cfg.model.anchors.num_anchors
    assert anchors.tokens.shape == (3, n_tokens, cfg.model.expert.width)


def test_consistency_boundary_condition_is_identity_at_sigma_min():
    cfg = tiny_run_config("rl-cp")
    policy = GraftPolicy(cfg.model)
    prefix = policy.encode(_obs(cfg))
    x = torch.randn(3, 10, 7)
    sigma = torch.full((3,), cfg.model.expert.sigma_min)
    out, _ = policy.head.denoise(prefix, torch.zeros(3, 8), None, x, sigma)
    torch.testing.assert_close(out, x)


def test_consistency_sample_is_stochastic_and_seeded():
    cfg = tiny_run_config("rl-cp")
    policy = GraftPolicy(cfg.model)
    obs = _obs(cfg, n=1)
    prefix = policy.encode(obs)
    a = policy.act(prefix, obs.state, generator=torch.Generator().manual_seed(1)).actions
    b = policy.act(prefix, obs.state, generator=torch.Generator().manual_seed(1)).actions
    c = policy.act(prefix, obs.state, generator=torch.Generator().manual_seed(2)).actions
    torch.testing.assert_close(a, b)
    assert not torch.allclose(a, c)


def test_twin_critics_are_independent():
    cfg = tiny_run_config("graft")
    critic = TwinCritic(cfg.model.critic, 64, 8, 10, 7)
    q = critic(torch.randn(5, 64), torch.randn(5, 8), torch.rand(5, 10, 7))
    assert q.shape == (2, 5)
    assert not torch.allclose(q[0], q[1])


def test_a_token_reading_critic_sees_where_things_are():
    cfg = tiny_run_config("graft")
    torch.manual_seed(0)
    critic = TwinCritic(cfg.model.critic, 64, 8, 10, 7, num_tokens=2 * 16, token_width=4)
    tokens, state, chunk = torch.randn(3, 2, 16, 64), torch.randn(3, 8), torch.rand(3, 10, 7)
    q = critic(tokens, state, chunk)
    assert q.shape == (2, 3)
    moved = tokens.roll(1, dims=2)  # the same patch contents, one patch over in every view
    assert not torch.allclose(critic(moved, state, chunk), q)
    with pytest.raises(ValueError, match="needs both"):
        TwinCritic(cfg.model.critic, 64, 8, 10, 7, num_tokens=32)


def test_a_token_reading_critics_readers_run_together_as_each_would_alone():
    cfg = tiny_run_config("graft")
    torch.manual_seed(0)
    critic = TwinCritic(cfg.model.critic, 64, 8, 10, 7, num_tokens=2 * 16, token_width=4)
    tokens, state, chunk = torch.randn(3, 2, 16, 64), torch.randn(3, 8), torch.rand(3, 10, 7)
    alone = torch.stack(
        [
            net(torch.cat([reader(tokens).flatten(1), state, chunk.flatten(1)], dim=-1)).squeeze(-1)
            for reader, net in zip(critic.readers, critic.nets, strict=True)
        ]
    )  # (C, B)
    torch.testing.assert_close(critic(tokens, state, chunk), alone, atol=1e-6, rtol=1e-5)


def test_trainable_weights_round_trip_and_reject_mismatch():
    cfg = tiny_run_config("graft")
    torch.manual_seed(0)
    a = GraftPolicy(cfg.model)
    torch.manual_seed(1)
    b = GraftPolicy(cfg.model)
    b.load_trainable_state_dict(a.trainable_state_dict())
    for (name, pa), pb in zip(a.state_dict().items(), b.state_dict().values(), strict=True):
        if not name.startswith("prefix."):
            assert torch.equal(pa, pb), name
    no_anchor = GraftPolicy(tiny_run_config("rl-cp").model)
    with pytest.raises(ValueError, match="do not match"):
        no_anchor.load_trainable_state_dict(a.trainable_state_dict())


def test_wrong_image_size_is_a_clear_error():
    cfg = tiny_run_config("graft")
    policy = GraftPolicy(cfg.model)
    obs = _obs(cfg)
    obs.images["side"] = torch.zeros(3, 16, 16, 3, dtype=torch.uint8)
    with pytest.raises(ValueError, match="expected images of shape"):
        policy.encode(obs)


def test_state_normalizer_standardises_with_a_floor():
    from graft_core.model.state_norm import MIN_STD, StateNormalizer

    rng = np.random.default_rng(0)
    states = torch.from_numpy(rng.normal([0.4, 0.0, 0.1, 1.0], [0.03, 0.05, 0.04, 0.0], (500, 4)).astype(np.float32))
    norm = StateNormalizer(4)
    assert torch.equal(norm(states), states)  # identity until fitted
    norm.fit(states)
    out = norm(states)  # (N, 4)
    assert torch.allclose(out[:, :3].mean(0), torch.zeros(3), atol=1e-4)
    assert torch.allclose(out[:, :3].std(0, unbiased=False), torch.ones(3), atol=1e-4)
    assert norm.std[3] == MIN_STD and torch.allclose(out[:, 3], torch.zeros(500))  # constant: not blown up
    assert set(norm.state_dict()) == {"mean", "std"}  # buffers: saved with the weights, never trained
    assert list(norm.parameters()) == []


def test_the_expert_reads_the_standardised_state():
    cfg = tiny_run_config("rl-cp").model
    policy = GraftPolicy(cfg).eval()
    episode = synthetic_episode("e", 1, cfg.prefix, np.random.default_rng(0))
    obs = batch_from_observations(episode.observations[:1], cfg.prefix)
    before = policy.infer(obs, torch.Generator().manual_seed(0)).actions
    policy.head.expert.state_norm.mean += 0.5  # another fit changes what the expert sees
    after = policy.infer(obs, torch.Generator().manual_seed(0)).actions
    assert not torch.allclose(before, after)


def test_trainable_weights_without_the_state_statistics_are_refused():
    policy = GraftPolicy(tiny_run_config("graft").model)
    older = {k: v for k, v in policy.trainable_state_dict().items() if ".state_norm." not in k}
    with pytest.raises(ValueError, match="missing"):
        policy.load_trainable_state_dict(older)


def test_state_and_time_reach_every_action_token_without_attention():
    # With every expert layer's attention output zeroed, the action tokens still see state and time:
    # they are added to each action token, not only offered as tokens to attend to.
    cfg = tiny_run_config("rl-cp").model
    policy = GraftPolicy(cfg).eval()
    expert = policy.head.expert
    with torch.no_grad():
        for layer in expert.layers:
            layer.out.weight.zero_()
    prefix = policy.encode(_obs(tiny_run_config("rl-cp"), n=2))
    chunk = torch.zeros(2, cfg.expert.horizon, cfg.expert.action_dim)
    state = torch.zeros(2, 8)
    time = torch.zeros(2)
    base, _ = expert(prefix, state, None, chunk, time)
    moved_state, _ = expert(prefix, state + 1.0, None, chunk, time)
    moved_time, _ = expert(prefix, state, None, chunk, time + 1.0)
    assert not torch.allclose(base, moved_state)
    assert not torch.allclose(base, moved_time)


@pytest.mark.parametrize("hide", [False, True])
def test_hiding_the_tcp_xy_makes_the_expert_blind_to_it_and_only_to_it(hide):
    cfg = tiny_run_config("rl-cp")
    model = dataclasses.replace(cfg.model, expert=dataclasses.replace(cfg.model.expert, hide_tcp_xy=hide))
    torch.manual_seed(0)
    policy = GraftPolicy(model).eval()
    obs = _obs(cfg, n=2)
    expert = policy.head.expert
    prefix = policy.encode(obs)
    noisy, time = torch.randn(2, 10, 7), torch.full((2,), 0.5)

    def output(state):
        return expert(prefix, state, None, noisy, time)[0]

    moved_xy, moved_z = obs.state.clone(), obs.state.clone()
    moved_xy[:, :2] += 0.05
    moved_z[:, 2] += 0.05
    with torch.no_grad():
        base, after_xy, after_z = output(obs.state), output(moved_xy), output(moved_z)
    assert torch.equal(base, after_xy) == hide
    assert not torch.equal(base, after_z)


@pytest.mark.parametrize("option", [{"fuse_context": True}, {"keypoints": 3}])
def test_image_readouts_added_to_the_state_token_reach_the_actions_without_attention(option):
    # With every expert layer's attention output zeroed, a different image still changes the output
    # through the pooled context or the soft-argmax keypoints, and the default expert has neither path.
    cfg = tiny_run_config("rl-cp")
    for enabled in (False, True):
        expert_cfg = dataclasses.replace(cfg.model.expert, **(option if enabled else {}))
        torch.manual_seed(0)
        policy = GraftPolicy(dataclasses.replace(cfg.model, expert=expert_cfg)).eval()
        expert = policy.head.expert
        with torch.no_grad():
            for layer in expert.layers:
                layer.out.weight.zero_()
        obs = _obs(cfg, n=2)
        flipped = dataclasses.replace(obs, images={v: x.flip(1) for v, x in obs.images.items()})
        noisy, time = torch.randn(2, 10, 7), torch.full((2,), 0.5)
        with torch.no_grad():
            base = expert(policy.encode(obs), obs.state, None, noisy, time)[0]
            moved = expert(policy.encode(flipped), obs.state, None, noisy, time)[0]
        assert torch.equal(base, moved) != enabled


def test_keypoints_are_expected_patch_positions():
    from graft_core.model.action_expert import SpatialKeypoints

    keypoints = SpatialKeypoints(("side",), token_width=4, patches_per_view=9, keypoints=1, width=2)
    with torch.no_grad():
        keypoints.logits[0].weight.zero_()
        keypoints.logits[0].weight[0, 0] = 100.0  # keypoint 0 picks the patch whose channel 0 is high
        keypoints.logits[0].bias.zero_()
        keypoints.out.weight.copy_(torch.eye(2))
        keypoints.out.bias.zero_()
    tokens = torch.zeros(1, 9, 4)
    tokens[0, 5, 0] = 1.0  # row 1, column 2 of the 3x3 grid
    assert torch.allclose(keypoints({"side": tokens}), torch.tensor([[0.0, 1.0]]), atol=1e-4)
    with pytest.raises(ValueError, match="square patch grid"):
        SpatialKeypoints(("side",), token_width=4, patches_per_view=8, keypoints=1, width=2)
