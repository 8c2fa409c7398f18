"""The learner and actor benchmarks on a PaliGemma prefix: named shapes with random weights, the rows and
speed-ups they print, and bad choices refused before anything is built."""

from __future__ import annotations

import json

import pytest

pytest.importorskip("transformers")

import torch  # noqa: E402

from console.bench.backbone import BackboneChoice  # noqa: E402
from console.cli import main  # noqa: E402
from graft_core.config import method_config  # noqa: E402
from graft_core.model.paligemma_presets import PRESETS, paligemma_config, sized_model_config  # noqa: E402


@pytest.mark.slow  # about 25 s: six learner configurations timed on a PaliGemma prefix
def test_bench_learner_times_every_row_on_a_paligemma_prefix(tmp_path, capsys):
    out = tmp_path / "learner.json"
    # One torch thread, as in test_bench_learner: two spin against each other on a busy two-core machine.
    args = "bench learner --backbone paligemma --config tiny --steps 2 --batch-size 4 --threads 1".split()
    assert main([*args, "--online-windows", "20", "--demos", "1", "--demo-length", "10", "--out", str(out)]) == 0
    text = capsys.readouterr().out
    assert "paligemma tiny prefix on cpu" in text and "pi0 by FLOP count 55x" in text
    result = json.loads(out.read_text())
    assert result["backbone"] == "paligemma tiny" and result["replay"]["online_windows"] == 20
    rows = {(r["method"], r["cache"]): r for r in result["rows"]}
    assert set(rows) == {(m, c) for m in ("rl-fm", "rl-cp") for c in ("off", "on", "resident")}
    assert rows[("rl-cp", "on")]["steady_hit_rate"] == 1.0  # the whole (small) replay was cached first
    assert all(r["steady_steps_per_s"] > 0 for r in rows.values())
    assert "targets" not in result  # the throughput targets are the embedded prefix's


@pytest.mark.slow  # 5.7 s of the fast tier's minute
def test_bench_actor_times_chunks_on_a_paligemma_prefix(tmp_path, capsys):
    out = tmp_path / "actor.json"
    assert (
        main(["bench", "actor", "--backbone", "paligemma", "--config", "tiny", "--repeats", "2", "--out", str(out)])
        == 0
    )
    result = json.loads(out.read_text())
    assert result["backbone"] == "paligemma tiny"
    assert [r["method"] for r in result["rows"]] == ["rl-fm", "rl-cp", "graft"]
    assert all(r[k] > 0 for r in result["rows"] for k in ("prefix_ms", "head_ms", "chunk_ms"))  # timed, not judged
    assert [r["steps_k"] for r in result["rows"]] == [10, 1, 1]  # flow head K = 10, consistency one step


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["--backbone", "paligemma"], "needs one of --config NAME"),
        (["--backbone", "paligemma", "--config", "pi7"], "unknown PaliGemma config 'pi7'"),
        (["--config", "tiny"], "add --backbone paligemma"),
        (["--backbone", "paligemma", "--config", "tiny", "--backbone-path", "x"], "needs one of"),
    ],
)
def test_a_bad_backbone_choice_is_refused_by_name(argv, message):
    for command in ("learner", "actor"):
        with pytest.raises(SystemExit, match=message):
            main(["bench", command, *argv])


@pytest.mark.slow  # 1.9 s of the fast tier's minute
def test_pi0_presets_have_pi0s_shapes():
    """pi0: SigLIP So400m/14 at 224 px and Gemma 2B (2.9 B parameters, on the meta device: no memory);
    pi0-slim: the same widths and heads at a ninth of the depth, with pi0's action expert widths."""
    import transformers

    sizes = {}
    for name in ("pi0", "pi0-slim"):
        with torch.device("meta"):
            model = transformers.PaliGemmaForConditionalGeneration(paligemma_config(PRESETS[name]))
        sizes[name] = sum(p.numel() for p in model.parameters())
        text = model.config.text_config
        assert (text.hidden_size, text.num_attention_heads, text.num_key_value_heads, text.head_dim) == (
            2048,
            8,
            1,
            256,
        )
        assert model.config.vision_config.hidden_size == 1152
    assert 2.8e9 < sizes["pi0"] < 3.0e9 and 0.2e9 < sizes["pi0-slim"] < 0.35e9
    assert (PRESETS["pi0-slim"].vision_layers, PRESETS["pi0-slim"].text_layers) == (3, 2)
    sized = sized_model_config(method_config("graft").model, PRESETS["pi0-slim"])
    assert (sized.expert.width, sized.expert.mlp_width, sized.expert.num_heads) == (1024, 4096, 8)
    assert sized.prefix.patches_per_view == 64 and sized.prefix.backbone == "paligemma"


def test_the_embedded_choice_builds_the_same_policy_as_before():
    cfg = method_config("rl-cp").model
    policy, same = BackboneChoice().policy(cfg, seed=3)
    torch.manual_seed(3)
    from graft_core.model.policy import GraftPolicy

    reference = GraftPolicy(cfg)
    assert same is cfg
    assert all(
        torch.equal(a, b) for a, b in zip(policy.state_dict().values(), reference.state_dict().values(), strict=True)
    )
