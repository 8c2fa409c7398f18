"""The PaliGemma prefix on a tiny random PaliGemma (the real transformers classes, no download): the K/V
contract, a policy and a learner on it, the frozen backbone, and pi0-layout weights in and refused."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

transformers = pytest.importorskip("transformers")

from graft_core.learner import Learner  # noqa: E402
from graft_core.model.obs import batch_from_observations  # noqa: E402
from graft_core.model.paligemma_prefix import (  # noqa: E402
    PaliGemmaPrefix,
    load_backbone,
    paligemma_prefix_config,
)
from graft_core.model.paligemma_presets import PRESETS, paligemma_config  # noqa: E402
from graft_core.model.pi0_weights import (  # noqa: E402
    EXPERT_MARK,
    Pi0WeightsError,
    canonical_key,
    infer_paligemma_config,
    read_pi0_prefix_state,
    to_pi0_key,
)
from graft_core.model.policy import GraftPolicy, build_prefix  # noqa: E402
from graft_core.replay.buffer import ReplayBuffers  # noqa: E402
from graft_core.synthetic import synthetic_episode  # noqa: E402
from tests.tiny_config import tiny_run_config  # noqa: E402

VISION_HEAD_DIM, TEXT_HEAD_DIM = 16, 16


def tiny_paligemma_config():
    """SigLIP of 32 px images in 8 px patches (16 tokens a view, as the tiny run config's grid) and a
    two-layer Gemma of width 48 with one key/value head; the image token the vocabulary's last id (299)."""
    return paligemma_config(PRESETS["tiny"])


def _prefix(cfg, seed=0):
    torch.manual_seed(seed)
    return PaliGemmaPrefix.from_config(tiny_paligemma_config(), cfg.model.prefix)


def _obs(cfg, n=3, seed=0, instruction=None):
    episode = synthetic_episode("e", n, cfg.model.prefix, np.random.default_rng(seed))
    observations = episode.observations[:n]
    if instruction is not None:
        observations = [{**o, "instruction": instruction} for o in observations]
    return batch_from_observations(observations, cfg.model.prefix)


def test_prefix_output_follows_the_kv_contract():
    cfg = tiny_run_config("graft")
    prefix = _prefix(cfg)
    out = prefix(_obs(cfg, n=2, instruction="open the dish"))
    pc, patches = cfg.model.prefix, 16
    num_tokens = 2 * patches + pc.max_text_tokens
    assert (prefix.width, prefix.num_layers, prefix.num_kv_heads, prefix.head_dim) == (48, 2, 1, TEXT_HEAD_DIM)
    assert prefix.view_token_slices == {"side": slice(0, 16), "wrist": slice(16, 32)}
    assert len(out.keys) == len(out.values) == 2
    for k, v in zip(out.keys, out.values, strict=True):
        assert k.shape == v.shape == (2, 1, num_tokens, TEXT_HEAD_DIM)
        assert k.dtype == torch.float32
    assert out.view_tokens["side"].shape == out.view_tokens["wrist"].shape == (2, patches, 48)
    assert out.context.shape == (2, 48)
    assert out.pad_mask.shape == (2, num_tokens)
    assert out.pad_mask.sum(1).tolist() == [2 * patches + 4] * 2  # images, BOS and three words
    assert all(torch.isfinite(t).all() for t in out.to_tensors().values() if t.is_floating_point())
    # The context is the mean of the real tokens' final hidden states; view tokens are their view's slice.
    x = torch.cat([out.view_tokens["side"], out.view_tokens["wrist"]], dim=1)
    assert torch.equal(out.view_tokens["wrist"], x[:, 16:32])


def test_attention_is_full_inside_the_prefix():
    """As pi0: an image token's final state depends on the instruction after it (no causal mask)."""
    cfg = tiny_run_config("graft")
    prefix = _prefix(cfg)
    a = prefix(_obs(cfg, n=1, instruction="open the dish"))
    b = prefix(_obs(cfg, n=1, instruction="close the lid"))
    assert not torch.allclose(a.view_tokens["side"], b.view_tokens["side"])
    assert torch.equal(a.keys[0][:, :, 0], b.keys[0][:, :, 0])  # the first layer's keys are per token


def test_images_of_another_size_are_resized_to_the_vision_towers():
    cfg = tiny_run_config("graft")
    big = dataclasses.replace(cfg.model.prefix, image_size=64)
    prefix = PaliGemmaPrefix.from_config(tiny_paligemma_config(), big)
    episode = synthetic_episode("e", 2, big, np.random.default_rng(0))
    out = prefix(batch_from_observations(episode.observations[:2], big))
    assert out.view_tokens["side"].shape == (2, 16, 48)


def test_policy_on_the_paligemma_prefix_samples_chunks():
    for method in ("graft", "rl-fm"):
        cfg = tiny_run_config(method)
        policy = GraftPolicy(cfg.model, prefix=_prefix(cfg))
        out = policy.infer(_obs(cfg, n=3))
        assert out.actions.shape == (3, 10, 7)
        assert torch.isfinite(out.actions).all() and out.actions.abs().max() <= 1.0
        for view, attention in policy.patch_attention(out).items():
            assert attention.shape[-1] == 16, view


@pytest.mark.parametrize("cache", [True, False])
def test_the_backbone_stays_frozen_while_the_learner_trains(cache):
    cfg = tiny_run_config("graft")
    cfg = dataclasses.replace(cfg, cache=dataclasses.replace(cfg.cache, enabled=cache))
    torch.manual_seed(0)
    policy = GraftPolicy(cfg.model, prefix=_prefix(cfg))
    policy.train()
    assert not policy.prefix.training and not policy.prefix.model.training
    assert not any(p.requires_grad for p in policy.prefix.parameters())
    rng = np.random.default_rng(0)
    buffers = ReplayBuffers.from_run_config(cfg)
    pc = cfg.model.prefix
    for i in range(2):
        buffers.add_demonstration(synthetic_episode(f"d{i}", 12, pc, rng, demonstration=True, proposal_every=3))
        buffers.add_online_episode(synthetic_episode(f"o{i}", 12, pc, rng, success=i == 0, intervention_steps=(2, 5)))
    learner = Learner(policy, buffers, cfg)
    before = {k: v.clone() for k, v in policy.prefix.state_dict().items()}
    trainable_before = policy.trainable_state_dict()
    for _ in range(2):
        stats = learner.step()
    assert np.isfinite(list(stats.metrics.values())).all()
    for name, value in policy.prefix.state_dict().items():
        assert torch.equal(value, before[name]), f"backbone weight {name} changed"
    assert all(p.grad is None for p in policy.prefix.parameters())
    assert any(not torch.equal(v, trainable_before[k]) for k, v in policy.trainable_state_dict().items())
    assert not any(k.startswith("prefix.") for k in policy.trainable_state_dict())


def test_a_transformers_folder_loads_offline(tmp_path):
    cfg = tiny_run_config("graft")
    prefix = _prefix(cfg)
    prefix.model.save_pretrained(tmp_path / "paligemma")
    pc = dataclasses.replace(cfg.model.prefix, backbone="paligemma", backbone_path=str(tmp_path / "paligemma"))
    loaded = build_prefix(pc)
    assert isinstance(loaded, PaliGemmaPrefix) and loaded.tokenizer is None
    grid = paligemma_prefix_config(dataclasses.replace(cfg.model.prefix, image_size=128), tmp_path / "paligemma")
    assert (grid.image_size, grid.patch_size) == (32, 8)
    obs = _obs(cfg, n=2)
    torch.testing.assert_close(loaded(obs).keys[1], prefix(obs).keys[1])
    policy = GraftPolicy(dataclasses.replace(cfg.model, prefix=pc))  # from the settings alone
    assert isinstance(policy.prefix, PaliGemmaPrefix) and policy.infer(obs).actions.shape == (2, 10, 7)


def test_a_policy_refuses_a_backbone_whose_patch_grid_is_not_the_configs():
    cfg = tiny_run_config("graft")
    other = dataclasses.replace(cfg.model, prefix=dataclasses.replace(cfg.model.prefix, patch_size=4))
    with pytest.raises(ValueError, match="patch tokens per view"):
        GraftPolicy(other, prefix=_prefix(cfg))


def test_embedded_is_the_default_and_paligemma_needs_a_folder():
    cfg = tiny_run_config("graft")
    assert type(build_prefix(cfg.model.prefix)).__name__ == "TinyVLMPrefix"
    with pytest.raises(ValueError, match="backbone_path"):
        build_prefix(dataclasses.replace(cfg.model.prefix, backbone="paligemma"))


def _write_pi0(path, model, extra=None, drop=(), root="model."):
    from safetensors.torch import save_file

    state = {to_pi0_key(canonical_key(k), root): v.clone() for k, v in model.state_dict().items()}
    for key in drop:
        state.pop(key)
    state[f"{root}{EXPERT_MARK}model.layers.0.self_attn.q_proj.weight"] = torch.zeros(64, 32)
    state[f"{root}state_proj.weight"] = torch.zeros(32, 8)
    state.update(extra or {})
    path.mkdir()
    save_file(state, str(path / "model.safetensors"))
    return state


@pytest.mark.parametrize("root", ["model.", ""])
def test_pi0_weights_map_the_prefix_and_nothing_else(tmp_path, root):
    cfg = tiny_run_config("graft")
    source = _prefix(cfg, seed=1)
    written = _write_pi0(tmp_path / "pi0", source.model, root=root)
    assert f"{root}paligemma_with_expert.paligemma.model.vision_tower.vision_model.post_layernorm.weight" in written
    # The architecture read off the weights' shapes is the one they came from.
    inferred = infer_paligemma_config(read_pi0_prefix_state(tmp_path / "pi0"), VISION_HEAD_DIM, TEXT_HEAD_DIM)
    loaded = PaliGemmaPrefix.from_pi0(tmp_path / "pi0", cfg.model.prefix, paligemma_config=inferred)
    for name, value in source.model.state_dict().items():
        torch.testing.assert_close(loaded.model.state_dict()[name], value, msg=name)
    obs = _obs(cfg, n=2)
    torch.testing.assert_close(loaded(obs).values[0], source(obs).values[0])
    assert not any(p.requires_grad for p in loaded.parameters())
    # and the policy builds on it; none of pi0's own expert or projections went anywhere
    policy = GraftPolicy(cfg.model, prefix=loaded)
    assert policy.infer(obs).actions.shape == (2, 10, 7)


def test_pi0_folder_is_found_by_the_backbone_setting(tmp_path):
    cfg = tiny_run_config("graft")
    source = _prefix(cfg, seed=2)
    _write_pi0(tmp_path / "pi0", source.model)
    inferred = infer_paligemma_config(read_pi0_prefix_state(tmp_path / "pi0"), VISION_HEAD_DIM, TEXT_HEAD_DIM)
    loaded = load_backbone(tmp_path / "pi0", cfg.model.prefix, paligemma_config=inferred)
    assert isinstance(loaded, PaliGemmaPrefix) and loaded.num_layers == 2
    pc = paligemma_prefix_config(dataclasses.replace(cfg.model.prefix, image_size=128, patch_size=16), tmp_path / "pi0")
    assert (pc.backbone, pc.backbone_path, pc.image_size, pc.patch_size) == ("paligemma", str(tmp_path / "pi0"), 32, 8)


def test_mismatched_or_missing_pi0_weights_are_refused_by_name(tmp_path):
    cfg = tiny_run_config("graft")
    model = _prefix(cfg).model
    config = tiny_paligemma_config()
    q_key = "model.language_model.layers.1.self_attn.q_proj.weight"
    bad = {to_pi0_key(canonical_key(q_key)): torch.zeros(8, 48)}
    _write_pi0(tmp_path / "shape", model, extra=bad)
    with pytest.raises(
        Pi0WeightsError, match=r"1 with mismatched shapes: language_model\.layers\.1\.self_attn\.q_proj"
    ):
        PaliGemmaPrefix.from_pi0(tmp_path / "shape", cfg.model.prefix, paligemma_config=config)
    missing_key = to_pi0_key("vision_tower.post_layernorm.bias")
    _write_pi0(tmp_path / "missing", model, drop=[missing_key])
    with pytest.raises(Pi0WeightsError, match=r"1 missing: vision_tower\.post_layernorm\.bias"):
        PaliGemmaPrefix.from_pi0(tmp_path / "missing", cfg.model.prefix, paligemma_config=config)
    extra = {to_pi0_key("language_model.layers.7.mlp.up_proj.weight"): torch.zeros(96, 48)}
    _write_pi0(tmp_path / "extra", model, extra=extra)
    with pytest.raises(Pi0WeightsError, match=r"1 unexpected: language_model\.layers\.7\.mlp\.up_proj"):
        PaliGemmaPrefix.from_pi0(tmp_path / "extra", cfg.model.prefix, paligemma_config=config)
    (tmp_path / "other").mkdir()
    from safetensors.torch import save_file

    save_file({"encoder.weight": torch.zeros(2)}, str(tmp_path / "other" / "model.safetensors"))
    with pytest.raises(Pi0WeightsError, match="not a pi0 checkpoint"):
        PaliGemmaPrefix.from_pi0(tmp_path / "other", cfg.model.prefix, paligemma_config=config)


def test_old_transformers_spellings_map_to_the_same_keys():
    old = "model.paligemma_with_expert.paligemma.language_model.model.layers.3.mlp.down_proj.weight"
    new = "paligemma_with_expert.paligemma.model.language_model.layers.3.mlp.down_proj.weight"
    assert canonical_key(old) == canonical_key(new) == "language_model.layers.3.mlp.down_proj.weight"
    vision = "model.paligemma_with_expert.paligemma.vision_tower.vision_model.encoder.layers.0.mlp.fc1.weight"
    assert canonical_key(vision) == "vision_tower.encoder.layers.0.mlp.fc1.weight"
    assert canonical_key("model.paligemma_with_expert.paligemma.language_model.lm_head.weight") == "lm_head.weight"


def test_registered_instructions_go_through_the_tokenizer():
    cfg = tiny_run_config("graft")
    prefix = _prefix(cfg)

    class WordTokenizer:  # stands in for Gemma's: ids the hashed tokenizer never gives
        def __call__(self, text, add_special_tokens=True):
            return {"input_ids": [2] + [100 + len(w) for w in text.split()] + [108]}

    obs = _obs(cfg, n=2, instruction="open the dish")
    plain = prefix(obs)
    prefix.tokenizer = WordTokenizer()
    prefix.register_instructions(["open the dish"])
    ids, mask = prefix.text_ids(obs.text_tokens, obs.text_mask)
    assert ids[0, :5].tolist() == [2, 104, 103, 104, 108] and mask.sum(1).tolist() == [5, 5]
    assert not torch.allclose(prefix(obs).context, plain.context)
    other = _obs(cfg, n=1, instruction="close the lid")  # not registered: hashed ids, clipped
    ids, _ = prefix.text_ids(other.text_tokens, other.text_mask)
    assert int(ids.max()) < 299


def test_pi0_sized_weights_read_as_pi0s_architecture_and_fit_the_contract():
    """The shapes of pi0's PaliGemma 3B (SigLIP So400m/14 at 224 px, Gemma 2B), as meta tensors: no memory."""
    with torch.device("meta"):
        reference = transformers.PaliGemmaForConditionalGeneration(
            infer_paligemma_config(
                {
                    "vision_tower.embeddings.patch_embedding.weight": torch.empty(1152, 3, 14, 14),
                    "vision_tower.embeddings.position_embedding.weight": torch.empty(256, 1152),
                    **{f"vision_tower.encoder.layers.{i}.mlp.fc1.weight": torch.empty(4304, 1152) for i in range(27)},
                    "language_model.embed_tokens.weight": torch.empty(257152, 2048),
                    **{f"language_model.layers.{i}.mlp.gate_proj.weight": torch.empty(16384, 2048) for i in range(18)},
                    "language_model.layers.0.self_attn.q_proj.weight": torch.empty(2048, 2048),
                    "language_model.layers.0.self_attn.k_proj.weight": torch.empty(256, 2048),
                }
            )
        )
        state = {canonical_key(k): v for k, v in reference.state_dict().items()}
        model = transformers.PaliGemmaForConditionalGeneration(infer_paligemma_config(state))
    assert sum(v.numel() for k, v in state.items() if not k.startswith("lm_head.")) > 2.9e9
    written = {to_pi0_key(k) for k in state}
    for key in (
        "model.paligemma_with_expert.paligemma.model.vision_tower.vision_model.encoder.layers.26.self_attn.v_proj.weight",
        "model.paligemma_with_expert.paligemma.model.language_model.layers.17.mlp.down_proj.weight",
        "model.paligemma_with_expert.paligemma.model.multi_modal_projector.linear.weight",
        "model.paligemma_with_expert.paligemma.lm_head.weight",
    ):
        assert key in written, key
    assert {canonical_key(k): tuple(v.shape) for k, v in model.state_dict().items()} == {
        k: tuple(v.shape) for k, v in state.items()
    }
    cfg = tiny_run_config("graft")
    pc = dataclasses.replace(cfg.model.prefix, image_size=224, patch_size=14)
    prefix = PaliGemmaPrefix(model, pc)
    assert (prefix.width, prefix.num_layers, prefix.num_kv_heads, prefix.head_dim) == (2048, 18, 1, 256)
    assert prefix.view_token_slices == {"side": slice(0, 256), "wrist": slice(256, 512)}
    # The trainable pathway sized for it: one expert layer per Gemma layer, attending with Gemma's head size.
    policy = GraftPolicy(dataclasses.replace(cfg.model, prefix=pc), prefix=prefix)
    layers = policy.head.expert.layers
    assert len(layers) == 18 and layers[0].kv.out_features == 2 * 1 * 256
    assert policy.anchors.q.in_features == 2048


def test_task_instructions_reach_a_backbone_with_a_tokenizer_only():
    from graft_core.model.prefix import register_task_instructions

    cfg = tiny_run_config("graft")
    prefix = _prefix(cfg)
    register_task_instructions(prefix, ["open the dish"])  # no tokenizer: nothing to register, no error
    assert prefix._instructions == {}

    class WordTokenizer:
        def __call__(self, text, add_special_tokens=True):
            return {"input_ids": [2] + [100 + len(w) for w in text.split()] + [108]}

    prefix.tokenizer = WordTokenizer()
    register_task_instructions(prefix, ["open the dish", "open the dish", "close the lid"])
    assert sorted(prefix._instructions.values()) == [[2, 104, 103, 104, 108], [2, 105, 103, 103, 108]]
