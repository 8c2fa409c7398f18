"""Pretraining on a tiny model: the loss falls, an interrupted run resumes to the same weights, bad resumes fail."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from graft_core.checkpoint import CheckpointError, load_prior, policy_from_prior
from graft_core.demos import demo_dataset
from graft_core.pretrain import PretrainConfig, checkpoint_dirs, learning_rate, pretrain, random_shift
from graft_core.synthetic import synthetic_episode
from tests.tiny_config import tiny_run_config


@pytest.fixture(scope="module")
def model_cfg():
    return tiny_run_config("graft").model


def _records(model_cfg, episodes=2, length=12):
    rng = np.random.default_rng(0)
    records = []
    for i in range(episodes):
        record = synthetic_episode(f"d{i}", length, model_cfg.prefix, rng, demonstration=True)
        # Smooth, state-dependent chunks are learnable; the synthetic uniform actions are pure noise.
        record.actions = np.tile(np.linspace(-0.5, 0.5, 7, dtype=np.float32) * (1 - 2 * (i % 2)), (length, 1))
        records.append(record)
    return records


def _cfg(**overrides):
    base = PretrainConfig(
        steps=20,
        batch_size=8,
        lr=1e-3,
        warmup_steps=2,
        checkpoint_every=5,
        keep_checkpoints=2,
        bf16_prefix=False,
        num_threads=1,
    )
    return dataclasses.replace(base, **overrides)


def test_loss_is_finite_and_falls_on_a_fixed_dataset(model_cfg, tmp_path):
    terms = []
    result = pretrain(
        _records(model_cfg),
        model_cfg,
        _cfg(steps=30, checkpoint_every=100),
        tmp_path,
        progress=lambda step, info: terms.append([info["fm/loss"], info["bc"]]),
    )
    losses, terms = np.array(result.losses), np.array(terms)  # (30,), (30, 2)
    assert len(losses) == 30 and np.isfinite(losses).all()
    assert losses[-10:].mean() < 0.8 * losses[:10].mean()
    # The consistency-training term is noisy step to step (a random noise-level pair per batch); the
    # flow-matching and one-step BC terms fall steadily.
    assert (terms[-5:].mean(0) < 0.8 * terms[:5].mean(0)).all()


def test_every_term_reaches_the_prefix(model_cfg, tmp_path):
    """The prefix is trained during pretraining (it is frozen only during adaptation)."""
    torch.manual_seed(0)
    result = pretrain(_records(model_cfg), model_cfg, _cfg(steps=3, checkpoint_every=100), tmp_path / "a")
    fresh = pretrain(_records(model_cfg), model_cfg, _cfg(steps=1, checkpoint_every=100, lr=0.0), tmp_path / "b")
    trained, initial = result.prior.prefix.state_dict(), fresh.prior.prefix.state_dict()
    assert not torch.equal(trained["layers.0.q.weight"], initial["layers.0.q.weight"])


class _Interrupt(Exception):
    pass


@pytest.mark.slow  # 1.6 s of the fast tier's minute
def test_interrupted_run_resumes_to_the_same_weights(model_cfg, tmp_path):
    records = _records(model_cfg)
    straight = pretrain(records, model_cfg, _cfg(), tmp_path / "straight")

    def interrupt(step, info):
        if step == 13:
            raise _Interrupt

    with pytest.raises(_Interrupt):
        pretrain(records, model_cfg, _cfg(), tmp_path / "resumed", progress=interrupt)
    assert [d.name for d in checkpoint_dirs(tmp_path / "resumed")] == ["step_0000005", "step_0000010"]
    resumed = pretrain(records, model_cfg, _cfg(), tmp_path / "resumed")

    assert resumed.resumed_from == 10 and resumed.steps == 20 and len(resumed.losses) == 10
    assert resumed.losses == straight.losses[10:]
    expected = straight.prior.state_dict()
    for name, tensor in resumed.prior.state_dict().items():
        assert torch.equal(tensor, expected[name]), name
    assert [d.name for d in checkpoint_dirs(tmp_path / "resumed")] == ["step_0000015", "step_0000020"]


def test_resume_refuses_different_settings(model_cfg, tmp_path):
    records = _records(model_cfg)
    pretrain(records, model_cfg, _cfg(steps=5), tmp_path)
    with pytest.raises(CheckpointError, match="cannot resume.*pretrain"):
        pretrain(records, model_cfg, _cfg(steps=5, lr=5e-4), tmp_path)


def test_resume_fills_settings_an_older_checkpoint_did_not_have(model_cfg, tmp_path):
    import json

    records = _records(model_cfg)
    pretrain(records, model_cfg, _cfg(steps=2, checkpoint_every=2), tmp_path)
    config_path = checkpoint_dirs(tmp_path)[-1] / "config.json"
    config = json.loads(config_path.read_text())
    del config["meta"]["pretrain"]["lambda_lookahead"]  # written before these settings existed
    del config["meta"]["model"]["expert"]["keypoints"]
    config_path.write_text(json.dumps(config))
    assert pretrain(records, model_cfg, _cfg(steps=2, checkpoint_every=2), tmp_path).resumed_from == 2
    config["meta"]["pretrain"]["lr"] = 0.5  # a setting that does differ is still refused
    config_path.write_text(json.dumps(config))
    with pytest.raises(CheckpointError, match="pretrain settings differ"):
        pretrain(records, model_cfg, _cfg(steps=2, checkpoint_every=2), tmp_path)


def test_pretraining_fits_the_state_statistics_of_its_demonstrations(model_cfg, tmp_path):
    records = _records(model_cfg)
    states = demo_dataset(records, model_cfg.prefix, horizon=10).states  # (W, 8)
    raw = _cfg(steps=1, fit_state_norm=False)
    unfitted = pretrain(records, model_cfg, raw, tmp_path / "raw").prior.consistency_head.expert
    assert torch.equal(unfitted.state_norm.std, torch.ones(8))  # off: the raw state
    result = pretrain(records, model_cfg, _cfg(steps=1), tmp_path)  # the default fits them
    for head in (result.prior.flow_head, result.prior.consistency_head):
        assert torch.allclose(head.expert.state_norm.mean, states.mean(0))
    policy = policy_from_prior(result.prior_dir, "rl-cp")  # the statistics travel with the prior
    assert torch.equal(policy.head.expert.state_norm.std, result.prior.consistency_head.expert.state_norm.std)


@pytest.mark.parametrize("keypoints", [0, 2])
def test_the_written_prior_builds_every_method(model_cfg, tmp_path, keypoints):
    model_cfg = dataclasses.replace(model_cfg, expert=dataclasses.replace(model_cfg.expert, keypoints=keypoints))
    cfg = _cfg(steps=2, lambda_lookahead=1.0 if keypoints else 0.0)
    result = pretrain(_records(model_cfg), model_cfg, cfg, tmp_path, meta={"command": "graft pretrain"})
    assert load_prior(result.prior_dir).cfg.anchors.enabled
    for method in ("rl-fm", "rl-cp", "graft-union", "graft"):
        policy = policy_from_prior(result.prior_dir, method)
        assert torch.equal(policy.prefix.patch_embed.weight, result.prior.prefix.patch_embed.weight)
        assert (policy.head.expert.keypoints is not None) == bool(keypoints)
        assert policy.head.expert.lookahead_out is None  # pretraining's MLP is not part of a policy
        if keypoints:  # the keypoints the prior learnt are the ones the method starts from
            head = result.prior.flow_head if method == "rl-fm" else result.prior.consistency_head
            assert torch.equal(policy.head.expert.keypoints.out.weight, head.expert.keypoints.out.weight)


def test_demo_dataset_pads_the_tail_of_a_terminated_episode(model_cfg):
    records = _records(model_cfg, episodes=1, length=12)
    dataset = demo_dataset(records, model_cfg.prefix, horizon=10)
    assert dataset.num_windows == 12  # a window at every step of a terminated (successful) episode
    obs, chunks = dataset.batch(torch.tensor([11]))
    assert chunks.shape == (1, 10, 7)
    assert torch.equal(chunks[0, -1], torch.from_numpy(records[0].actions[-1]))
    assert torch.equal(obs.images["side"][0], torch.from_numpy(records[0].observations[11]["images"]["side"]))


def test_demo_dataset_clones_expert_labels_when_asked(model_cfg, tmp_path):
    records = _records(model_cfg, episodes=1, length=12)
    labels = np.clip(records[0].actions * 0.5 + 0.1, -1, 1).astype(np.float32)  # (T, A)
    labelled = dataclasses.replace(records[0], expert_actions=labels)
    chunks = demo_dataset([labelled], model_cfg.prefix, horizon=10, expert_labels=True).chunks  # (W, H, A)
    assert torch.equal(chunks[0], torch.from_numpy(labels[:10]))
    assert torch.equal(chunks[11, -1], torch.from_numpy(labels[-1]))  # the padded tail too
    executed = demo_dataset([labelled], model_cfg.prefix, horizon=10).chunks  # the default: executed actions
    assert torch.equal(executed[0], torch.from_numpy(records[0].actions[:10]))
    with pytest.raises(ValueError, match="no expert action labels"):
        demo_dataset(records, model_cfg.prefix, horizon=10, expert_labels=True)
    with pytest.raises(ValueError, match="no expert action labels"):  # pretraining asks for them by config
        pretrain(records, model_cfg, _cfg(steps=1, expert_labels=True), tmp_path)


def test_random_shift_moves_content_and_keeps_pixels():
    images = torch.arange(2 * 8 * 8 * 3, dtype=torch.int64).remainder(256).to(torch.uint8).reshape(2, 8, 8, 3)
    generator = torch.Generator().manual_seed(0)
    shifted = random_shift(images, 2, generator)
    assert shifted.shape == images.shape and shifted.dtype == torch.uint8
    assert set(shifted.unique().tolist()) <= set(images.unique().tolist())
    assert not torch.equal(shifted, images)
    assert torch.equal(random_shift(images, 0, generator), images)


def test_learning_rate_warms_up_then_decays():
    cfg = PretrainConfig(steps=100, warmup_steps=10, lr=1.0, min_lr_ratio=0.1)
    assert learning_rate(0, cfg) == pytest.approx(0.1)
    assert learning_rate(9, cfg) == pytest.approx(1.0)
    assert learning_rate(100, cfg) == pytest.approx(0.1)
    assert learning_rate(50, cfg) < learning_rate(20, cfg)


def test_demo_dataset_lookahead_is_the_tcp_planar_displacement_clamped_at_the_episode_end(model_cfg):
    record = _records(model_cfg, episodes=1, length=12)[0]
    dataset = demo_dataset([record], model_cfg.prefix, horizon=4, lookahead_steps=(2, 20))
    xy = np.stack([o["state"][:2] for o in record.observations])  # (13, 2)
    assert dataset.lookahead.shape == (dataset.num_windows, 2, 2)
    for j in range(dataset.num_windows):
        assert np.allclose(dataset.lookahead[j, 0].numpy(), xy[min(j + 2, 12)] - xy[j])
        assert np.allclose(dataset.lookahead[j, 1].numpy(), xy[12] - xy[j])  # 20 steps ahead is past the end
    assert torch.allclose(dataset.lookahead_scale, dataset.lookahead.std(dim=0).clamp_min(1e-3))
    assert demo_dataset([record], model_cfg.prefix, horizon=4).lookahead is None  # not asked for


def test_the_lookahead_objective_trains_the_keypoints_of_both_experts(model_cfg, tmp_path):
    from graft_core.checkpoint import PriorModel

    expert = dataclasses.replace(model_cfg.expert, keypoints=2)
    with_keypoints = dataclasses.replace(model_cfg, expert=expert)
    records = _records(model_cfg)
    dataset = demo_dataset(records, model_cfg.prefix, horizon=4, lookahead_steps=expert.lookahead_steps)
    torch.manual_seed(0)
    prior = PriorModel(with_keypoints)
    obs, _ = dataset.batch(torch.arange(6))
    target = dataset.lookahead[:6] / dataset.lookahead_scale  # (6, S_l, 2)
    prefix = prior.prefix(obs)
    heads = (prior.flow_head, prior.consistency_head)
    sum((h.expert.lookahead(prefix, obs.state) - target).pow(2).mean() for h in heads).backward()
    for head in heads:  # the objective alone reaches each expert's keypoint logits
        assert all(layer.weight.grad.abs().sum() > 0 for layer in head.expert.keypoints.logits)
        assert head.expert.action_out.weight.grad is None  # and nothing the actions are read from

    terms = []
    pretrain(
        records,
        with_keypoints,
        _cfg(steps=3, checkpoint_every=100, lambda_lookahead=1.0),
        tmp_path,
        progress=lambda step, info: terms.append(info["lookahead"]),
    )
    assert len(terms) == 3 and all(np.isfinite(terms))
    with pytest.raises(ValueError, match="needs keypoints"):
        pretrain(_records(model_cfg), model_cfg, _cfg(steps=1, lambda_lookahead=1.0), tmp_path / "none")


def test_fine_tuning_starts_from_the_given_prior_and_keeps_its_state_statistics(model_cfg, tmp_path):
    records = _records(model_cfg)
    base = pretrain(records, model_cfg, _cfg(steps=4, checkpoint_every=100), tmp_path / "base")
    other = _records(model_cfg, episodes=3, length=9)  # another task's data: other state statistics
    start = pretrain(
        other, model_cfg, _cfg(steps=1, lr=0.0, checkpoint_every=100), tmp_path / "zero", init=base.prior_dir
    )
    expected = base.prior.state_dict()
    for name, tensor in start.prior.state_dict().items():  # lr 0: the base prior's weights, statistics included
        assert torch.equal(tensor, expected[name]), name
    tuned = pretrain(other, model_cfg, _cfg(steps=2, checkpoint_every=1), tmp_path / "tuned", init=base.prior_dir)
    assert not torch.equal(tuned.prior.prefix.state_dict()["layers.0.q.weight"], expected["prefix.layers.0.q.weight"])
    # A resume must start from the same prior; a prior of another model is refused with its folder named.
    pretrain(other, model_cfg, _cfg(steps=2, checkpoint_every=1), tmp_path / "zero2")
    with pytest.raises(CheckpointError, match="init settings differ"):
        pretrain(other, model_cfg, _cfg(steps=2, checkpoint_every=1), tmp_path / "zero2", init=base.prior_dir)
    wider = dataclasses.replace(model_cfg, expert=dataclasses.replace(model_cfg.expert, keypoints=2))
    with pytest.raises(CheckpointError, match="model config differs"):
        pretrain(other, wider, _cfg(steps=1), tmp_path / "wide", init=base.prior_dir)


def test_pretraining_can_start_both_experts_from_a_pi0_checkpoints_expert(model_cfg, tmp_path):
    from safetensors.torch import save_file

    from graft_core.checkpoint import PriorModel
    from graft_core.model.pi0_weights import EXPERT_KV_KEYS, EXPERT_LAYER_KEYS, EXPERT_MARK

    gemma_cfg = dataclasses.replace(model_cfg, expert=dataclasses.replace(model_cfg.expert, layer_style="gemma"))
    torch.manual_seed(3)
    source = PriorModel(gemma_cfg).flow_head.expert  # shapes of a pi0 expert for this tiny model
    pi0, root = {}, f"model.{EXPERT_MARK}model."
    for i, layer in enumerate(source.layers):
        own = {k: torch.randn_like(v) for k, v in layer.state_dict().items()}
        pi0.update({f"{root}layers.{i}.{theirs}": own[ours] for theirs, ours in EXPERT_LAYER_KEYS.items()})
        keys, values = own["kv.weight"].chunk(2)
        pi0.update(
            {f"{root}layers.{i}.{name}": t.contiguous() for name, t in zip(EXPERT_KV_KEYS, (keys, values), strict=True)}
        )
    pi0[f"{root}norm.weight"] = torch.randn(model_cfg.expert.width)
    (tmp_path / "pi0").mkdir()
    save_file(pi0, str(tmp_path / "pi0" / "model.safetensors"))

    result = pretrain(
        _records(model_cfg),
        gemma_cfg,
        _cfg(steps=1, lr=0.0, checkpoint_every=100),
        tmp_path / "a",
        expert_from=tmp_path / "pi0",
    )
    for head in (result.prior.flow_head, result.prior.consistency_head):
        assert torch.equal(head.expert.layers[1].mlp.gate.weight, pi0[f"{root}layers.1.mlp.gate_proj.weight"])
        assert torch.equal(head.expert.final_norm.weight, pi0[f"{root}norm.weight"])
    with pytest.raises(ValueError, match="layer_style 'gemma'"):  # the plain expert has no gate to fill
        pretrain(_records(model_cfg), model_cfg, _cfg(steps=1), tmp_path / "b", expert_from=tmp_path / "pi0")


def _with_layouts(records, groups=(1, 2)):
    """Give each record the layout its recorder would keep: one planar offset per object group."""
    for i, record in enumerate(records):
        count = groups[i % len(groups)]
        record.info["layout"] = {f"group{g}": [0.01 * (i + 1), -0.005 * (g + 1)] for g in range(count)}
    return records


def test_demo_dataset_layout_pads_tasks_with_fewer_object_groups(model_cfg):
    records = _with_layouts(_records(model_cfg, episodes=2, length=12))
    dataset = demo_dataset(records, model_cfg.prefix, horizon=4, layout=True)
    per_episode = dataset.num_windows // 2
    assert dataset.layout.shape == (dataset.num_windows, 2, 2)
    assert dataset.layout_mask[:per_episode].tolist() == [[True, False]] * per_episode  # one group, one slot padded
    assert dataset.layout_mask[per_episode:].all()
    assert torch.allclose(dataset.layout[0, 0], torch.tensor([0.01, -0.005]))
    assert torch.allclose(dataset.layout[-1, 1], torch.tensor([0.02, -0.01]))
    # The second slot's spread is over the windows that hold it only: one episode, so no spread (the 1 mm floor).
    assert dataset.layout_scale[1].tolist() == pytest.approx([1e-3, 1e-3])
    assert demo_dataset(records, model_cfg.prefix, horizon=4).layout is None  # not asked for
    del records[0].info["layout"]
    with pytest.raises(ValueError, match="records no object layout"):
        demo_dataset(records, model_cfg.prefix, horizon=4, layout=True)


def test_the_layout_objective_trains_the_keypoints_resumes_and_stays_out_of_the_prior(model_cfg, tmp_path):
    from graft_core.checkpoint import PriorModel
    from graft_core.layout_probe import LayoutProbe

    with_keypoints = dataclasses.replace(model_cfg, expert=dataclasses.replace(model_cfg.expert, keypoints=2))
    records = _with_layouts(_records(model_cfg))
    dataset = demo_dataset(records, model_cfg.prefix, horizon=4, layout=True)
    torch.manual_seed(0)
    prior = PriorModel(with_keypoints)
    experts = {"flow": prior.flow_head.expert, "consistency": prior.consistency_head.expert}
    probe = LayoutProbe(experts, groups=2)
    windows = torch.arange(dataset.num_windows)
    obs, _ = dataset.batch(windows)
    target = dataset.layout / dataset.layout_scale
    probe.loss(experts, prior.prefix(obs), obs.state, target, dataset.layout_mask).backward()
    for expert in experts.values():  # the objective alone reaches each expert's keypoint logits
        assert all(layer.weight.grad.abs().sum() > 0 for layer in expert.keypoints.logits)
        assert expert.action_out.weight.grad is None  # and nothing the actions are read from
    # A padded slot costs nothing: moving its target leaves the loss where it was.
    moved = target.clone()
    moved[~dataset.layout_mask] = 100.0
    with torch.no_grad():
        prefix = prior.prefix(obs)
        assert torch.equal(
            probe.loss(experts, prefix, obs.state, target, dataset.layout_mask),
            probe.loss(experts, prefix, obs.state, moved, dataset.layout_mask),
        )

    cfg = _cfg(steps=6, checkpoint_every=3, lambda_lookahead=1.0, lambda_layout=1.0)
    terms = []
    straight = pretrain(records, with_keypoints, cfg, tmp_path / "straight", progress=lambda s, i: terms.append(i))
    assert len(terms) == 6 and all(np.isfinite(t["layout"]) for t in terms)

    def interrupt(step, info):
        if step == 4:
            raise _Interrupt

    with pytest.raises(_Interrupt):
        pretrain(records, with_keypoints, cfg, tmp_path / "resumed", progress=interrupt)
    resumed = pretrain(records, with_keypoints, cfg, tmp_path / "resumed")
    assert resumed.resumed_from == 3 and resumed.losses == straight.losses[3:]  # the probe resumed as well
    assert not any("layout" in name for name in load_prior(straight.prior_dir).state_dict())
    policy_from_prior(straight.prior_dir, "graft")  # a prior made with it builds a method's policy as any other
    with pytest.raises(ValueError, match="layout objective needs keypoints"):
        pretrain(records, model_cfg, _cfg(steps=1, lambda_layout=1.0), tmp_path / "none")
