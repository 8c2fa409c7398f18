"""The named learning recipes (`paper`, `stable`) and the learner pieces `stable` turns on, on a tiny model."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest
import torch

from graft_core import losses
from graft_core.checkpoint import _from_dict
from graft_core.config import METHODS, RunConfig
from graft_core.learner import Learner, auc, pearson
from graft_core.model.policy import GraftPolicy
from graft_core.recipes import DEFAULT_RECIPE, RECIPES, apply_recipe, recipe_deviations, recipe_settings
from graft_core.replay.buffer import ReplayBuffers
from graft_core.replay.sampler import make_batch, sample_balanced
from graft_core.replay.windows import episode_windows
from graft_core.synthetic import synthetic_episode
from graft_core.types import EpisodeRecord
from tests.tiny_config import tiny_run_config


def _tiny_stable(method: str = "rl-cp", **learner) -> RunConfig:
    cfg = apply_recipe(tiny_run_config(method), "stable")
    small = {"critic_warmup": 3, "actor_lr_warmup": 4, "q_gate_period": 1, "q_gate_min_windows": 4, **learner}
    return dataclasses.replace(cfg, learner=dataclasses.replace(cfg.learner, **small))


def _buffers(cfg: RunConfig, online_episodes: int = 4, seed: int = 0) -> ReplayBuffers:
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


def _learner(cfg: RunConfig, seed: int = 0, **kwargs) -> Learner:
    torch.manual_seed(seed)
    return Learner(GraftPolicy(cfg.model), _buffers(cfg, seed=seed, **kwargs), cfg)


def _actor_weights(learner: Learner) -> dict[str, torch.Tensor]:
    return {k: v.clone() for k, v in learner.policy.trainable_state_dict().items()}


# ----- the recipes as settings ------------------------------------------------------------------------------


@pytest.mark.parametrize("name", list(RECIPES))
def test_recipe_settings_are_recorded_and_round_trip(name):
    cfg = apply_recipe(tiny_run_config("graft"), name)
    assert cfg.recipe == name
    sections = {"learner": cfg.learner, "replay": cfg.replay, "critic": cfg.model.critic}
    for section, values in recipe_settings(name).items():
        for key, value in values.items():
            assert getattr(sections[section], key) == value, f"{section}.{key}"
    assert recipe_deviations(cfg) == []
    # The run config as JSON (what a run folder or a bench cell keeps) names the recipe and its values ...
    recorded = json.loads(json.dumps(dataclasses.asdict(cfg)))
    assert recorded["recipe"] == name
    for key, value in recipe_settings(name)["learner"].items():
        assert recorded["learner"][key] == value
    assert recorded["model"]["critic"]["num_critics"] == recipe_settings(name)["critic"]["num_critics"]
    # ... and rebuilds into the same frozen config.
    assert _from_dict(RunConfig, recorded, "run") == cfg
    # Switching recipes and back gives the same config: every recipe-named setting is set either way.
    other = next(n for n in RECIPES if n != name)
    assert apply_recipe(apply_recipe(cfg, other), name) == cfg


@pytest.mark.parametrize("method", list(METHODS))
def test_paper_recipe_is_todays_defaults(method):
    assert apply_recipe(METHODS[method], "paper") == METHODS[method]
    assert METHODS[method].recipe == "paper"
    stable = apply_recipe(METHODS[method], "stable")
    assert apply_recipe(stable, "paper") == METHODS[method]
    # A recipe leaves the method's model (head, anchors) and grounding alone.
    assert stable.model.expert == METHODS[method].model.expert and stable.grounding == METHODS[method].grounding


def test_stable_recipe_values_and_deviations():
    assert DEFAULT_RECIPE == "stable"
    cfg = apply_recipe(RunConfig(), "stable")
    assert (cfg.model.critic.num_critics, cfg.model.critic.target_subset, cfg.model.critic.polyak_tau) == (10, 2, 0.005)
    lcfg, rcfg = cfg.learner, cfg.replay
    assert lcfg.critic_warmup > 0 and lcfg.target_mc_floor and 2 <= lcfg.critic_updates <= 4
    assert 0 < lcfg.q_cap <= 1 and lcfg.actor_lr == 1e-4 and lcfg.actor_lr_warmup > 0
    assert lcfg.bc_source == "demo" and lcfg.q_gate_period > 0
    assert rcfg.takeover_ends_attempt and rcfg.successes_to_demo and rcfg.holdout_every == 10
    assert (lcfg.lambda_bc, lcfg.lambda_q) == (0.5, 1.0)
    tweaked = dataclasses.replace(cfg, learner=dataclasses.replace(lcfg, q_cap=0.25))
    assert recipe_deviations(tweaked) == ["learner.q_cap"]
    with pytest.raises(ValueError, match="unknown recipe"):
        apply_recipe(cfg, "fast")


# ----- Monte-Carlo returns in replay ------------------------------------------------------------------------


def _episode(rewards, interventions=None, terminated=True) -> EpisodeRecord:
    t = len(rewards)
    obs = [{"images": {}, "instruction": "", "state": np.zeros(8, np.float32)} for _ in range(t + 1)]
    return EpisodeRecord(
        episode_id="e",
        observations=obs,
        actions=np.zeros((t, 7), np.float32),
        rewards=np.asarray(rewards, np.float32),
        interventions=np.zeros(t, bool) if interventions is None else np.asarray(interventions, bool),
        terminated=terminated,
        truncated=not terminated,
    )


def test_mc_return_of_a_three_window_episode_by_hand():
    # T = 3, H = 2, success reward at the last step. Windows: j=0 spans steps 0-1 and bootstraps from s_2;
    # j=1 and j=2 reach the terminal step. G_2 = 1, G_1 = 1, G_0 = R_0 + gamma G_2 = 0 + 0.98.
    ws = episode_windows(_episode([0, 0, 1]), horizon=2, gamma=0.98)
    assert [w.obs_key[1] for w in ws] == [0, 1, 2]
    assert [w.mc_return for w in ws] == pytest.approx([0.98, 1.0, 1.0])
    # H = 1, rewards at two steps, gamma 0.5: G_2 = 2, G_1 = 0 + 0.5 * 2, G_0 = 1 + 0.5 * 1.
    ws = episode_windows(_episode([1, 0, 2]), horizon=1, gamma=0.5)
    assert [w.mc_return for w in ws] == pytest.approx([1.5, 1.0, 2.0])
    # Truncated: the window at j=2 is dropped (no s_4), but what it reaches still counts for j=0's G.
    ws = episode_windows(_episode([0, 1, 3], terminated=False), horizon=2, gamma=0.5)
    assert [w.obs_key[1] for w in ws] == [0, 1]
    assert [w.mc_return for w in ws] == pytest.approx([1 + 0.5 * 3, 4.0])


def test_mc_return_stops_at_a_takeover_when_it_ends_the_attempt():
    # T = 6, H = 3, the person drives steps 3-5 and succeeds at step 5.
    rewards, interventions = [0, 0, 0, 0, 0, 1], [0, 0, 0, 1, 1, 1]
    cut = episode_windows(_episode(rewards, interventions), 3, takeover_ends_attempt=True, gamma=0.9)
    assert [w.mc_return for w in cut] == pytest.approx([0, 0, 0, 1, 1, 1])  # the policy's attempt earned nothing
    kept = episode_windows(_episode(rewards, interventions), 3, gamma=0.9)
    assert kept[0].mc_return == pytest.approx(0.9)  # without the cut the person's success reaches j=0


def test_batches_carry_the_windows_mc_returns():
    cfg = tiny_run_config("rl-cp")
    buffers = _buffers(cfg)
    windows = buffers.online.windows()[:5]
    batch = make_batch(buffers, windows, [False] * 5)
    assert batch.mc_returns.tolist() == pytest.approx([w.mc_return for w in windows])
    assert sample_balanced(buffers, 8, np.random.default_rng(0)).mc_returns.shape == (8,)


def test_heldout_episodes_are_never_sampled():
    cfg = tiny_run_config("rl-cp", holdout_every=2)
    buffers = _buffers(cfg, online_episodes=4)  # o1 and o3 are held out
    held = {w.obs_key[0] for w in buffers.heldout.windows()}
    assert held == {"o1", "o3"}
    assert all(w.obs_key[0] not in held for w in buffers.online.windows() + buffers.demo.windows())
    batch = sample_balanced(buffers, 256, np.random.default_rng(0))
    assert not {k[0] for k in batch.obs_keys} & held
    assert buffers.sizes()["heldout"] == len(buffers.heldout)


# ----- the critics: warm-up, targets ------------------------------------------------------------------------


def test_critic_warmup_runs_before_any_actor_update():
    cfg = _tiny_stable(critic_warmup=3)
    learner = _learner(cfg)
    before = _actor_weights(learner)
    critic_before = [p.clone() for p in learner.critic.parameters()]
    for _ in range(3):
        stats = learner.step()
        assert stats.metrics["learner/critic_warmup"] == 1.0 and "actor/bc" not in stats.metrics
    after = learner.policy.trainable_state_dict()
    assert all(torch.equal(after[k], v) for k, v in before.items()), "the actor moved during the critic warm-up"
    assert not learner.actor_opt.state, "the actor's optimiser stepped during the warm-up"
    assert any(not torch.equal(a, b) for a, b in zip(critic_before, learner.critic.parameters(), strict=True))
    stats = learner.step()  # the first actor update
    assert stats.metrics["learner/critic_warmup"] == 0.0 and "actor/bc" in stats.metrics
    moved = learner.policy.trainable_state_dict()
    assert any(not torch.equal(moved[k], v) for k, v in before.items())


def test_target_uses_a_random_pair_of_the_ensemble_and_the_mc_floor():
    learner = _learner(_tiny_stable())
    assert len(learner.critic.nets) == 10
    next_q = torch.arange(30, dtype=torch.float32).view(10, 3)
    picks = [learner._target_subset(next_q) for _ in range(20)]
    assert all(p.shape == (2, 3) for p in picks)
    assert len({tuple(p[:, 0].tolist()) for p in picks}) > 1, "the pair is drawn afresh for every update"
    paper = _learner(tiny_run_config("rl-cp"))
    assert torch.equal(paper._target_subset(next_q[:2]), next_q[:2])
    floored, info = losses.mc_floor_target(torch.tensor([0.2, 0.9, -0.1]), torch.tensor([0.5, 0.5, 0.0]))
    assert floored.tolist() == pytest.approx([0.5, 0.9, 0.0]) and info["critic/mc_floor_share"] == pytest.approx(2 / 3)


def test_each_critic_update_draws_its_pair_from_the_batchs_one_read_of_the_target_critics(monkeypatch):
    learner = _learner(_tiny_stable())
    reads = []
    learner.critic_target.register_forward_hook(lambda module, args, output: reads.append(output.detach().clone()))
    pairs = []
    inner = losses.critic_target
    monkeypatch.setattr(losses, "critic_target", lambda r, m, next_q, g: pairs.append(next_q) or inner(r, m, next_q, g))
    learner.critic_step()
    assert len(reads) == 1 and reads[0].shape[0] == 10  # every target critic, once for the batch
    assert len(pairs) == learner.cfg.learner.critic_updates
    for pair in pairs:  # two of the ten rows read, as drawn for this update
        assert pair.shape == (2, reads[0].shape[1])
        assert all(any(torch.equal(row, full) for full in reads[0]) for row in pair)


# ----- the gate ---------------------------------------------------------------------------------------------


def test_ranking_figures_by_hand():
    assert auc(torch.tensor([0.1, 0.2, 0.8, 0.9]), torch.tensor([False, False, True, True])) == 1.0
    assert auc(torch.tensor([0.9, 0.2, 0.2, 0.1]), torch.tensor([False, True, False, True])) == pytest.approx(0.125)
    assert np.isnan(auc(torch.tensor([0.1, 0.2]), torch.tensor([True, True])))
    assert pearson(torch.tensor([1.0, 2.0, 3.0]), torch.tensor([2.0, 4.0, 6.0])) == pytest.approx(1.0)
    assert np.isnan(pearson(torch.tensor([1.0, 1.0]), torch.tensor([0.0, 1.0])))


def test_rank_figures_read_the_heldout_windows():
    cfg = _tiny_stable(q_gate_min_windows=4)
    cfg = dataclasses.replace(cfg, replay=dataclasses.replace(cfg.replay, holdout_every=3))
    learner = _learner(cfg, online_episodes=8)  # o2 (a success) and o5 (a failure) held out
    corr, area, n = learner.rank_figures()
    assert n == min(cfg.learner.q_gate_windows, len(learner.buffers.heldout)) and n > 0
    assert np.isfinite(corr) and 0.0 <= area <= 1.0
    stats = learner.step()
    assert stats.metrics["critic/rank_windows"] == n and "critic/rank_auc" in stats.metrics


@pytest.mark.parametrize("policy_only", [False, True])
def test_rank_figures_can_leave_the_persons_windows_out(monkeypatch, policy_only):
    import graft_core.learner as learner_module

    cfg = _tiny_stable(q_gate_min_windows=4, q_gate_policy_windows=policy_only)
    cfg = dataclasses.replace(cfg, replay=dataclasses.replace(cfg.replay, holdout_every=3))
    learner = _learner(cfg, online_episodes=8)  # every episode has a person's steps 2-5
    held = learner.buffers.heldout.windows()
    own = [w for w in held if not w.has_intervention]
    assert 0 < len(own) < len(held)
    ranked = []
    real_make_batch = learner_module.make_batch

    def recording_make_batch(buffers, windows, from_demo):
        ranked.extend(windows)
        return real_make_batch(buffers, windows, from_demo)

    monkeypatch.setattr(learner_module, "make_batch", recording_make_batch)
    _, _, n = learner.rank_figures()
    assert n == len(ranked) == min(cfg.learner.q_gate_windows, len(own if policy_only else held))
    assert any(w.has_intervention for w in ranked) is not policy_only


def test_gate_holds_the_q_term_off_until_the_critics_rank(monkeypatch):
    cfg = _tiny_stable(critic_warmup=0, q_gate_min_corr=0.5, q_gate_min_auc=0.75)
    gated = _learner(cfg)
    bc_only = _learner(dataclasses.replace(cfg, learner=dataclasses.replace(cfg.learner, lambda_q=0.0)))
    figures = {"value": (0.2, 0.9, 100)}  # correlation below its threshold
    monkeypatch.setattr(gated, "rank_figures", lambda: figures["value"])
    for value in [(0.2, 0.9, 100), (0.9, 0.6, 100), (float("nan"), float("nan"), 3)]:
        figures["value"] = value
        stats = gated.step()
        bc_only.step()
        assert stats.metrics["actor/q_gate_open"] == 0.0 and stats.metrics["actor/q_weight"] == 0.0
        # Held off, the actor update is BC alone: the same weights as a learner without a Q term.
        ours, theirs = gated.policy.trainable_state_dict(), bc_only.policy.trainable_state_dict()
        assert all(torch.equal(ours[k], theirs[k]) for k in ours)
    figures["value"] = (0.6, 0.8, 100)  # both pass
    stats = gated.step()
    assert stats.metrics["actor/q_gate_open"] == 1.0 and stats.metrics["actor/q_weight"] == 1.0
    assert stats.metrics["critic/rank_corr"] == 0.6
    figures["value"] = (0.0, 0.5, 100)  # once open it stays open; the figures are still logged
    stats = gated.step()
    assert stats.metrics["actor/q_gate_open"] == 1.0 and stats.metrics["critic/rank_corr"] == 0.0
    # The open gate survives a checkpoint.
    restored = _learner(cfg)
    restored.load_state_dict(gated.state_dict())
    assert restored.q_gate_open


def test_paper_learner_has_no_gate():
    learner = _learner(tiny_run_config("rl-cp"))
    assert learner.q_gate_open
    stats = learner.step()
    assert not {"actor/q_gate_open", "critic/rank_corr", "actor/q_weight", "learner/critic_warmup"} & set(stats.metrics)


# ----- the bounded actor update -----------------------------------------------------------------------------


def test_capped_q_pull_is_bounded_by_the_bc_pull_on_a_hand_built_batch():
    gen = torch.Generator().manual_seed(0)
    b, h, a, cap, lambda_bc = 6, 4, 7, 0.5, 0.5
    data = torch.rand(b, h, a, generator=gen) * 2 - 1
    start = data + 0.1 * torch.randn(b, h, a, generator=gen)
    direction = torch.randn(h, a, generator=gen)

    def huge_critic(chunks):  # Q = 1e6 <w, a> per row: an action gradient a million times the data's scale
        return 1e6 * (chunks * direction).flatten(1).sum(1)

    chunk = start.clone().requires_grad_(True)
    (q_grad,) = torch.autograd.grad(huge_critic(chunk).sum(), chunk)
    pulls = losses.bc_pull(chunk, data, lambda_bc)
    capped, info = losses.capped_q_pull(q_grad, pulls, lambda_q=1.0, cap=cap)
    bound = cap * pulls.flatten(1).norm(dim=1).mean()
    assert (capped.flatten(1).norm(dim=1) <= bound * (1 + 1e-5)).all()
    assert info["actor/q_scale"] < 1e-5  # the cap is what binds
    (surrogate_grad,) = torch.autograd.grad(losses.pull_surrogate(chunk, capped), chunk)
    torch.testing.assert_close(surrogate_grad, -capped / b)

    # Gradient descent on free chunks with the capped objective never takes a chunk further from its data
    # than the farthest was at the start; the uncapped objective sends them far away.
    def descend(use_cap: bool) -> list[float]:
        x = start.clone().requires_grad_(True)
        farthest = []
        for _ in range(200):
            q = huge_critic(x)
            bc = lambda_bc * (x - data).pow(2).flatten(1).sum(1).mean()
            if use_cap:
                (g,) = torch.autograd.grad(q.sum(), x, retain_graph=True)
                pull, _ = losses.capped_q_pull(g, losses.bc_pull(x, data, lambda_bc), 1.0, cap)
                loss = bc + losses.pull_surrogate(x, pull)
            else:
                loss = bc - q.mean()
            (step,) = torch.autograd.grad(loss, x)
            with torch.no_grad():
                x -= 0.5 * step
            farthest.append(float((x.detach() - data).flatten(1).norm(dim=1).max()))
        return farthest

    start_farthest = float((start - data).flatten(1).norm(dim=1).max())
    assert max(descend(use_cap=True)) <= start_farthest * (1 + 1e-5)
    assert descend(use_cap=False)[-1] > 1e3 * start_farthest


class _HugeGradientCritic(torch.nn.Module):
    """C critics that all value a chunk 1e6 times its component sum: dQ/da = 1e6 everywhere."""

    def __init__(self, num_critics: int) -> None:
        super().__init__()
        self.nets = torch.nn.ModuleList(torch.nn.Linear(1, 1) for _ in range(num_critics))

    def forward(self, obs, state, actions):
        return (1e6 * actions.flatten(1).sum(1))[None].expand(len(self.nets), -1)


def test_learner_caps_the_q_pull_of_a_huge_critic_on_every_row():
    cfg = _tiny_stable(critic_warmup=0, q_gate_period=0)
    learner = _learner(cfg)
    learner.critic = _HugeGradientCritic(cfg.model.critic.num_critics)
    batch = sample_balanced(learner.buffers, cfg.replay.batch_size, learner.sampling)
    prefix_s, _ = learner._prefix_pair(batch)
    state_s = learner._states(batch.obs_keys)
    out = learner.policy.act(prefix_s, state_s, generator=learner.noise)
    _, surrogate, info = learner._capped_q_term(batch, prefix_s, state_s, out, 1.0, learner._bc_rows(batch))
    (grad,) = torch.autograd.grad(surrogate, out.actions)
    rows = grad.flatten(1).norm(dim=1) * len(batch)  # per-row pull on the chunk
    pulls = losses.bc_pull(out.raw_actions, batch.actions, cfg.learner.lambda_bc)[batch.from_demo]
    bound = cfg.learner.q_cap * pulls.flatten(1).norm(dim=1).mean()
    assert float(rows.max()) <= float(bound) * (1 + 1e-4) and info["actor/q_pull"] > 1e6
    # The whole stable actor update with this critic runs and leaves finite weights.
    stats = learner.actor_update(batch, prefix_s, state_s)
    assert np.isfinite(list(stats.values())).all()
    assert all(torch.isfinite(v).all() for v in learner.policy.trainable_state_dict().values())


def test_actor_learning_rate_warms_up_from_zero_after_the_critic_warmup():
    cfg = _tiny_stable(critic_warmup=2, actor_lr_warmup=4, q_gate_period=0)
    learner = _learner(cfg)
    rates = [learner.step().metrics.get("actor/lr") for _ in range(7)]
    lr = cfg.learner.actor_lr
    assert rates[:2] == [None, None]  # the critic warm-up: no actor update
    assert rates[2:] == pytest.approx([lr / 4, lr / 2, 3 * lr / 4, lr, lr])


@pytest.mark.parametrize("method", ["rl-cp", "graft"])
def test_stable_learner_steps_and_resumes(method):
    cfg = _tiny_stable(method, critic_warmup=1)
    cfg = dataclasses.replace(cfg, replay=dataclasses.replace(cfg.replay, holdout_every=3))
    learner = _learner(cfg, online_episodes=6)
    for _ in range(4):
        stats = learner.step()
    assert np.isfinite(list(stats.metrics.values())).all()
    state = learner.state_dict()
    other = _learner(cfg, online_episodes=6)
    other.load_state_dict(state)
    a, b = learner.step(), other.step()
    for name, value in learner.policy.trainable_state_dict().items():
        torch.testing.assert_close(other.policy.trainable_state_dict()[name], value, atol=1e-6, rtol=0)
    assert a.metrics.keys() == b.metrics.keys()
