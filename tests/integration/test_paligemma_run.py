"""A prior pretrained on a PaliGemma backbone, through the product's commands: pretrain, train with learner
updates, the trained policy and its export. The backbone is a tiny random PaliGemma of the real classes,
written in the transformers layout by the test; its weights stay in their folder, never in a checkpoint."""

from __future__ import annotations

import json
import shutil

import pytest

transformers = pytest.importorskip("transformers")

import numpy as np  # noqa: E402
import torch  # noqa: E402
from safetensors import safe_open  # noqa: E402

from console.cli import main  # noqa: E402
from console.run.training import trained_policy  # noqa: E402
from graft_core.checkpoint import CheckpointError, load_prior, policy_from_prior  # noqa: E402
from graft_core.config import ModelConfig  # noqa: E402
from graft_core.deploy import export_policy, load_policy  # noqa: E402
from graft_core.model.obs import batch_from_observations  # noqa: E402
from graft_core.model.paligemma_presets import random_backbone  # noqa: E402
from graft_core.synthetic import synthetic_episode  # noqa: E402

pytestmark = pytest.mark.slow


def _keys(folder) -> list[str]:
    with safe_open(str(folder / "model.safetensors"), framework="pt") as handle:
        return list(handle.keys())


def _same_backbone(policy, backbone) -> bool:
    """The policy's prefix holds exactly the backbone's weights."""
    mine, theirs = policy.prefix.state_dict(), backbone.state_dict()
    return mine.keys() == theirs.keys() and all(torch.equal(mine[k], theirs[k]) for k in mine)


@pytest.fixture(scope="module")
def paligemma_prior(tmp_path_factory):
    root = tmp_path_factory.mktemp("paligemma")
    backbone, _ = random_backbone("tiny", ModelConfig(), seed=5)
    backbone.model.save_pretrained(root / "backbone")
    argv = ["pretrain", "--out", str(root / "pretrain"), "--backbone", "paligemma", "--backbone-path"]
    argv += [str(root / "backbone"), "--tasks", "petri_dish_delid", "--demos-per-task", "1", "--steps", "2"]
    assert main([*argv, "--batch-size", "4", "--checkpoint-every", "1"]) == 0
    return root, root / "pretrain" / "prior", backbone


def test_the_prior_stores_everything_but_the_backbone_and_loads_it_from_its_folder(paligemma_prior):
    root, prior_dir, backbone = paligemma_prior
    config = json.loads((prior_dir / "config.json").read_text())
    assert config["model"]["prefix"]["backbone"] == "paligemma"
    assert (config["model"]["prefix"]["image_size"], config["model"]["prefix"]["patch_size"]) == (32, 8)
    keys = _keys(prior_dir)
    assert keys and not [k for k in keys if k.startswith("prefix.")]
    assert any(k.startswith("consistency_head.") for k in keys) and any(k.startswith("anchors.") for k in keys)
    policy = policy_from_prior(prior_dir, "graft")
    assert _same_backbone(policy, backbone) and not any(p.requires_grad for p in policy.prefix.parameters())
    # The backbone moved: the prior finds it where it is told, and names the old folder when not told.
    shutil.copytree(root / "backbone", root / "moved")
    shutil.rmtree(root / "backbone")
    try:
        with pytest.raises((FileNotFoundError, OSError)):
            policy_from_prior(prior_dir, "rl-cp")
        moved = policy_from_prior(prior_dir, "rl-cp", backbone_path=root / "moved")
        assert _same_backbone(moved, backbone)
        assert load_prior(prior_dir, backbone_path=root / "moved").prefix.model.config.vision_config.patch_size == 8
    finally:
        shutil.copytree(root / "moved", root / "backbone")


def test_an_embedded_prior_refuses_a_backbone_path(tmp_path):
    with pytest.raises(ValueError, match="embedded one"):
        policy_from_prior(backbone_path=tmp_path)


def test_a_run_on_the_paligemma_prior_learns_and_its_policy_exports_without_the_backbone(paligemma_prior, tmp_path):
    root, prior_dir, backbone = paligemma_prior
    run_dir = tmp_path / "run"
    argv = ["train", "--prior", str(prior_dir), "--backbone", "paligemma", "--task", "petri_dish_delid"]
    argv += [
        "--recipe",
        "paper",
        "--num-demos",
        "1",
        "--budget-steps",
        "1200",
        "--updates-per-step",
        "0.05",
        "--run-dir",
        str(run_dir),
    ]
    assert main(argv) == 0
    policy, spec, iteration = trained_policy(run_dir)
    assert iteration > 0 and spec.backbone_path == "" and spec.device == "cpu"
    assert _same_backbone(policy, backbone)  # the learner never touched it
    reference = policy_from_prior(prior_dir, "graft")
    moved = [k for k, v in policy.trainable_state_dict().items() if not torch.equal(v, reference.state_dict()[k])]
    assert moved, "no trainable weight changed in the run"
    export_policy(policy, tmp_path / "export")
    assert not [k for k in _keys(tmp_path / "export") if k.startswith("prefix.")]
    deployed = load_policy(tmp_path / "export")
    episode = synthetic_episode("probe", 1, deployed.cfg.prefix, np.random.default_rng(0))
    obs = batch_from_observations(episode.observations[:1], deployed.cfg.prefix)
    torch.manual_seed(0)
    a = deployed.eval().infer(obs).actions
    torch.manual_seed(0)
    b = policy.eval().infer(obs).actions
    assert torch.allclose(a, b)


def test_a_checkpoint_missing_a_trained_weight_is_still_refused(paligemma_prior, tmp_path):
    _, prior_dir, _ = paligemma_prior
    from safetensors.torch import load_file, save_file

    state = load_file(str(prior_dir / "model.safetensors"))
    shutil.copytree(prior_dir, tmp_path / "broken")
    save_file(
        {k: v for k, v in state.items() if not k.startswith("anchors.")}, str(tmp_path / "broken" / "model.safetensors")
    )
    with pytest.raises(CheckpointError, match="missing"):
        policy_from_prior(tmp_path / "broken", "graft")
