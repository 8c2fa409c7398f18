"""Every training objective of GRAFT as a pure function of tensors: grounding, critic, actor, heads.

Dimension legend: B batch, N anchors (of one view), P patches (of one view), K proposals,
V views, H horizon, A action dim, C critics.

Equation names refer to the paper's METHOD section. Functions that feed an optimiser return
`(loss, info)` with `info` a dict of python floats for logging; the building blocks (`dice_cost`,
`soft_min`, `free_dice`, ...) return tensors only.

A note on the scale of eq. (dice cost). `attn` rows are probability distributions (||A_i||_1 = 1)
while proposal masks are binary-ish with ||M_k||_1 = the region's area in patches. Taken exactly
as written, C_ik = 1 - 2 <A_i, M_k> / (1 + ||M_k||_1) (up to eps) is affine in the attention mass
that falls inside M_k, and its floor, reached by any anchor whose mass lies entirely inside the
region, is 1 - 2 / (1 + ||M_k||_1): 0 only for a one-patch region, about 0.82 for ten patches.
The gradient still points every anchor into the region. The functions implement the equation as
written and do not rescale the masks.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

from graft_core.config import GroundingConfig

# ---------------------------------------------------------------------------------------------
# Grounding: eq. (dice cost), eq. (FreeDice), eq. (grounding_loss)
# ---------------------------------------------------------------------------------------------


def dice_cost(attn: Tensor, masks: Tensor, eps: float = 1e-6) -> Tensor:
    """Eq. (dice cost): C_ik = 1 - (2<A_i, M_k> + eps) / max(||A_i||_1 + ||M_k||_1, eps).

    attn (B, N, P), masks (B, K, P) -> (B, N, K). Finite for all-zero masks (C = 1 - eps) and for
    all-zero attention and mask together (the eps floor of the denominator gives C = 0).
    """
    inner = torch.einsum("bnp,bkp->bnk", attn, masks)  # (B, N, K)
    attn_l1 = attn.abs().sum(dim=-1)  # (B, N)
    mask_l1 = masks.abs().sum(dim=-1)  # (B, K)
    denom = (attn_l1[:, :, None] + mask_l1[:, None, :]).clamp_min(eps)  # (B, N, K)
    return 1.0 - (2.0 * inner + eps) / denom


def soft_min(costs: Tensor, tau: float, mask: Tensor | None = None, dim: int = -1) -> Tensor:
    """smin_tau{c_j} = sum_j softmax(-c / tau)_j c_j over `dim`, restricted to `mask` (bool).

    Masked-out entries get zero weight; a slice with no entry left gives exactly 0 with a zero
    (not NaN) gradient. As tau -> 0 this tends to the minimum, as tau -> inf to the mean.
    """
    logits = -costs / tau
    if mask is None:
        return (torch.softmax(logits, dim=dim) * costs).sum(dim=dim)
    mask = mask.expand_as(costs)
    any_valid = mask.any(dim=dim, keepdim=True)
    # An all-masked slice would softmax over -inf only (NaN); give it finite logits, then zero it.
    keep = mask | ~any_valid
    logits = logits.masked_fill(~keep, float("-inf"))
    weights = torch.softmax(logits, dim=dim) * mask
    return (weights * costs.masked_fill(~mask, 0.0)).sum(dim=dim)


def _clean_masks(masks: Tensor, valid: Tensor) -> Tensor:
    """Zero the invalid proposals so their content cannot reach a value or a gradient."""
    return masks.masked_fill(~valid[..., None], 0.0)  # (B, K, P)


def free_dice(
    attn: Tensor,
    masks: Tensor,
    valid: Tensor,
    tau: float,
    lambda_anc: float,
    eps: float = 1e-6,
) -> Tensor:
    """Eq. (FreeDice) per sample: attn (B, N, P), masks (B, K, P), valid (B, K) bool -> (B,).

    L = (1/|V|) sum_{k in V} smin_tau{C_ik}_{i=1..N} + (lambda_anc / N) sum_i smin_tau{C_ik}_{k in V}.
    The first term asks every valid proposal to be covered by some anchor, the second every anchor
    to sit on some valid proposal; no anchor-proposal assignment persists. Invalid proposals enter
    neither soft-min nor |V|; a sample with no valid proposal gives exactly 0.
    """
    masks = _clean_masks(masks, valid)
    costs = dice_cost(attn, masks, eps)  # (B, N, K)
    num_anchors = attn.shape[1]
    per_proposal = soft_min(costs, tau, dim=1)  # (B, K): best anchor for each proposal
    num_valid = valid.sum(dim=-1)  # (B,)
    coverage = (per_proposal * valid).sum(dim=-1) / num_valid.clamp_min(1)  # (B,)
    per_anchor = soft_min(costs, tau, mask=valid[:, None, :], dim=2)  # (B, N): best valid proposal
    attachment = per_anchor.sum(dim=-1) * (lambda_anc / num_anchors)  # (B,)
    total = coverage + attachment
    return torch.where(num_valid > 0, total, torch.zeros_like(total))


def union_dice(attn: Tensor, masks: Tensor, valid: Tensor, eps: float = 1e-6) -> Tensor:
    """GRAFT-Union supervision per sample: attn (B, N, P), masks (B, K, P), valid (B, K) -> (B,).

    The valid proposals are merged into one target U = max_k M_k (elementwise, valid k only) and
    eq. (dice cost) between every anchor and U is averaged over anchors. 0 with no valid proposal.
    """
    union = _clean_masks(masks, valid).amax(dim=1)  # (B, P)
    costs = dice_cost(attn, union[:, None, :], eps)[..., 0]  # (B, N)
    total = costs.mean(dim=-1)  # (B,)
    return torch.where(valid.any(dim=-1), total, torch.zeros_like(total))


def redundancy_penalty(
    attn: Tensor,
    masks: Tensor,
    valid: Tensor,
    m_dup: float,
    eps: float = 1e-6,
) -> Tensor:
    """Eq. (grounding_loss) redundancy term per sample: mean over pairs i<j of [<Ã_i, Ã_j> - m_dup]_+.

    attn (B, N, P), masks (B, K, P), valid (B, K) -> (B,).

    Reading of "attention normalized over the valid-proposal union": with U = max_k M_k over the
    valid proposals, Ã_i = (A_i * U) / ||A_i * U||_2, so <Ã_i, Ã_j> is the cosine similarity, in
    [0, 1], of two anchors' attention restricted to the union. This is the reading under which
    m_dup = 0.90 means something fixed: two anchors are duplicates when their in-union attention
    patterns are at least 0.9-cosine alike, whatever the region's size and however peaked the
    attention. Under the L1 reading (Ã_i a distribution over U) the inner product is at most
    max_p Ã_i,p and equals 1/|U| for two identical uniform anchors, so a 0.9 margin would fire only
    for near one-hot identical anchors and its meaning would change with the region's area.

    The L2 norm is floored at eps (no NaN gradient when an anchor has no mass on U); samples with
    no valid proposal, or with fewer than two anchors, give 0.
    """
    union = _clean_masks(masks, valid).amax(dim=1)  # (B, P)
    restricted = attn * union[:, None, :]  # (B, N, P)
    norm = restricted.pow(2).sum(dim=-1, keepdim=True).clamp_min(eps * eps).sqrt()  # (B, N, 1)
    unit = restricted / norm  # (B, N, P)
    cosine = unit @ unit.transpose(1, 2)  # (B, N, N)
    num_anchors = attn.shape[1]
    i, j = torch.triu_indices(num_anchors, num_anchors, offset=1, device=attn.device)
    pairs = cosine[:, i, j]  # (B, N (N - 1) / 2)
    if pairs.shape[1] == 0:
        return attn.sum(dim=(1, 2)) * 0.0
    total = (pairs - m_dup).clamp_min(0.0).mean(dim=-1)  # (B,)
    return torch.where(valid.any(dim=-1), total, torch.zeros_like(total))


def _masked_mean(per_sample: Tensor, keep: Tensor) -> Tensor:
    """Mean of `per_sample` (B,) over the rows where `keep` (B,) is True; 0 (still in the graph) if none."""
    return (per_sample * keep).sum() / keep.sum().clamp_min(1)


def grounding_loss(
    attn_by_view: dict[str, Tensor],
    masks: Tensor,
    valid: Tensor,
    cfg: GroundingConfig,
    views: tuple[str, ...],
) -> tuple[Tensor, dict[str, float]]:
    """Eq. (grounding_loss): alpha * sum_v L_match^v + beta * L_dup.

    attn_by_view: view -> (B, N, P) raw anchor attention; masks (B, V, K, P); valid (B, V, K);
    the V axis follows `views`. L_match^v is FreeDice (cfg.objective "freedice", tau = cfg.tau_d,
    lambda_anc = cfg.lambda_anc) or the union Dice (cfg.objective "union", GRAFT-Union, which keeps
    the same redundancy term). Each view's terms are averaged over the samples with a valid
    proposal in that view; a view without any contributes zero. L_dup is the mean of the per-view
    redundancy terms over the views that have a valid proposal somewhere in the batch. With no
    valid proposal at all the loss is a zero that is still connected to the attention graph.

    Info keys: "ground/fd_{view}" (the matching term of that view, FreeDice or union Dice),
    "ground/dup_{view}", "ground/valid_{view}" (fraction of samples supervised), "ground/fd",
    "ground/dup", "ground/total".
    """
    if cfg.objective not in ("freedice", "union"):
        raise ValueError(f"grounding_loss needs objective 'freedice' or 'union', not {cfg.objective!r}")
    info: dict[str, float] = {}
    match_total = masks.new_zeros(())
    dup_terms: list[Tensor] = []
    for v, view in enumerate(views):
        attn = attn_by_view[view]  # (B, N, P)
        view_masks = masks[:, v]  # (B, K, P)
        view_valid = valid[:, v]  # (B, K)
        supervised = view_valid.any(dim=-1)  # (B,)
        if cfg.objective == "freedice":
            match = free_dice(attn, view_masks, view_valid, cfg.tau_d, cfg.lambda_anc)  # (B,)
        else:
            match = union_dice(attn, view_masks, view_valid)  # (B,)
        dup = redundancy_penalty(attn, view_masks, view_valid, cfg.m_dup)  # (B,)
        match_v = _masked_mean(match, supervised)
        dup_v = _masked_mean(dup, supervised)
        match_total = match_total + match_v
        if bool(supervised.any()):
            dup_terms.append(dup_v)
        info[f"ground/fd_{view}"] = float(match_v.detach())
        info[f"ground/dup_{view}"] = float(dup_v.detach())
        info[f"ground/valid_{view}"] = float(supervised.float().mean())
    dup_total = torch.stack(dup_terms).mean() if dup_terms else match_total.new_zeros(())
    total = cfg.alpha * match_total + cfg.beta * dup_total
    info["ground/fd"] = float(match_total.detach())
    info["ground/dup"] = float(dup_total.detach())
    info["ground/total"] = float(total.detach())
    return total, info


# ---------------------------------------------------------------------------------------------
# Critic: eq. (critic_target), eq. (critic_objective)
# ---------------------------------------------------------------------------------------------


def critic_target(rewards: Tensor, bootstrap: Tensor, next_q: Tensor, gamma: float) -> Tensor:
    """Eq. (critic_target): y = r + gamma * m * min_i Q_target_i(s', a').

    rewards (B,), bootstrap m (B,) in {0, 1}, next_q (C, B) target critics at (s', a') -> (B,),
    detached. Where m = 0 the target is r exactly, whatever next_q holds (even inf or NaN).
    """
    min_next_q = next_q.detach().min(dim=0).values  # (B,)
    discounted = torch.where(bootstrap > 0, gamma * bootstrap * min_next_q, torch.zeros_like(min_next_q))
    return (rewards + discounted).detach()


def mc_floor_target(target: Tensor, mc_returns: Tensor) -> tuple[Tensor, dict[str, float]]:
    """max(y, G) per row (not the paper; Cal-QL's Monte-Carlo lower bound applied to the target): target y (B,)
    and the windows' discounted Monte-Carlo return-to-go G (B,) -> (B,), detached. With sparse non-negative
    rewards G is what the behaviour that made the window actually earned, so a target below it is known
    to be too low; young critics reach the return's scale from the data instead of by bootstrapping."""
    floored = torch.maximum(target.detach(), mc_returns.detach().to(target.dtype))
    return floored, {"critic/mc_floor_share": float((mc_returns > target).float().mean())}


def critic_loss(q_pred: Tensor, target: Tensor) -> tuple[Tensor, dict[str, float]]:
    """Eq. (critic_objective) for every critic: sum_c mean_B (Q_c(s, a) - y)^2.

    q_pred (C, B), target (B,) (detached here). Summing keeps each critic's gradient equal to the
    gradient of its own MSE.
    """
    target = target.detach()
    per_critic = (q_pred - target[None, :]).pow(2).mean(dim=1)  # (C,)
    loss = per_critic.sum()
    info = {f"critic/mse_{c}": float(x) for c, x in enumerate(per_critic.detach())}
    info["critic/loss"] = float(loss.detach())
    info["critic/q_mean"] = float(q_pred.detach().mean())
    info["critic/target_mean"] = float(target.mean())
    return loss, info


def conservative_penalty(q_data: Tensor, q_samples: Tensor) -> tuple[Tensor, dict[str, float]]:
    """A CQL-style regulariser (not in the paper): sum_c mean_B [logsumexp_M Q_c(s, a_m) - Q_c(s, a)].

    q_data (C, B): the critics at the replay's own chunks; q_samples (C, B, M): at M other chunks of
    the same states (the policy's samples, uniform random ones). Minimising it lowers Q off the data
    relative to on it, so the critics' slope at the policy's chunk points back towards the data
    instead of extrapolating (Kumar et al. 2020, CQL(H)).
    """
    gap = torch.logsumexp(q_samples, dim=-1) - q_data  # (C, B)
    penalty = gap.mean(dim=1).sum()
    return penalty, {"critic/conservative_gap": float(gap.detach().mean())}


# ---------------------------------------------------------------------------------------------
# Actor: eq. (actor_objective)
# ---------------------------------------------------------------------------------------------


def actor_loss(
    pred_actions: Tensor,
    target_actions: Tensor,
    q_values: Tensor,
    lambda_bc: float = 0.5,
    lambda_q: float = 1.0,
    generative_loss: Tensor | None = None,
    lambda_gen: float = 1.0,
    bc_rows: Tensor | None = None,
    q_surrogate: Tensor | None = None,
) -> tuple[Tensor, dict[str, float]]:
    """Eq. (actor_objective): lambda_bc * L_BC + lambda_q * L_Q (+ lambda_gen * the head's objective).

    pred_actions pi(s) and target_actions a: (B, H, A); L_BC = mean_B sum_{H, A} (a - pi(s))^2, the
    squared L2 norm of the whole chunk. q_values: (B,) or (C, B), the critics at (s, pi(s));
    L_Q = -mean Q. With several critics the mean over critics is used: the paper's actor objective
    has a single Q_phi (the min appears only in the target), pessimism is already in the target,
    and the mean sends gradient through every critic (the SERL / HIL-SERL learner ConRFT builds on
    does the same; cleanrl's SAC takes the min). generative_loss, a scalar, is the head's own
    objective (consistency or flow matching), added with weight lambda_gen. bc_rows (B,) bool, if given,
    keeps L_BC to those rows (the mean over them); L_Q still covers every row. q_surrogate, a scalar, if
    given replaces lambda_q * L_Q in the loss (a capped Q term, `pull_surrogate`; q_values are then only
    logged).
    """
    per_row = (pred_actions - target_actions.detach()).pow(2).flatten(1).sum(dim=1)  # (B,)
    if bc_rows is not None:
        if not bool(bc_rows.any()):
            raise ValueError("bc_rows selects no row to clone")
        per_row = per_row[bc_rows]
    bc = per_row.mean()
    q = q_values.mean(dim=0) if q_values.dim() == 2 else q_values  # (B,)
    q_term = -q.mean()
    loss = lambda_bc * bc + (lambda_q * q_term if q_surrogate is None else q_surrogate)
    info = {"actor/bc": float(bc.detach()), "actor/q": float(q.detach().mean())}
    if generative_loss is not None:
        loss = loss + lambda_gen * generative_loss
        info["actor/gen"] = float(generative_loss.detach())
    info["actor/loss"] = float(loss.detach())
    return loss, info


def bc_pull(pred_actions: Tensor, target_actions: Tensor, lambda_bc: float) -> Tensor:
    """Per state, the gradient of lambda_bc ||a - pi(s)||^2 on the chunk: 2 lambda_bc (pi(s) - a), (B, H, A),
    detached. Its norm is how hard imitation holds the chunk at the data."""
    return (2.0 * lambda_bc * (pred_actions - target_actions)).detach()


def capped_q_pull(q_grad: Tensor, bc_pulls: Tensor, lambda_q: float, cap: float) -> tuple[Tensor, dict[str, float]]:
    """The Q term's per-state pull on the chunk, capped relative to imitation's (not the paper).

    q_grad (B, H, A): dQ/da at pi(s) per state (of the critics' mean); bc_pulls (N, H, A): `bc_pull` of
    the rows L_BC clones. Each row's pull lambda_q dQ/da is scaled down (never up) to norm at most
    cap * mean_N ||bc_pull||, so however large the critics' action gradient, no chunk is pulled harder
    than `cap` times what holds the batch at its data. Returns the capped pull (B, H, A), detached, and
    info: the mean uncapped pull, the reference, the mean scale applied.
    """
    if cap <= 0:
        raise ValueError(f"capped_q_pull needs cap > 0, got {cap}")
    pull = (lambda_q * q_grad).detach()
    norms = pull.flatten(1).norm(dim=1)  # (B,)
    reference = bc_pulls.flatten(1).norm(dim=1).mean()  # ()
    scale = (cap * reference / norms.clamp_min(1e-12)).clamp(max=1.0)  # (B,)
    info = {
        "actor/q_pull": float(norms.mean()),
        "actor/bc_pull": float(reference),
        "actor/q_scale": float(scale.mean()),
    }
    return pull * scale[:, None, None], info


def pull_surrogate(actions: Tensor, pull: Tensor) -> Tensor:
    """A scalar whose gradient on each chunk row b of `actions` (B, H, A) is -pull_b / B: the Q term
    -mean_b Q(s_b, pi(s_b)) with its action gradient replaced by `pull` (e.g. `capped_q_pull`)."""
    return -(pull.detach() * actions).flatten(1).sum(dim=1).mean()


# ---------------------------------------------------------------------------------------------
# Action heads: consistency training (improved CT) and flow matching
# ---------------------------------------------------------------------------------------------


def karras_sigmas(n: int, sigma_min: float, sigma_max: float, rho: float) -> Tensor:
    """The Karras/EDM noise schedule, ascending: (n,) with sigma_0 = sigma_min, sigma_{n-1} = sigma_max.

    sigma_i = (sigma_min^(1/rho) + i / (n - 1) * (sigma_max^(1/rho) - sigma_min^(1/rho)))^rho.
    Improved consistency training (Song & Dhariwal 2023) trains on adjacent pairs of this grid; the
    caller fixes n (ExpertConfig.cm_steps) rather than following iCT's doubling curriculum.
    """
    if n < 2:
        raise ValueError(f"karras_sigmas needs n >= 2, got {n}")
    ramp = torch.linspace(0.0, 1.0, n, dtype=torch.float64)  # (n,)
    lo, hi = sigma_min ** (1.0 / rho), sigma_max ** (1.0 / rho)
    return ((lo + ramp * (hi - lo)) ** rho).float()


def ict_noise_index_probs(sigmas: Tensor, p_mean: float, p_std: float) -> Tensor:
    """iCT's lognormal proposal over adjacent pairs: (n,) ascending sigmas -> (n - 1,) probabilities.

    p(i) ∝ erf((log sigma_{i+1} - P_mean) / (sqrt(2) P_std)) - erf((log sigma_i - P_mean) / (sqrt(2) P_std)),
    the mass a lognormal(P_mean, P_std) puts between sigma_i and sigma_{i+1}; pair i trains the
    student at sigma_{i+1} against the target at sigma_i.
    """
    log_sigma = sigmas.double().log()  # (n,)
    cdf = torch.erf((log_sigma - p_mean) / (math.sqrt(2.0) * p_std))  # (n,)
    mass = cdf[1:] - cdf[:-1]  # (n - 1,)
    return (mass / mass.sum()).to(sigmas.dtype)


def pseudo_huber(x: Tensor, y: Tensor, c: float) -> Tensor:
    """iCT's pseudo-Huber distance per sample: sqrt(||x - y||_2^2 + c^2) - c over all non-batch dims.

    x, y (B, ...) -> (B,). The caller takes c = 0.00054 * sqrt(d), d the per-sample dimension
    (here H * A), as iCT does.
    """
    sq = (x - y).pow(2).flatten(1).sum(dim=1)  # (B,)
    return (sq + c * c).sqrt() - c


def consistency_training_loss(
    student: Tensor,
    target: Tensor,
    sigma_next: Tensor,
    sigma_cur: Tensor,
    c: float,
) -> tuple[Tensor, dict[str, float]]:
    """Improved consistency training: mean_B lambda * d(f(x + sigma_{i+1} z), sg f(x + sigma_i z)).

    student f_theta at sigma_next = sigma_{i+1} and target f_theta^- at sigma_cur = sigma_i, both
    (B, H, A), built from the same data chunk x and noise z; target is detached here. d is
    `pseudo_huber` with constant c and lambda = 1 / (sigma_{i+1} - sigma_i) (sigma_next, sigma_cur: (B,)).
    Zero when student == target.
    """
    distance = pseudo_huber(student, target.detach(), c)  # (B,)
    weight = 1.0 / (sigma_next - sigma_cur).clamp_min(1e-12)  # (B,)
    loss = (weight * distance).mean()
    info = {
        "cm/loss": float(loss.detach()),
        "cm/distance": float(distance.detach().mean()),
        "cm/weight": float(weight.detach().mean()),
    }
    return loss, info


def flow_matching_loss(v_pred: Tensor, v_target: Tensor) -> tuple[Tensor, dict[str, float]]:
    """Conditional flow matching: mean squared error between predicted and target velocities.

    v_pred, v_target (B, H, A); the caller builds the target (in pi0's convention,
    x_t = t * noise + (1 - t) * actions and v_target = noise - actions). Mean over every element;
    the target is detached.
    """
    loss = (v_pred - v_target.detach()).pow(2).mean()
    return loss, {"fm/loss": float(loss.detach())}
