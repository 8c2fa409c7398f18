"""Fast unit tests of graft_core.losses against hand-computed values."""

from __future__ import annotations

import math

import pytest
import torch

from graft_core.config import GroundingConfig
from graft_core.losses import (
    actor_loss,
    conservative_penalty,
    consistency_training_loss,
    critic_loss,
    critic_target,
    dice_cost,
    flow_matching_loss,
    free_dice,
    grounding_loss,
    ict_noise_index_probs,
    karras_sigmas,
    pseudo_huber,
    redundancy_penalty,
    soft_min,
    union_dice,
)

EPS = 1e-6
TAU = 0.1
LAMBDA_ANC = 0.25


def onehot(index: int, size: int = 4) -> torch.Tensor:
    x = torch.zeros(size)
    x[index] = 1.0
    return x


def rows(*vectors: torch.Tensor) -> torch.Tensor:
    """Stack vectors into a batch of one: (1, len(vectors), P)."""
    return torch.stack(vectors)[None]


def smin_pair(low: float, high: float, tau: float = TAU) -> float:
    """smin over two values, written out: the softmax(-c / tau) weighted mean."""
    w_low, w_high = math.exp(-low / tau), math.exp(-high / tau)
    return (w_low * low + w_high * high) / (w_low + w_high)


# --- dice cost ---------------------------------------------------------------------------------


def test_dice_cost_perfect_match_is_zero():
    # A one-patch region has ||M||_1 = 1 = ||A||_1, so the anchor on it attains C = -eps / 2.
    cost = dice_cost(rows(onehot(0)), rows(onehot(0)), EPS)
    assert cost.shape == (1, 1, 1)
    assert cost.item() == pytest.approx(-EPS / 2, abs=1e-7)


def test_dice_cost_disjoint_is_one():
    cost = dice_cost(rows(onehot(2)), rows(onehot(0)), EPS)
    assert cost.item() == pytest.approx(1.0 - EPS / 2, abs=1e-7)


def test_dice_cost_multi_patch_floor_as_written():
    # ||M||_1 = 2: any anchor wholly inside the region costs 1 - (2 + eps) / 3, spread or peaked.
    region = torch.tensor([1.0, 1.0, 0.0, 0.0])
    spread = torch.tensor([0.5, 0.5, 0.0, 0.0])
    cost = dice_cost(rows(spread, onehot(0), onehot(3)), rows(region), EPS)[0, :, 0]
    expected_inside = 1.0 - (2.0 + EPS) / 3.0
    assert cost[0].item() == pytest.approx(expected_inside, abs=1e-7)
    assert cost[1].item() == pytest.approx(expected_inside, abs=1e-7)
    assert cost[2].item() == pytest.approx(1.0 - EPS / 3.0, abs=1e-7)


def test_dice_cost_all_zero_is_finite():
    attn = torch.zeros(1, 2, 4, requires_grad=True)
    cost = dice_cost(attn, torch.zeros(1, 3, 4), EPS)
    cost.sum().backward()
    assert torch.isfinite(cost).all() and torch.isfinite(attn.grad).all()
    assert cost.abs().max().item() == pytest.approx(0.0, abs=1e-6)  # eps / max(0, eps) = 1


# --- soft-min ----------------------------------------------------------------------------------


def test_soft_min_limits():
    costs = torch.tensor([0.3, 0.1, 0.7])
    assert soft_min(costs, tau=1e-3).item() == pytest.approx(0.1, abs=1e-6)
    assert soft_min(costs, tau=1e4).item() == pytest.approx(costs.mean().item(), abs=1e-4)
    assert soft_min(costs, tau=0.1).item() == pytest.approx(
        sum(c * math.exp(-c / 0.1) for c in (0.3, 0.1, 0.7)) / sum(math.exp(-c / 0.1) for c in (0.3, 0.1, 0.7)),
        abs=1e-6,
    )


def test_soft_min_mask_excludes_and_empty_is_zero():
    costs = torch.tensor([[0.3, 0.1, 0.7], [0.3, 0.1, 0.7]], requires_grad=True)
    mask = torch.tensor([[True, False, True], [False, False, False]])
    out = soft_min(costs, tau=1e-3, mask=mask, dim=1)
    assert out[0].item() == pytest.approx(0.3, abs=1e-6)  # the masked 0.1 is not the minimum
    assert out[1].item() == 0.0
    out.sum().backward()
    assert torch.isfinite(costs.grad).all()
    assert costs.grad[1].abs().sum().item() == 0.0


# --- FreeDice and union Dice ---------------------------------------------------------------------


def two_regions() -> tuple[torch.Tensor, torch.Tensor]:
    """Two disjoint one-patch proposals, both valid: masks (1, 2, 4), valid (1, 2)."""
    return rows(onehot(0), onehot(1)), torch.tensor([[True, True]])


def test_free_dice_and_union_differ_on_two_regions():
    masks, valid = two_regions()
    s = smin_pair(0.0, 1.0)  # every cost below is shifted by -eps / 2, so every smin is too

    # Each anchor exactly on its own region: costs [[0, 1], [1, 0]].
    covering = rows(onehot(0), onehot(1))
    fd = free_dice(covering, masks, valid, TAU, LAMBDA_ANC, EPS)
    coverage = (s + s) / 2
    attachment = LAMBDA_ANC / 2 * (s + s)
    assert fd.item() == pytest.approx(coverage + attachment - (1 + LAMBDA_ANC) * EPS / 2, abs=1e-7)
    assert fd.item() < 1e-3

    # The union target has ||U||_1 = 2: each anchor, wholly inside U, costs 1 - (2 + eps) / 3.
    ud = union_dice(covering, masks, valid, EPS)
    assert ud.item() == pytest.approx(1.0 - (2.0 + EPS) / 3.0, abs=1e-7)
    assert ud.item() > 0.3

    # Both anchors collapsed onto region 0: costs [[0, 1], [0, 1]]. The union cannot tell; FreeDice can.
    collapsed = rows(onehot(0), onehot(0))
    fd_collapsed = free_dice(collapsed, masks, valid, TAU, LAMBDA_ANC, EPS)
    coverage = (0.0 + 1.0) / 2
    attachment = LAMBDA_ANC / 2 * (s + s)
    assert fd_collapsed.item() == pytest.approx(coverage + attachment - (1 + LAMBDA_ANC) * EPS / 2, abs=1e-6)
    assert union_dice(collapsed, masks, valid, EPS).item() == pytest.approx(ud.item(), abs=1e-7)


def test_invalid_proposals_are_ignored():
    masks, valid = two_regions()
    attn = torch.softmax(torch.randn(1, 3, 4, generator=torch.Generator().manual_seed(0)), dim=-1)
    reference_fd = free_dice(attn, masks, valid, TAU, LAMBDA_ANC, EPS)
    reference_ud = union_dice(attn, masks, valid, EPS)
    valid3 = torch.tensor([[True, True, False]])
    results = []
    for junk in (torch.zeros(4), torch.ones(4), torch.tensor([0.0, 0.0, 1.0, 0.3])):
        logits = attn.log().clone().requires_grad_(True)
        a = torch.softmax(logits, dim=-1)
        masks3 = torch.cat([masks, junk[None, None]], dim=1)  # (1, 3, 4)
        fd = free_dice(a, masks3, valid3, TAU, LAMBDA_ANC, EPS)
        ud = union_dice(a, masks3, valid3, EPS)
        (fd + ud).sum().backward()
        results.append((fd.item(), ud.item(), logits.grad.clone()))
    for fd, ud, grad in results:
        assert fd == pytest.approx(reference_fd.item(), abs=1e-7)
        assert ud == pytest.approx(reference_ud.item(), abs=1e-7)
        assert torch.allclose(grad, results[0][2], atol=1e-7)


@pytest.mark.parametrize("zero_masks", [False, True])
def test_all_invalid_sample_is_exactly_zero_with_finite_grad(zero_masks: bool):
    logits = torch.randn(2, 3, 4, requires_grad=True)
    attn = torch.softmax(logits, dim=-1)
    masks = torch.zeros(2, 2, 4) if zero_masks else torch.rand(2, 2, 4)
    valid = torch.tensor([[True, False], [False, False]])
    fd = free_dice(attn, masks, valid, TAU, LAMBDA_ANC, EPS)
    ud = union_dice(attn, masks, valid, EPS)
    dup = redundancy_penalty(attn, masks, valid, m_dup=0.0)
    assert fd[1].item() == 0.0 and ud[1].item() == 0.0 and dup[1].item() == 0.0
    (fd.sum() + ud.sum() + dup.sum()).backward()
    assert torch.isfinite(logits.grad).all()
    assert logits.grad[1].abs().sum().item() == 0.0


def test_sample_values_do_not_depend_on_the_batch():
    masks, valid = two_regions()
    attn = rows(onehot(0), onehot(1))
    alone = free_dice(attn, masks, valid, TAU, LAMBDA_ANC, EPS)
    batch = free_dice(
        torch.cat([attn, attn]),
        torch.cat([masks, masks]),
        torch.tensor([[True, True], [False, False]]),
        TAU,
        LAMBDA_ANC,
    )
    assert batch[0].item() == pytest.approx(alone.item(), abs=1e-8)
    assert batch[1].item() == 0.0


def test_gradient_reaches_attention_and_descends():
    masks, valid = two_regions()
    logits = torch.zeros(1, 2, 4, requires_grad=True)
    fd = free_dice(torch.softmax(logits, dim=-1), masks, valid, TAU, LAMBDA_ANC, EPS)
    fd.sum().backward()
    assert logits.grad.abs().sum().item() > 0
    with torch.no_grad():
        stepped = logits - 1.0 * logits.grad
    after = free_dice(torch.softmax(stepped, dim=-1), masks, valid, TAU, LAMBDA_ANC, EPS)
    assert after.item() < fd.item()
    # Mass moves into the regions and away from the uncovered patches 2, 3.
    assert (logits.grad[0, :, 2:] > 0).all()


# --- redundancy ----------------------------------------------------------------------------------


def test_redundancy_identical_anchors_inside_union_are_penalised():
    region = torch.tensor([[[1.0, 1.0, 1.0, 0.0]]])  # (1, 1, 4)
    valid = torch.tensor([[True]])
    same = torch.tensor([0.3, 0.3, 0.3, 0.1])
    dup = redundancy_penalty(rows(same, same), region, valid, m_dup=0.9)
    assert dup.item() == pytest.approx(1.0 - 0.9, abs=1e-6)  # cosine 1, whatever the region's size
    # Three anchors, two duplicates: one of three pairs fires.
    dup3 = redundancy_penalty(rows(same, same, onehot(3)), region, valid, m_dup=0.9)
    assert dup3.item() == pytest.approx((1.0 - 0.9) / 3, abs=1e-6)


def test_redundancy_orthogonal_or_outside_union_is_zero():
    region = torch.tensor([[[1.0, 1.0, 0.0, 0.0]]])
    valid = torch.tensor([[True]])
    assert redundancy_penalty(rows(onehot(0), onehot(1)), region, valid, m_dup=0.9).item() == 0.0
    # Raw cosine 0.81 / 0.82 ~ 0.99 (shared mass on patch 2), but inside the union they are disjoint.
    a = torch.tensor([0.1, 0.0, 0.9, 0.0])
    b = torch.tensor([0.0, 0.1, 0.9, 0.0])
    assert torch.nn.functional.cosine_similarity(a, b, dim=0).item() > 0.9
    assert redundancy_penalty(rows(a, b), region, valid, m_dup=0.9).item() == 0.0


def test_redundancy_anchor_off_union_has_finite_grad():
    attn = rows(onehot(0), onehot(0)).requires_grad_(True)  # all mass outside the union below
    region = torch.tensor([[[0.0, 0.0, 1.0, 1.0]]])
    dup = redundancy_penalty(attn, region, torch.tensor([[True]]), m_dup=0.0)
    dup.sum().backward()
    assert dup.item() == 0.0 and torch.isfinite(attn.grad).all()


# --- grounding loss ------------------------------------------------------------------------------


def grounding_batch() -> tuple[dict[str, torch.Tensor], torch.Tensor, torch.Tensor, torch.Tensor]:
    """B=2, V=2, K=2, P=4, N=2: side sample 0 has two regions and collapsed anchors; nothing else valid."""
    logits = torch.full((2, 2, 2, 4), -50.0)
    logits[:, :, :, 0] = 50.0  # every anchor of every view on patch 0
    logits.requires_grad_(True)
    attn = torch.softmax(logits, dim=-1)
    masks = torch.zeros(2, 2, 2, 4)
    masks[0, 0, 0, 0] = 1.0
    masks[0, 0, 1, 1] = 1.0
    masks[1, 0] = torch.rand(2, 4)  # invalid content
    masks[:, 1] = torch.rand(2, 2, 4)  # the wrist view has only invalid proposals
    valid = torch.zeros(2, 2, 2, dtype=torch.bool)
    valid[0, 0] = True
    return {"side": attn[:, 0], "wrist": attn[:, 1]}, masks, valid, logits


def test_grounding_loss_freedice_hand_value():
    attn_by_view, masks, valid, logits = grounding_batch()
    cfg = GroundingConfig(objective="freedice")
    loss, info = grounding_loss(attn_by_view, masks, valid, cfg, ("side", "wrist"))
    s = smin_pair(0.0, 1.0, cfg.tau_d)
    fd_side = 0.5 + cfg.lambda_anc / 2 * (s + s)  # collapsed anchors, averaged over sample 0 only
    dup = 1.0 - cfg.m_dup  # identical anchors: cosine 1
    assert info["ground/fd_side"] == pytest.approx(fd_side, abs=1e-5)
    assert info["ground/fd_wrist"] == 0.0
    assert info["ground/dup"] == pytest.approx(dup, abs=1e-5)
    assert loss.item() == pytest.approx(cfg.alpha * fd_side + cfg.beta * dup, abs=1e-5)
    assert info["ground/total"] == pytest.approx(loss.item())
    assert info["ground/valid_side"] == 0.5
    assert all(isinstance(v, float) for v in info.values())
    loss.backward()
    assert torch.isfinite(logits.grad).all()


def test_grounding_loss_union_swaps_only_the_matching_term():
    attn_by_view, masks, valid, _ = grounding_batch()
    cfg = GroundingConfig(objective="union")
    loss, info = grounding_loss(attn_by_view, masks, valid, cfg, ("side", "wrist"))
    ud_side = 1.0 - (2.0 + EPS) / 3.0
    dup = 1.0 - cfg.m_dup
    assert info["ground/fd_side"] == pytest.approx(ud_side, abs=1e-5)
    assert loss.item() == pytest.approx(cfg.alpha * ud_side + cfg.beta * dup, abs=1e-5)


def test_grounding_loss_without_any_valid_proposal_is_a_differentiable_zero():
    attn_by_view, masks, valid, logits = grounding_batch()
    loss, info = grounding_loss(attn_by_view, masks, torch.zeros_like(valid), GroundingConfig(), ("side", "wrist"))
    assert loss.item() == 0.0 and info["ground/total"] == 0.0
    assert loss.requires_grad
    loss.backward()
    assert logits.grad.abs().sum().item() == 0.0


def test_grounding_loss_rejects_none_objective():
    attn_by_view, masks, valid, _ = grounding_batch()
    with pytest.raises(ValueError):
        grounding_loss(attn_by_view, masks, valid, GroundingConfig(objective="none"), ("side", "wrist"))


# --- critic --------------------------------------------------------------------------------------


def test_critic_target_uses_min_of_twins_and_respects_bootstrap():
    rewards = torch.tensor([1.0, 2.0])
    bootstrap = torch.tensor([1.0, 0.0])
    next_q = torch.tensor([[5.0, float("inf")], [3.0, 7.0]], requires_grad=True)  # (C=2, B=2)
    y = critic_target(rewards, bootstrap, next_q, gamma=0.98)
    assert y[0].item() == pytest.approx(1.0 + 0.98 * 3.0)
    assert y[1].item() == 2.0
    assert not y.requires_grad


def test_critic_loss_sums_each_critics_mse():
    q_pred = torch.tensor([[1.0, 2.0], [3.0, 4.0]], requires_grad=True)
    target = torch.tensor([1.0, 1.0], requires_grad=True)
    loss, info = critic_loss(q_pred, target)
    assert loss.item() == pytest.approx((0.0 + 1.0) / 2 + (4.0 + 9.0) / 2)
    assert info["critic/mse_0"] == pytest.approx(0.5) and info["critic/mse_1"] == pytest.approx(6.5)
    loss.backward()
    assert target.grad is None
    assert torch.allclose(q_pred.grad, torch.tensor([[0.0, 1.0], [2.0, 3.0]]))  # 2 (q - y) / B


def test_conservative_penalty_hand_value_and_gradient_signs():
    q_data = torch.tensor([[1.0, 0.0]], requires_grad=True)  # (C=1, B=2)
    q_samples = torch.tensor([[[0.0, 0.0], [math.log(3.0), math.log(3.0)]]], requires_grad=True)  # (1, 2, M=2)
    penalty, info = conservative_penalty(q_data, q_samples)
    # row 0: logsumexp(0, 0) - 1 = log 2 - 1; row 1: logsumexp(log 3, log 3) - 0 = log 6
    expected = ((math.log(2.0) - 1.0) + math.log(6.0)) / 2
    assert penalty.item() == pytest.approx(expected) and info["critic/conservative_gap"] == pytest.approx(expected)
    penalty.backward()
    assert (q_data.grad < 0).all() and (q_samples.grad > 0).all()  # descent raises Q on data, lowers it off data
    assert torch.allclose(q_samples.grad.sum(-1), torch.full((1, 2), 0.5))  # softmax weights / B


# --- actor ---------------------------------------------------------------------------------------


def test_actor_loss_hand_value():
    pred = torch.tensor([[[1.0], [2.0]], [[0.0], [0.0]]], requires_grad=True)  # (B=2, H=2, A=1)
    target = torch.zeros(2, 2, 1)
    q = torch.tensor([[1.0, 3.0], [3.0, 5.0]])  # (C=2, B=2): mean over critics [2, 4]
    loss, info = actor_loss(pred, target, q)
    bc = (1.0 + 4.0 + 0.0) / 2  # sum over the chunk, mean over the batch
    assert info["actor/bc"] == pytest.approx(bc)
    assert loss.item() == pytest.approx(0.5 * bc + 1.0 * -3.0)
    gen = torch.tensor(0.2)
    loss_gen, info_gen = actor_loss(pred, target, q.mean(dim=0), generative_loss=gen, lambda_gen=2.0)
    assert loss_gen.item() == pytest.approx(0.5 * bc - 3.0 + 2.0 * 0.2)
    assert info_gen["actor/gen"] == pytest.approx(0.2)
    loss.backward()
    assert torch.allclose(pred.grad, 0.5 * 2 * pred.detach() / 2)


def test_actor_loss_clones_only_the_selected_rows():
    pred = torch.tensor([[[1.0], [2.0]], [[3.0], [0.0]]], requires_grad=True)  # (B=2, H=2, A=1)
    q = torch.tensor([2.0, 4.0])
    loss, info = actor_loss(pred, torch.zeros(2, 2, 1), q, bc_rows=torch.tensor([False, True]))
    assert info["actor/bc"] == pytest.approx(9.0)  # row 1 only: 3^2 + 0^2
    assert loss.item() == pytest.approx(0.5 * 9.0 - 3.0)  # Q still averages both rows
    loss.backward()
    assert torch.equal(pred.grad[0], torch.zeros(2, 1))  # row 0 feels no BC (and -Q does not reach pred here)
    with pytest.raises(ValueError, match="no row"):
        actor_loss(pred, torch.zeros(2, 2, 1), q, bc_rows=torch.tensor([False, False]))


# --- action heads --------------------------------------------------------------------------------


def test_karras_sigmas_endpoints_and_monotone():
    sigmas = karras_sigmas(40, 0.002, 80.0, 7.0)
    assert sigmas.shape == (40,)
    assert sigmas[0].item() == pytest.approx(0.002, rel=1e-5)
    assert sigmas[-1].item() == pytest.approx(80.0, rel=1e-5)
    assert (sigmas[1:] > sigmas[:-1]).all()
    mid = (0.002 ** (1 / 7) + 0.5 * (80.0 ** (1 / 7) - 0.002 ** (1 / 7))) ** 7
    assert karras_sigmas(3, 0.002, 80.0, 7.0)[1].item() == pytest.approx(mid, rel=1e-5)


def test_ict_noise_index_probs_match_erf_formula():
    sigmas = karras_sigmas(5, 0.002, 80.0, 7.0)
    probs = ict_noise_index_probs(sigmas, -1.1, 2.0)
    assert probs.shape == (4,)
    assert probs.sum().item() == pytest.approx(1.0, abs=1e-6)
    cdf = [math.erf((math.log(s) + 1.1) / (math.sqrt(2) * 2.0)) for s in sigmas.tolist()]
    mass = [cdf[i + 1] - cdf[i] for i in range(4)]
    assert probs.tolist() == pytest.approx([m / sum(mass) for m in mass], abs=1e-6)


def test_pseudo_huber_and_consistency_loss():
    x = torch.zeros(2, 2, 1)
    y = torch.tensor([[[3.0], [0.0]], [[0.0], [0.0]]])  # norms 3 and 0
    assert pseudo_huber(x, y, c=4.0).tolist() == pytest.approx([1.0, 0.0])  # sqrt(9 + 16) - 4

    student = torch.randn(3, 10, 7, requires_grad=True)
    sigma_next, sigma_cur = torch.tensor([1.5, 2.0, 80.0]), torch.tensor([1.0, 1.0, 60.0])
    zero, _ = consistency_training_loss(student, student.detach().clone(), sigma_next, sigma_cur, c=0.01)
    assert zero.item() == pytest.approx(0.0, abs=1e-7)

    student = x.clone().requires_grad_(True)
    target = y.clone().requires_grad_(True)
    loss, info = consistency_training_loss(student, target, torch.tensor([1.5, 3.0]), torch.tensor([1.0, 2.0]), c=4.0)
    assert loss.item() == pytest.approx((1.0 / 0.5 * 1.0 + 1.0 / 1.0 * 0.0) / 2)
    loss.backward()
    assert target.grad is None and student.grad.abs().sum().item() > 0


def test_flow_matching_loss_is_mse():
    v_pred = torch.tensor([[[1.0, 2.0]]])
    loss, info = flow_matching_loss(v_pred, torch.tensor([[[0.0, 0.0]]]))
    assert loss.item() == pytest.approx((1.0 + 4.0) / 2)
    assert info["fm/loss"] == pytest.approx(2.5)
