"""pi0's action expert in this project's expert: a Gemma-style expert layer computes what transformers'
GemmaDecoderLayer computes on the same weights (prefix keys and values cached before the suffix), and a pi0
checkpoint's expert weights load into it by name, or are refused naming what does not fit."""

from __future__ import annotations

import pytest
import torch
from torch import nn

from graft_core.config import ExpertConfig
from graft_core.model.action_expert import ExpertLayer
from graft_core.model.layers import RMSNorm
from graft_core.model.pi0_weights import (
    EXPERT_MARK,
    Pi0WeightsError,
    load_pi0_expert_into,
    pi0_expert_sizes,
    read_pi0_expert_state,
)

transformers = pytest.importorskip("transformers")

WIDTH, HEADS, KV_HEADS, HEAD_DIM, MLP_WIDTH = 32, 4, 1, 8, 64


def _gemma_layer(seed: int = 0):
    from transformers import GemmaConfig
    from transformers.models.gemma.modeling_gemma import GemmaDecoderLayer, GemmaRotaryEmbedding

    config = GemmaConfig(
        hidden_size=WIDTH,
        intermediate_size=MLP_WIDTH,
        num_attention_heads=HEADS,
        num_key_value_heads=KV_HEADS,
        head_dim=HEAD_DIM,
        num_hidden_layers=1,
        hidden_activation="gelu_pytorch_tanh",
        vocab_size=16,
    )
    config._attn_implementation = "eager"
    torch.manual_seed(seed)
    layer = GemmaDecoderLayer(config, layer_idx=0).eval()
    with torch.no_grad():
        for p in layer.parameters():  # Gemma's norms start at 0 (a scale of 1): give every weight a value
            p.normal_(0.0, 0.2)
    return config, layer, GemmaRotaryEmbedding(config)


class _Expert(nn.Module):
    """The part of ActionExpert that pi0's weights fill: its layers and final norm."""

    def __init__(self, layers: int, style: str = "gemma") -> None:
        super().__init__()
        cfg = ExpertConfig(width=WIDTH, num_heads=HEADS, mlp_width=MLP_WIDTH, layer_style=style)
        self.layers = nn.ModuleList(ExpertLayer(cfg, KV_HEADS, HEAD_DIM) for _ in range(layers))
        self.final_norm = RMSNorm(WIDTH, gemma=style == "gemma")


def _pi0_state(layers: dict[int, nn.Module], norm: torch.Tensor) -> dict[str, torch.Tensor]:
    """A pi0 checkpoint's expert weights (LeRobot spelling) from Gemma decoder layers."""
    state = {
        f"model.{EXPERT_MARK}model.layers.{i}.{k}": v.clone()
        for i, m in layers.items()
        for k, v in m.state_dict().items()
    }
    state[f"model.{EXPERT_MARK}model.norm.weight"] = norm.clone()
    state[f"model.{EXPERT_MARK}lm_head.weight"] = torch.zeros(16, WIDTH)  # pi0's, never read
    state["model.action_in_proj.weight"] = torch.zeros(WIDTH, 32)  # pi0's projections: left out
    return state


def _write(path, state):
    from safetensors.torch import save_file

    path.mkdir()
    save_file(state, str(path / "model.safetensors"))
    return path


def test_a_gemma_style_expert_layer_is_gemmas_decoder_layer_attending_to_cached_prefix_keys(tmp_path):
    config, gemma, rope = _gemma_layer()
    expert = _Expert(layers=1)
    folder = _write(tmp_path / "pi0", _pi0_state({0: gemma}, torch.randn(WIDTH)))
    assert load_pi0_expert_into(expert, read_pi0_expert_state(folder)) == 1 + 8  # 8 weights a layer, the norm

    b, t, s = 2, 5, 4  # prefix tokens (keys already rotated for positions 0..T-1), suffix tokens
    torch.manual_seed(1)
    prefix_k, prefix_v = torch.randn(b, KV_HEADS, t, HEAD_DIM), torch.randn(b, KV_HEADS, t, HEAD_DIM)
    x = torch.randn(b, s, WIDTH)
    positions = t + torch.arange(s).expand(b, s)  # (B, S): after the prefix, as pi0 numbers them
    with torch.no_grad():
        ours, _ = expert.layers[0](x, prefix_k, prefix_v, torch.ones(b, t + s, dtype=torch.bool), positions=positions)
        cache = transformers.DynamicCache(config=config)
        cache.update(prefix_k, prefix_v, 0)
        full = torch.zeros(b, 1, s, t + s)  # every key attendable: the suffix attends fully, as in pi0
        theirs = gemma(
            x, attention_mask=full, position_ids=positions, cache=cache, position_embeddings=rope(x, positions)
        )
    theirs = theirs[0] if isinstance(theirs, tuple) else theirs
    torch.testing.assert_close(ours, theirs, atol=1e-5, rtol=1e-5)


def test_pi0_expert_weights_fill_every_layer_or_are_refused_by_name(tmp_path):
    _, first, _ = _gemma_layer(seed=1)
    _, second, _ = _gemma_layer(seed=2)
    norm = torch.randn(WIDTH)
    state = _pi0_state({0: first, 1: second}, norm)
    stored = read_pi0_expert_state(_write(tmp_path / "pi0", state))
    assert pi0_expert_sizes(stored, head_dim=HEAD_DIM) == {"width": WIDTH, "mlp_width": MLP_WIDTH, "num_heads": HEADS}
    expert = _Expert(layers=2)
    load_pi0_expert_into(expert, stored)
    for i, gemma in enumerate((first, second)):
        g, ours = gemma.state_dict(), expert.layers[i].state_dict()
        assert torch.equal(ours["q.weight"], g["self_attn.q_proj.weight"])
        assert torch.equal(ours["kv.weight"], torch.cat([g["self_attn.k_proj.weight"], g["self_attn.v_proj.weight"]]))
        assert torch.equal(ours["mlp.gate.weight"], g["mlp.gate_proj.weight"])
        assert torch.equal(ours["norm_mlp.weight"], g["post_attention_layernorm.weight"])
    assert torch.equal(expert.final_norm.weight, norm)

    with pytest.raises(Pi0WeightsError, match=r"missing: layers\.2\.input_layernorm\.weight"):
        load_pi0_expert_into(_Expert(layers=3), stored)  # a deeper expert than pi0's
    with pytest.raises(Pi0WeightsError, match="layer_style 'gemma'"):
        load_pi0_expert_into(_Expert(layers=2, style="embedded"), stored)  # no gate to fill
    narrow = {k: v for k, v in state.items()}
    narrow[f"model.{EXPERT_MARK}model.layers.1.mlp.up_proj.weight"] = torch.zeros(MLP_WIDTH // 2, WIDTH)
    target = _Expert(layers=2)
    before = target.layers[0].q.weight.clone()
    with pytest.raises(Pi0WeightsError, match=r"mismatched shapes: layers\.1\.mlp\.up_proj\.weight"):
        load_pi0_expert_into(target, read_pi0_expert_state(_write(tmp_path / "narrow", narrow)))
    assert torch.equal(target.layers[0].q.weight, before)  # refused whole: not even layer 0 was copied
    _write(tmp_path / "none", {"model.paligemma_with_expert.paligemma.model.x.weight": torch.zeros(2)})
    with pytest.raises(Pi0WeightsError, match="no pi0 action expert"):
        read_pi0_expert_state(tmp_path / "none")
