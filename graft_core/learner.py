"""The learner of Algorithm 1: twin-critic and actor updates on balanced replay, grounding, publication.

Per iteration: one balanced batch (half online, half demo); prefix outputs for s and s' from the
prefix source (the cache reuses them across iterations); two critic updates; a Polyak target update;
one actor update (eq. actor_objective: 0.5 BC + 1 (-Q), the Q term after `q_warmup` iterations; the head's
generative objective only if `lambda_gen` > 0); every G iterations an actor-only
grounding update on proposal-valid demo windows; every P iterations a published weight snapshot.

The settings that are not the paper's (graft_core/recipes.py names them as the `stable` recipe; each
defaults to the paper's behaviour): the first `critic_warmup` iterations are the critic part alone (no
actor or grounding update); the target may be floored at the window's Monte-Carlo return
(`target_mc_floor`) and take its minimum over a random subset of a larger ensemble
(`critic.target_subset`); the actor's Q term may be capped relative to the BC pull (`q_cap`), its learning
rate ramped up (`actor_lr_warmup`), and the Q term held off until the critics rank held-out windows by
their return (`q_gate_period`; metrics `critic/rank_corr`, `critic/rank_auc`, `actor/q_gate_open`).
Dimension legend: B batch, C critics, H horizon, A action dim, d prefix width.
"""

from __future__ import annotations

import copy
import threading
import time
from dataclasses import dataclass, field

import numpy as np
import torch
from torch import Tensor

from graft_core import losses
from graft_core.config import LearnerConfig, RunConfig
from graft_core.model.critics import critic_obs, make_critics, make_target, polyak_update
from graft_core.model.policy import GraftPolicy
from graft_core.prefix_cache import PrefixKVCache
from graft_core.prefix_source import CachedPrefix, FreshPrefix, PrefixSource
from graft_core.publisher import WeightPublisher
from graft_core.replay.buffer import ReplayBuffers
from graft_core.replay.sampler import make_batch, sample_balanced, sample_proposal_demo
from graft_core.replay.windows import frame_key
from graft_core.types import EpisodeRecord, PrefixOutput, WindowBatch

CRITIC_INIT_SEED_OFFSET = 1  # the critics' initial weights and the head noise draw different streams
CRITIC_JITTER_SEED_OFFSET = 2
TARGET_SUBSET_SEED_OFFSET = 3


@dataclass
class LearnerStats:
    iteration: int
    seconds: float
    metrics: dict[str, float] = field(default_factory=dict)


def split_prefix(prefix: PrefixOutput, first: int) -> tuple[PrefixOutput, PrefixOutput]:
    """Rows [:first] and [first:] of a prefix output."""
    tensors = prefix.to_tensors()
    head = PrefixOutput.from_tensors({n: t[:first] for n, t in tensors.items()})
    tail = PrefixOutput.from_tensors({n: t[first:] for n, t in tensors.items()})
    return head, tail


ROTATION = slice(3, 6)  # a chunk's action components: x, y, z, three rotations, the gripper


def without_rotation_grad(actions: Tensor) -> Tensor:
    """actions (B, H, 7) with the same values, but no gradient flowing back through the rotations."""
    return torch.cat(
        [actions[..., : ROTATION.start], actions[..., ROTATION].detach(), actions[..., ROTATION.stop :]], -1
    )


class _CentreBatchGradient(torch.autograd.Function):
    """Identity forward; backward removes the gradient's mean over the batch (dim 0)."""

    @staticmethod
    def forward(ctx, actions: Tensor) -> Tensor:
        return actions.view_as(actions)

    @staticmethod
    def backward(ctx, grad: Tensor) -> Tensor:
        return grad - grad.mean(dim=0, keepdim=True)


def with_centred_grad(actions: Tensor) -> Tensor:
    """actions (B, H, A) with the same values; the gradient flowing back is centred over the batch, so
    sum_b dL/da_b = 0: only the state-to-state differences of the critics' action gradient remain."""
    return _CentreBatchGradient.apply(actions)


def pearson(x: Tensor, y: Tensor) -> float:
    """Pearson correlation of two (N,) tensors; NaN where either is constant."""
    x, y = x.double() - x.double().mean(), y.double() - y.double().mean()
    denom = float(x.norm() * y.norm())
    return float((x * y).sum()) / denom if denom > 0 else float("nan")


def auc(scores: Tensor, positive: Tensor) -> float:
    """Area under the ROC curve of `scores` (N,) for the boolean labels `positive` (N,): the probability that
    a positive scores above a negative (ties count half); NaN unless both classes are present."""
    pos, neg = scores[positive].double(), scores[~positive].double()
    if len(pos) == 0 or len(neg) == 0:
        return float("nan")
    above = (pos[:, None] > neg[None, :]).double().mean()
    ties = (pos[:, None] == neg[None, :]).double().mean()
    return float(above + 0.5 * ties)


def make_prefix_source(
    policy: GraftPolicy, buffers: ReplayBuffers, cfg: RunConfig, device: str = "cpu"
) -> PrefixSource:
    if not cfg.cache.enabled:
        return FreshPrefix(policy, buffers.frames, device)
    # Misses are computed at the precision the cache keeps them in.
    fresh = FreshPrefix(policy, buffers.frames, device, bf16=cfg.cache.storage_dtype == "bfloat16")
    return CachedPrefix(fresh, PrefixKVCache.from_config(cfg.cache))


def saved_gate_open(state: dict, lcfg: LearnerConfig) -> bool:
    """Whether the Q gate was open in a learner checkpoint (`Learner.state_dict`); checkpoints from before the
    gate were made without one, which is open exactly when no gate is configured."""
    return bool(state.get("q_gate_open", lcfg.q_gate_period <= 0))


def critics_ready_at(gate_open: bool, iteration: int, lcfg: LearnerConfig) -> bool:
    """Whether critics may rank chunks (value-guided selection): the Q gate open and the critic warm-up over."""
    return gate_open and iteration >= lcfg.critic_warmup


class Learner:
    def __init__(
        self,
        policy: GraftPolicy,
        buffers: ReplayBuffers,
        cfg: RunConfig,
        prefix_source: PrefixSource | None = None,
        publisher: WeightPublisher | None = None,
        device: str = "cpu",
    ) -> None:
        self.policy, self.buffers, self.cfg, self.device = policy, buffers, cfg, device
        self.prefix_source = prefix_source or make_prefix_source(policy, buffers, cfg, device)
        self.publisher = publisher or WeightPublisher()
        with torch.random.fork_rng(devices=[]):  # the critics' initial weights follow the run's seed
            torch.default_generator.manual_seed(cfg.seed + CRITIC_INIT_SEED_OFFSET)
            prefix_cfg = policy.cfg.prefix
            self.critic = make_critics(cfg, policy.prefix.width, policy.prefix.views, prefix_cfg.patches_per_view)
            self.critic = self.critic.to(device)
        self.critic_target = make_target(self.critic)
        lcfg = cfg.learner
        # Fused Adam: the same update as the per-tensor loop in one kernel (4x faster on the critics' many tensors).
        self.actor_opt = torch.optim.Adam(policy.trainable_parameters(), lr=lcfg.actor_lr, fused=True)
        self.critic_opt = torch.optim.Adam(self.critic.parameters(), lr=lcfg.critic_lr, fused=True)
        self.noise = torch.Generator(device=device).manual_seed(cfg.seed)  # head noise
        # The critics' input jitter has its own stream, so turning it on leaves the head's noise as it was.
        self.critic_jitter = torch.Generator(device=device).manual_seed(cfg.seed + CRITIC_JITTER_SEED_OFFSET)
        self.sampling = np.random.default_rng(cfg.seed)  # replay draws
        # The target's random critic subset has its own stream, so the paper's draws are as they were.
        self.target_pick = torch.Generator().manual_seed(cfg.seed + TARGET_SUBSET_SEED_OFFSET)
        self.iteration = 0
        self.q_gate_open = lcfg.q_gate_period <= 0  # no gate: the Q term follows `q_warmup` alone
        self.rank_metrics: dict[str, float] = {}  # the latest ranking figures, logged with every iteration
        # Published version = iteration + offset. A resumed run raises the offset so that no version a
        # logged episode already used names other weights (see `version_above`).
        self.version_offset = 0
        self._lock = threading.Lock()  # a checkpoint never sees a half-finished iteration
        self.grounding_on = policy.anchors is not None and cfg.grounding.objective != "none"

    def ready(self) -> bool:
        return self.buffers.ready(self.cfg.replay.min_online_windows)

    def _states(self, keys: list) -> Tensor:
        return torch.as_tensor(self.buffers.frames.states(keys), device=self.device)

    def _prefix_pair(self, batch: WindowBatch) -> tuple[PrefixOutput, PrefixOutput]:
        """Prefix outputs of s and s' from one lookup, so misses are computed in one batch."""
        both = self.prefix_source.get(list(batch.obs_keys) + list(batch.next_obs_keys))
        return split_prefix(both, len(batch))

    def step(self) -> LearnerStats:
        """One iteration of Algorithm 1. Call only when `ready()`."""
        with self._lock:
            return self._step()

    def _step(self) -> LearnerStats:
        start = time.perf_counter()
        cfg = self.cfg
        lcfg = cfg.learner
        self.policy.train()
        batch, prefix_s, state_s, metrics = self._critic_phase()
        if lcfg.q_gate_period > 0:
            if self.iteration % lcfg.q_gate_period == 0:
                self.update_gate()
            metrics.update(self.rank_metrics)
            metrics["actor/q_gate_open"] = float(self.q_gate_open)
        warming = self.iteration < lcfg.critic_warmup  # the critic warm-up: the actor is left as it is
        if lcfg.critic_warmup > 0:
            metrics["learner/critic_warmup"] = float(warming)
        if not warming:
            for _ in range(lcfg.actor_updates):
                metrics.update(self.actor_update(batch, prefix_s, state_s))
        self.iteration += 1
        if not warming and self.grounding_on and self.iteration % cfg.grounding.period == 0:
            metrics.update(self.grounding_update())
        if self.iteration % cfg.learner.publish_period == 0:
            self.publish()
        metrics.update(self.prefix_source.stats())
        return LearnerStats(self.iteration, time.perf_counter() - start, metrics)

    def critic_step(self) -> dict[str, float]:
        """The critics' part of one iteration alone (a balanced batch, the critic updates, the Polyak
        update), the actor untouched: for probing what critics learn from a fixed replay."""
        with self._lock:
            return self._critic_phase()[3]

    def _critic_phase(self) -> tuple[WindowBatch, PrefixOutput, Tensor, dict[str, float]]:
        """Sample a balanced batch and run Algorithm 1's critic updates and Polyak update on it; returns the
        batch, the prefix output and state of s (the actor update reuses them) and the critics' metrics."""
        cfg = self.cfg
        batch = sample_balanced(self.buffers, cfg.replay.batch_size, self.sampling)
        prefix_s, prefix_next = self._prefix_pair(batch)
        state_s, state_next = self._states(batch.obs_keys), self._states(batch.next_obs_keys)
        # Neither the policy nor the target critics change between this batch's critic updates, so the
        # target critics' values at (s', a') are computed once and every update forms its y from them.
        next_q = self.next_values(prefix_next, state_next)  # (C, B)
        metrics: dict[str, float] = {}
        for _ in range(cfg.learner.critic_updates):
            metrics.update(self.critic_update(batch, prefix_s, state_s, next_q))
        polyak_update(self.critic_target, self.critic, cfg.model.critic.polyak_tau)
        return batch, prefix_s, state_s, metrics

    def _critic_actions(self, actions: Tensor) -> Tensor:
        """actions (B, H, A) as the critics read them: with `critic_action_noise` every chunk, the data's and
        the policy's, gets the same Gaussian jitter, so a critic cannot tell who acted from fine detail alone."""
        std = self.cfg.learner.critic_action_noise
        if std <= 0:
            return actions
        noise = torch.randn(actions.shape, generator=self.critic_jitter, device=actions.device, dtype=actions.dtype)
        return actions + std * noise

    def critic_obs(self, prefix: PrefixOutput) -> Tensor:
        """What the critics read of a prefix output: the pooled context (B, d), or with `critic_input`
        "view_tokens" every view's patch tokens stacked (B, V, P, d)."""
        return critic_obs(prefix, self.cfg.learner.critic_input, self.policy.prefix.views)

    def q_value(self, prefix: PrefixOutput, state: Tensor, actions: Tensor) -> Tensor:
        """The critics' mean value (B,) of chunks `actions` (B, H, A) at prefix outputs and raw states (B, 8)."""
        return self.critic(self.critic_obs(prefix), self._critic_state(state), actions).mean(0)

    def _critic_state(self, state: Tensor) -> Tensor:
        """The critics read the state standardised as the policy's expert does (its fitted statistics)."""
        return self.policy.head.expert.state_norm(state)

    @torch.no_grad()
    def next_values(self, prefix_next: PrefixOutput, state_next: Tensor) -> Tensor:
        """Every target critic's value (C, B) at (s', a'), a' ~ pi(s') one draw per window: eq. (critic_target)
        before its minimum."""
        next_actions = self.policy.act(prefix_next, state_next, generator=self.noise).actions  # (B, H, A)
        next_actions = self._critic_actions(next_actions)
        return self.critic_target(self.critic_obs(prefix_next), self._critic_state(state_next), next_actions)

    def critic_update(
        self, batch: WindowBatch, prefix_s: PrefixOutput, state_s: Tensor, next_q: Tensor
    ) -> dict[str, float]:
        """Eq. (critic_target), eq. (critic_objective): y = R + gamma m min_i Q_target_i(s', a'), the target
        critics' values `next_q` (C, B) from `next_values`, their minimum over all or a drawn subset."""
        with torch.no_grad():
            next_q = self._target_subset(next_q)
            target = losses.critic_target(batch.returns, batch.bootstrap, next_q, self.cfg.replay.gamma)  # (B,)
            floor_info = {}
            if self.cfg.learner.target_mc_floor:
                if batch.mc_returns is None:
                    raise ValueError("learner.target_mc_floor needs batches that carry mc_returns")
                target, floor_info = losses.mc_floor_target(target, batch.mc_returns.to(target.device))
        critic_state = self._critic_state(state_s)
        q = self.critic(self.critic_obs(prefix_s), critic_state, self._critic_actions(batch.actions))  # (C, B)
        loss, info = losses.critic_loss(q, target)
        info.update(floor_info)
        if self.cfg.learner.conservative_alpha > 0:
            q_samples = self._q_off_data(prefix_s, state_s, critic_state)  # (C, B, M)
            penalty, penalty_info = losses.conservative_penalty(q, q_samples)
            loss = loss + self.cfg.learner.conservative_alpha * penalty
            info.update(penalty_info)
        self.critic_opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(self.critic.parameters(), self.cfg.learner.grad_clip)
        self.critic_opt.step()
        return info

    def _target_subset(self, next_q: Tensor) -> Tensor:
        """next_q (C, B) -> the rows whose minimum makes the target: all of them (eq. critic_target), or with
        `critic.target_subset` k < C, k critics drawn without replacement for this update (RLPD)."""
        k = self.cfg.model.critic.target_subset
        if k <= 0 or k >= next_q.shape[0]:
            return next_q
        pick = torch.randperm(next_q.shape[0], generator=self.target_pick)[:k].to(next_q.device)
        return next_q.index_select(0, pick)

    def rank_figures(self) -> tuple[float, float, int]:
        """How the critics rank the held-out windows: (Pearson correlation of Q with the Monte-Carlo return,
        AUC of Q for the windows whose return is positive, number of windows used). At most
        `q_gate_windows`, evenly spaced over the held-out slice; NaN figures below `q_gate_min_windows`
        windows or (AUC) without both classes. Q is the critics' mean at the window's own chunk. With
        `q_gate_policy_windows` only the windows with no person's step in them count."""
        lcfg = self.cfg.learner
        windows = self.buffers.heldout.windows()
        if lcfg.q_gate_policy_windows:
            windows = [w for w in windows if not w.has_intervention]
        if len(windows) < max(lcfg.q_gate_min_windows, 2):
            return float("nan"), float("nan"), len(windows)
        idx = np.unique(np.linspace(0, len(windows) - 1, min(lcfg.q_gate_windows, len(windows))).round().astype(int))
        chosen = [windows[i] for i in idx]
        batch = make_batch(self.buffers, chosen, [False] * len(chosen))
        with torch.no_grad():
            prefix = self.prefix_source.get(batch.obs_keys)
            q = self.q_value(prefix, self._states(batch.obs_keys), batch.actions.to(self.device)).float().cpu()
        mc = batch.mc_returns
        return pearson(q, mc), auc(q, mc > 0), len(chosen)

    def update_gate(self) -> dict[str, float]:
        """Measure the critics' ranking (`rank_figures`) and open the Q term's gate once both figures reach
        their thresholds; an open gate stays open whatever later figures say (they are still measured and
        logged). A figure that cannot be measured yet (too few held-out windows, one class only) is left
        out of the metrics."""
        corr, area, n = self.rank_figures()
        lcfg = self.cfg.learner
        if corr >= lcfg.q_gate_min_corr and area >= lcfg.q_gate_min_auc:  # False for NaN
            self.q_gate_open = True
        figures = {"critic/rank_corr": corr, "critic/rank_auc": area}
        self.rank_metrics = {"critic/rank_windows": float(n), **{k: v for k, v in figures.items() if np.isfinite(v)}}
        return self.rank_metrics

    def _q_off_data(self, prefix_s: PrefixOutput, state_s: Tensor, critic_state: Tensor) -> Tensor:
        """The critics at chunks other than the replay's for the same states: `conservative_samples`
        policy samples and as many uniform random chunks in [-1, 1] each. Returns (C, B, 2M)."""
        m = self.cfg.learner.conservative_samples
        b = state_s.shape[0]
        tiled = prefix_s.repeat_interleave(m)
        with torch.no_grad():
            policy_chunks = self.policy.act(tiled, state_s.repeat_interleave(m, dim=0), generator=self.noise).actions
        random_chunks = torch.rand(policy_chunks.shape, generator=self.noise, device=policy_chunks.device) * 2 - 1
        chunks = torch.cat([policy_chunks.view(b, m, -1), random_chunks.view(b, m, -1)], dim=1)  # (B, 2M, H*A)
        chunks = chunks.view(b * 2 * m, *policy_chunks.shape[1:])  # (B*2M, H, A)
        obs = self.critic_obs(prefix_s).repeat_interleave(2 * m, dim=0)  # (B*2M, ...)
        q = self.critic(obs, critic_state.repeat_interleave(2 * m, dim=0), self._critic_actions(chunks))
        return q.view(q.shape[0], b, 2 * m)  # (C, B, 2M)

    def actor_update(self, batch: WindowBatch, prefix_s: PrefixOutput, state_s: Tensor) -> dict[str, float]:
        """Eq. (actor_objective) on the one-step (CP) or K-step (FM) sample (plus the head's own loss if asked)."""
        lcfg = self.cfg.learner
        anchors = self.policy.condition(prefix_s)
        out = self.policy.act(prefix_s, state_s, anchors=anchors, generator=self.noise)
        gen_loss, gen_info = None, {}
        if lcfg.lambda_gen > 0:  # not in eq. (actor_objective): an extra expert pass only when asked for
            tokens = None if anchors is None else anchors.tokens
            gen_loss, gen_info = self.policy.head.generative_loss(prefix_s, state_s, tokens, batch.actions, self.noise)
        lambda_q = lcfg.lambda_q if self.iteration >= lcfg.q_warmup and self.q_gate_open else 0.0
        bc_rows = self._bc_rows(batch)
        surrogate, cap_info = None, {}
        if lcfg.q_cap > 0:
            q_pi, surrogate, cap_info = self._capped_q_term(batch, prefix_s, state_s, out, lambda_q, bc_rows)
        else:
            q_pi = self._q_at(prefix_s, state_s, out.actions)  # (C, B)
        loss, info = losses.actor_loss(
            out.raw_actions,
            batch.actions,
            q_pi,
            lcfg.lambda_bc,
            lambda_q,
            gen_loss,
            lcfg.lambda_gen,
            bc_rows,
            q_surrogate=surrogate,
        )
        lr_info = self._set_actor_lr()
        self._actor_step(loss)
        extra = {"actor/q_weight": lambda_q} if lcfg.q_gate_period > 0 or lcfg.q_cap > 0 else {}
        return {**info, **gen_info, **cap_info, **lr_info, **extra}

    def _q_at(self, prefix_s: PrefixOutput, state_s: Tensor, actions: Tensor) -> Tensor:
        """The critics (C, B) at the actor's chunks, the gradient reaching the chunk only (as the settings
        allow: not through the rotations, centred over the batch)."""
        lcfg = self.cfg.learner
        self.critic.requires_grad_(False)  # Q(s, pi(s)) trains the actor only
        q_actions = actions if lcfg.q_through_rotation else without_rotation_grad(actions)
        if lcfg.q_centred_gradient:
            q_actions = with_centred_grad(q_actions)
        q_pi = self.critic(
            self.critic_obs(prefix_s), self._critic_state(state_s), self._critic_actions(q_actions)
        )  # (C, B)
        self.critic.requires_grad_(True)
        return q_pi

    def _capped_q_term(
        self, batch: WindowBatch, prefix_s: PrefixOutput, state_s: Tensor, out, lambda_q: float, bc_rows
    ) -> tuple[Tensor, Tensor, dict[str, float]]:
        """`q_cap`: the critics at pi(s) (C, B), detached, and the Q term as a surrogate whose action gradient is
        lambda_q dQ/da capped per row at q_cap times the batch's mean BC pull (losses.capped_q_pull)."""
        leaf = out.actions.detach().requires_grad_(True)
        with torch.enable_grad():
            q_pi = self._q_at(prefix_s, state_s, leaf)
            (q_grad,) = torch.autograd.grad(q_pi.mean(dim=0).sum(), leaf)  # (B, H, A) per-state dQ/da
        target = batch.actions.to(out.raw_actions.device)
        pulls = losses.bc_pull(out.raw_actions, target, self.cfg.learner.lambda_bc)
        if bc_rows is not None:
            pulls = pulls[bc_rows]
        if lambda_q == 0.0:
            pull, info = torch.zeros_like(q_grad), {}
        else:
            pull, info = losses.capped_q_pull(q_grad, pulls, lambda_q, self.cfg.learner.q_cap)
        return q_pi.detach(), losses.pull_surrogate(out.actions, pull), info

    def _set_actor_lr(self) -> dict[str, float]:
        """With `actor_lr_warmup` N: the actor's learning rate for this update, rising linearly from 0 to
        `actor_lr` over the first N actor updates after the critic warm-up. Untouched otherwise."""
        lcfg = self.cfg.learner
        if lcfg.actor_lr_warmup <= 0:
            return {}
        done = self.iteration - lcfg.critic_warmup + 1
        lr = lcfg.actor_lr * min(1.0, max(done, 0) / lcfg.actor_lr_warmup)
        for group in self.actor_opt.param_groups:
            group["lr"] = lr
        return {"actor/lr": lr}

    def _bc_rows(self, batch: WindowBatch) -> Tensor | None:
        """Rows L_BC clones: every row (eq. actor_objective), or with bc_source "demo" only the demonstration
        buffer's (demonstrations and intervention windows), so the policy does not clone its own stalls."""
        source = self.cfg.learner.bc_source
        if source == "all":
            return None
        if source == "demo":
            return batch.from_demo
        raise ValueError(f'learner.bc_source must be "all" or "demo", got {source!r}')

    def grounding_update(self) -> dict[str, float]:
        """Eq. (grounding_loss) on proposal-valid demo windows: an actor-only update (anchors receive it)."""
        batch = sample_proposal_demo(self.buffers, self.cfg.replay.batch_size, self.sampling)
        if batch is None:
            return {}
        anchors = self.policy.condition(self.prefix_source.get(batch.obs_keys))
        loss, info = losses.grounding_loss(
            anchors.attention, batch.masks, batch.mask_valid, self.cfg.grounding, self.policy.prefix.views
        )
        self._actor_step(loss)
        return info

    def _actor_step(self, loss: Tensor) -> None:
        self.actor_opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(self.policy.trainable_parameters(), self.cfg.learner.grad_clip)
        self.actor_opt.step()

    @property
    def version(self) -> int:
        """The policy version the current weights are published under."""
        return self.iteration + self.version_offset

    def version_above(self, logged: int) -> None:
        """Publish under versions above `logged` (the highest a logged episode used) from now on.

        A resumed learner can sit at an earlier iteration than the newest weights the actor used before a
        crash (their checkpoint was never written); its iterations from there make other weights, so they
        must not reuse those version numbers. Equal is allowed: version `logged` at this learner's own
        offset are these very weights.
        """
        with self._lock:
            if self.version < logged:
                self.version_offset = logged - self.iteration + 1

    @property
    def critics_ready(self) -> bool:
        """Whether the critics may rank chunks: the Q gate is open and the critic warm-up is over."""
        return critics_ready_at(self.q_gate_open, self.iteration, self.cfg.learner)

    def publish(self) -> None:
        critic = {k: v.detach().clone() for k, v in self.critic.state_dict().items()}
        self.publisher.publish(
            self.policy.trainable_state_dict(), version=self.version, critic=critic, critics_ready=self.critics_ready
        )

    def add_online_episode(self, record: EpisodeRecord) -> int:
        """A finished online episode into replay; the prefix outputs the actor shipped with it (if any) go into
        the prefix cache, so no update runs the prefix for its frames. Returns its number of windows."""
        shipped, record.prefix = record.prefix, None  # the record may hold shared-memory handles: let them go
        windows = self.buffers.add_online_episode(record)
        if shipped is not None and isinstance(self.prefix_source, CachedPrefix):
            keys = [frame_key(record.episode_id, t) for t in range(len(record.observations))]
            self.prefix_source.prefill(keys, shipped)
        return windows

    def state_dict(self) -> dict:
        """Everything needed to continue learning exactly: weights, targets, optimisers, counters, RNGs.

        A deep copy, so later updates do not reach a state taken for a checkpoint.
        """
        with self._lock:
            return self._state_dict()

    def _state_dict(self) -> dict:
        return copy.deepcopy(
            {
                "iteration": self.iteration,
                "version_offset": self.version_offset,
                "policy": self.policy.trainable_state_dict(),
                "critic": self.critic.state_dict(),
                "critic_target": self.critic_target.state_dict(),
                "actor_opt": self.actor_opt.state_dict(),
                "critic_opt": self.critic_opt.state_dict(),
                "noise_rng": self.noise.get_state(),
                "critic_jitter_rng": self.critic_jitter.get_state(),
                "sampling_rng": self.sampling.bit_generator.state,
                "target_pick_rng": self.target_pick.get_state(),
                "q_gate_open": self.q_gate_open,
            }
        )

    def load_state_dict(self, state: dict) -> None:
        with self._lock:
            self._load_state_dict(state)

    def _load_state_dict(self, state: dict) -> None:
        self.policy.load_trainable_state_dict(state["policy"])
        self.critic.load_state_dict(state["critic"])
        self.critic_target.load_state_dict(state["critic_target"])
        self.actor_opt.load_state_dict(state["actor_opt"])
        self.critic_opt.load_state_dict(state["critic_opt"])
        self.noise.set_state(state["noise_rng"])
        if "critic_jitter_rng" in state:  # checkpoints from before the jitter had its own stream
            self.critic_jitter.set_state(state["critic_jitter_rng"])
        self.sampling.bit_generator.state = state["sampling_rng"]
        self.iteration = int(state["iteration"])
        self.version_offset = int(state.get("version_offset", 0))  # 0 in checkpoints from before it
        if "target_pick_rng" in state:  # checkpoints from before the random target subset
            self.target_pick.set_state(state["target_pick_rng"])
        self.q_gate_open = saved_gate_open(state, self.cfg.learner)
