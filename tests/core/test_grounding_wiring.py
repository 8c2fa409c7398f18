"""Eq. (grounding_loss) with both views supervised: L_dup is the mean over views, and its gradient is live.

L_ground = alpha (L_FD^s + L_FD^w) + beta L_dup, L_dup = mean over v and pairs (i, j) of
[<Ã_i^v, Ã_j^v> - m_dup]_+, Ã the attention restricted to the valid-proposal union and L2-normalised.
Both views here have the same number of anchors, so the mean over (v, pairs) is the mean of the
per-view means. The expected values are written out from the equation, not read from the loss code.
"""

from __future__ import annotations

import dataclasses

import pytest
import torch

from graft_core.config import GroundingConfig
from graft_core.losses import free_dice, grounding_loss

VIEWS = ("side", "wrist")
P = 8


def region(*patches: int) -> torch.Tensor:
    mask = torch.zeros(P)
    mask[list(patches)] = 1.0
    return mask


def two_view_masks() -> tuple[torch.Tensor, torch.Tensor]:
    """masks (B=1, V=2, K=2, P), valid (1, 2, 2): two side regions, one wrist region (its second slot unused)."""
    masks = torch.stack(
        [
            torch.stack([region(0, 1, 2, 3), region(4, 5)]),
            torch.stack([region(2, 3, 4, 5, 6), torch.ones(P)]),  # the second wrist mask is not valid
        ]
    )[None]
    valid = torch.tensor([[[True, True], [True, False]]])
    return masks, valid


def in_union_cosine(a: torch.Tensor, b: torch.Tensor, union: torch.Tensor) -> torch.Tensor:
    """<Ã_a, Ã_b>: the cosine of two attention rows (P,) restricted to the union (P,)."""
    ra, rb = a * union, b * union
    return (ra * rb).sum() / (ra.norm() * rb.norm())


def unions(masks: torch.Tensor, valid: torch.Tensor) -> list[torch.Tensor]:
    return [(masks[0, v] * valid[0, v, :, None]).amax(dim=0) for v in range(len(VIEWS))]


def pair_cosines(attn: dict[str, torch.Tensor], masks, valid) -> torch.Tensor:
    """(V,): each view's in-union cosine of its two anchors."""
    return torch.stack(
        [
            in_union_cosine(attn[view][0, 0], attn[view][0, 1], u)
            for view, u in zip(VIEWS, unions(masks, valid), strict=True)
        ]
    )


def dup_by_hand(attn: dict[str, torch.Tensor], masks, valid, m_dup: float) -> list[torch.Tensor]:
    """Each view's [<Ã_0, Ã_1> - m_dup]_+ (two anchors: one pair)."""
    return [
        (in_union_cosine(attn[view][0, 0], attn[view][0, 1], u) - m_dup).clamp_min(0.0)
        for view, u in zip(VIEWS, unions(masks, valid), strict=True)
    ]


def near_duplicate_logits(spread: float) -> torch.Tensor:
    """Logits (1, V, N=2, P): in each view two anchors, the second the first tilted by `spread`."""
    base = torch.tensor([2.0, 1.5, 1.0, 0.8, 0.6, 0.4, 0.2, 0.0])
    tilt = torch.linspace(-1.0, 1.0, P)
    side = torch.stack([base, base + spread * tilt])
    wrist = torch.stack([base.flip(0), base.flip(0) - spread * tilt])
    return torch.stack([side, wrist])[None]


def attention(logits: torch.Tensor) -> dict[str, torch.Tensor]:
    attn = torch.softmax(logits, dim=-1)  # (1, V, N, P)
    return {view: attn[:, v] for v, view in enumerate(VIEWS)}


def test_the_penalty_is_the_mean_over_views_not_the_sum():
    masks, valid = two_view_masks()
    logits = near_duplicate_logits(spread=0.0)
    logits[0, 1, 1] = logits[0, 1, 0] + 0.8 * torch.linspace(-1.0, 1.0, P)  # wrist: alike, but less so
    attn = attention(logits)
    cfg = GroundingConfig(objective="freedice")
    dup_side, dup_wrist = dup_by_hand(attn, masks, valid, cfg.m_dup)
    assert dup_side.item() == pytest.approx(1.0 - cfg.m_dup, abs=1e-5)  # identical anchors: cosine 1
    assert 0.0 < dup_wrist.item() < dup_side.item() - 0.02, "the two views must differ for the mean to show"
    loss, info = grounding_loss(attn, masks, valid, cfg, VIEWS)
    dup = (dup_side + dup_wrist) / 2
    assert info["ground/dup"] == pytest.approx(dup.item(), abs=1e-6)
    assert info["ground/dup_side"] == pytest.approx(dup_side.item(), abs=1e-6)
    assert info["ground/dup_wrist"] == pytest.approx(dup_wrist.item(), abs=1e-6)
    fd = [
        free_dice(attn[view], masks[:, v], valid[:, v], cfg.tau_d, cfg.lambda_anc).item()
        for v, view in enumerate(VIEWS)
    ]
    assert info["ground/fd"] == pytest.approx(sum(fd), abs=1e-6)  # the matching terms are summed over views
    assert loss.item() == pytest.approx(cfg.alpha * sum(fd) + cfg.beta * dup.item(), abs=1e-6)
    assert info["ground/total"] == pytest.approx(loss.item(), abs=1e-7)


def test_the_penalty_gradient_is_beta_over_the_number_of_views():
    """With alpha = 0, dL/dlogits = beta / |V| * d(sum_v dup_v)/dlogits: live (not detached) and averaged."""
    masks, valid = two_view_masks()
    cfg = GroundingConfig(objective="freedice", alpha=0.0, beta=0.5)
    logits = near_duplicate_logits(spread=0.05).requires_grad_(True)
    loss, _ = grounding_loss(attention(logits), masks, valid, cfg, VIEWS)
    (grad,) = torch.autograd.grad(loss, logits)
    by_hand = torch.stack(dup_by_hand(attention(logits), masks, valid, cfg.m_dup))
    assert (by_hand > 0).all(), "both views' pairs must be inside the margin"
    (expected,) = torch.autograd.grad(cfg.beta * by_hand.sum() / len(VIEWS), logits)
    assert grad.abs().sum() > 0
    torch.testing.assert_close(grad, expected, atol=1e-7, rtol=1e-5)


@pytest.mark.parametrize("alpha", [0.0, 0.4], ids=["penalty-alone", "with-freedice"])
def test_one_step_with_beta_pulls_duplicate_anchors_apart_in_both_views(alpha):
    """Two anchors with (near) identical attention in each view: one SGD step on L_ground with beta > 0 lowers
    their in-union cosine in both views, and by more than the same step with beta = 0. (Exactly identical
    anchors sit at the cosine's maximum, where its gradient vanishes: the second anchor is tilted slightly,
    to a cosine of 0.9993.)"""
    masks, valid = two_view_masks()
    start = near_duplicate_logits(spread=0.1)

    def cosines_after_one_step(beta: float) -> torch.Tensor:
        cfg = dataclasses.replace(GroundingConfig(objective="freedice"), alpha=alpha, beta=beta)
        logits = start.clone().requires_grad_(True)
        opt = torch.optim.SGD([logits], lr=10.0)
        loss, _ = grounding_loss(attention(logits), masks, valid, cfg, VIEWS)
        opt.zero_grad()
        loss.backward()
        opt.step()
        return pair_cosines(attention(logits.detach()), masks, valid)

    before = pair_cosines(attention(start), masks, valid)
    assert (before > 0.999).all()
    with_penalty, without = cosines_after_one_step(0.5), cosines_after_one_step(0.0)
    assert (with_penalty < before - 1e-3).all(), (before, with_penalty)
    assert (with_penalty < without - 1e-3).all(), (without, with_penalty)
    if alpha == 0.0:
        torch.testing.assert_close(without, before, atol=0, rtol=0)  # nothing else moves them
