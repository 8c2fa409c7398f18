"""The paper's loss equations on the cases a mutation run found unpinned: eps plumbing, one valid proposal,
several samples in a batch, one anchor, a NaN behind a zero mask, nonzero BC targets over several action dims.

Each value is written out by hand from the equation (docs/mutation.md lists the mutants these kill).
"""

from __future__ import annotations

import math

import pytest
import torch

from graft_core.config import GroundingConfig
from graft_core.losses import (
    actor_loss,
    critic_loss,
    critic_target,
    dice_cost,
    free_dice,
    grounding_loss,
    redundancy_penalty,
    union_dice,
)

LAMBDA_ANC = 0.25
TAU = 0.1


def onehot(index: int, size: int = 4) -> torch.Tensor:
    x = torch.zeros(size)
    x[index] = 1.0
    return x


def rows(*vectors: torch.Tensor) -> torch.Tensor:
    return torch.stack(vectors)[None]


def smin(values: list[float], tau: float = TAU) -> float:
    weights = [math.exp(-v / tau) for v in values]
    return sum(w * v for w, v in zip(weights, values, strict=True)) / sum(weights)


# ----- eq. (dice cost): its eps, and the eps FreeDice and the union Dice hand it -------------------------------
def test_dice_cost_default_eps_is_1e_6():
    # A one-patch region under a one-patch anchor: C = 1 - (2 + eps) / 2 = -eps / 2.
    assert dice_cost(rows(onehot(0)), rows(onehot(0))).item() == pytest.approx(-0.5e-6, abs=1e-7)  # float32


@pytest.mark.parametrize("eps", [1e-6, 0.2])
def test_free_dice_and_union_dice_pass_their_eps_and_count_a_single_valid_proposal(eps):
    # One anchor on the one valid proposal (a second, invalid slot): C = -eps / 2, |V| = 1, N = 1.
    attn = rows(onehot(0))
    masks = rows(onehot(0), onehot(1))
    valid = torch.tensor([[True, False]])
    cost = -eps / 2
    fd = free_dice(attn, masks, valid, TAU, LAMBDA_ANC, eps)
    assert fd.item() == pytest.approx(cost + LAMBDA_ANC * cost, abs=1e-7)  # coverage / 1 + lambda / 1 * smin
    assert union_dice(attn, masks, valid, eps).item() == pytest.approx(cost, abs=1e-7)
    # And with a partly covered region of two patches: C = 1 - (2 * 0.5 + eps) / (1 + 2).
    half = rows(torch.tensor([0.5, 0.0, 0.5, 0.0]))
    two = rows(torch.tensor([1.0, 1.0, 0.0, 0.0]), onehot(3))
    cost = 1.0 - (1.0 + eps) / 3.0
    assert free_dice(half, two, valid, TAU, LAMBDA_ANC, eps).item() == pytest.approx((1 + LAMBDA_ANC) * cost, abs=1e-7)
    assert union_dice(half, two, valid, eps).item() == pytest.approx(cost, abs=1e-7)


# ----- several samples: each row is its own sample --------------------------------------------------------------
def _two_samples():
    """Sample 0: two anchors covering two valid regions; sample 1: both anchors on region 0, one of three valid."""
    attn = torch.cat([rows(onehot(0), onehot(1)), rows(onehot(0), onehot(0))])  # (2, 2, 4)
    masks = torch.cat([rows(onehot(0), onehot(1), onehot(2)), rows(onehot(0), onehot(1), onehot(2))])
    valid = torch.tensor([[True, True, False], [True, True, True]])
    return attn, masks, valid


def test_batched_losses_equal_each_sample_alone():
    attn, masks, valid = _two_samples()
    fd = free_dice(attn, masks, valid, TAU, LAMBDA_ANC)
    ud = union_dice(attn, masks, valid)
    dup = redundancy_penalty(attn, masks, valid, m_dup=0.5)
    assert fd.shape == ud.shape == dup.shape == (2,)
    for b in range(2):
        one = (attn[b : b + 1], masks[b : b + 1], valid[b : b + 1])
        assert fd[b].item() == pytest.approx(free_dice(*one, TAU, LAMBDA_ANC).item(), abs=1e-7)
        assert ud[b].item() == pytest.approx(union_dice(*one).item(), abs=1e-7)
        assert dup[b].item() == pytest.approx(redundancy_penalty(*one, m_dup=0.5).item(), abs=1e-7)
    # By hand (costs up to eps): sample 1's anchors both on region 0 of three valid regions.
    coverage = (0.0 + 1.0 + 1.0) / 3  # region 0 covered, regions 1 and 2 not
    attachment = LAMBDA_ANC / 2 * (2 * smin([0.0, 1.0, 1.0]))
    assert fd[1].item() == pytest.approx(coverage + attachment, abs=1e-5)
    assert dup.tolist() == pytest.approx([0.0, 0.5], abs=1e-6)  # orthogonal; identical (cosine 1 - 0.5)


# ----- eq. (grounding_loss): the per-view mean over supervised samples ----------------------------------------
def test_each_views_terms_are_averaged_over_its_supervised_samples_only():
    attn, masks2, valid2 = _two_samples()
    # Three samples: the two above and one with no valid proposal (a zero that must not enter the mean).
    attn = torch.cat([attn, rows(onehot(3), onehot(3))])
    masks = torch.cat([masks2, rows(onehot(0), onehot(1), onehot(2))])
    valid = torch.cat([valid2, torch.tensor([[False, False, False]])])
    by_view = {"side": attn, "wrist": attn}
    masks_v = torch.stack([masks, torch.zeros_like(masks)], dim=1)  # (B, V, K, P): the wrist has none valid
    valid_v = torch.stack([valid, torch.zeros_like(valid)], dim=1)
    cfg = GroundingConfig(objective="freedice", m_dup=0.5)
    loss, info = grounding_loss(by_view, masks_v, valid_v, cfg, ("side", "wrist"))
    fd = free_dice(attn[:2], masks[:2], valid[:2], cfg.tau_d, cfg.lambda_anc)
    dup = redundancy_penalty(attn[:2], masks[:2], valid[:2], cfg.m_dup)
    assert info["ground/fd_side"] == pytest.approx(fd.mean().item(), abs=1e-6)
    assert info["ground/dup_side"] == pytest.approx(dup.mean().item(), abs=1e-6)
    assert info["ground/valid_side"] == pytest.approx(2 / 3)
    assert info["ground/dup"] == pytest.approx(dup.mean().item(), abs=1e-6)  # the wrist has no supervised sample
    assert loss.item() == pytest.approx(cfg.alpha * fd.mean().item() + cfg.beta * dup.mean().item(), abs=1e-6)


def test_grounding_loss_names_the_objectives_it_takes():
    attn = {"side": rows(onehot(0), onehot(1))}
    none = GroundingConfig(objective="none")
    with pytest.raises(ValueError, match="'freedice' or 'union', not 'none'"):
        grounding_loss(attn, torch.zeros(1, 1, 1, 4), torch.zeros(1, 1, 1, dtype=torch.bool), none, ("side",))


# ----- eq. (grounding_loss), L_dup: fewer than two anchors -----------------------------------------------------
def test_redundancy_with_one_anchor_is_a_differentiable_zero_per_sample():
    logits = torch.randn(3, 1, 4, requires_grad=True)
    masks = torch.ones(3, 2, 4)
    valid = torch.ones(3, 2, dtype=torch.bool)
    dup = redundancy_penalty(torch.softmax(logits, dim=-1), masks, valid, m_dup=0.0)
    assert dup.shape == (3,) and dup.tolist() == [0.0, 0.0, 0.0]
    assert dup.requires_grad
    dup.sum().backward()
    assert torch.isfinite(logits.grad).all() and logits.grad.abs().sum().item() == 0.0


# ----- eq. (critic_target): m = 0 ignores whatever the target critics say -------------------------------------
def test_critic_target_ignores_inf_and_nan_next_values_where_m_is_zero():
    rewards = torch.tensor([0.5, 1.0, 0.25])
    bootstrap = torch.tensor([0.0, 0.0, 1.0])
    next_q = torch.tensor([[float("inf"), float("nan"), 2.0], [float("inf"), float("nan"), 4.0]])
    y = critic_target(rewards, bootstrap, next_q, gamma=0.5)
    assert y.tolist() == [0.5, 1.0, 0.25 + 0.5 * 2.0]


# ----- eq. (critic_objective): the logged loss and means -------------------------------------------------------
def test_critic_loss_logs_its_total_and_means():
    q = torch.tensor([[1.0, 3.0], [0.0, 2.0]])
    target = torch.tensor([2.0, 2.0])
    loss, info = critic_loss(q, target)
    assert loss.item() == pytest.approx(1.0 + 2.0)  # critic 0: (1 + 1) / 2; critic 1: (4 + 0) / 2
    assert info["critic/loss"] == pytest.approx(3.0)
    assert info["critic/q_mean"] == pytest.approx(1.5) and info["critic/target_mean"] == pytest.approx(2.0)


# ----- eq. (actor_objective): ||a - pi(s)||^2 over the whole chunk, nonzero targets -----------------------------
def test_actor_loss_bc_is_the_squared_distance_to_nonzero_targets_over_every_action_dim():
    pred = torch.tensor([[[1.0, 0.0], [0.0, 2.0]], [[0.5, 0.5], [1.0, -1.0]]], requires_grad=True)  # (B=2, H=2, A=2)
    target = torch.tensor([[[0.0, 1.0], [0.0, 1.0]], [[0.5, 0.0], [-1.0, -1.0]]])
    q = torch.tensor([1.0, -1.0])
    gen = torch.tensor(0.3)
    loss, info = actor_loss(pred, target, q, generative_loss=gen)  # lambda_bc 0.5, lambda_q 1, lambda_gen 1
    bc = ((1 + 1 + 0 + 1) + (0 + 0.25 + 4 + 0)) / 2  # sum over H and A, mean over B
    assert info["actor/bc"] == pytest.approx(bc)
    assert info["actor/q"] == pytest.approx(0.0)
    assert loss.item() == pytest.approx(0.5 * bc - 0.0 + 1.0 * 0.3)
    loss.backward()
    torch.testing.assert_close(pred.grad, 0.5 * 2 * (pred.detach() - target) / 2)
