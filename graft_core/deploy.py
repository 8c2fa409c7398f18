"""The deployable policy: frozen prefix, anchors and action head, with nothing of training beside it.

This is the paper's deployment boundary: no critics, no proposal masks or generators, no grounding
losses. An exported folder is a checkpoint of kind "policy" (safetensors + config.json).
"""

from __future__ import annotations

from pathlib import Path

from graft_core.checkpoint import (
    WEIGHTS_FILE,
    load_state_checked,
    read_checkpoint,
    save_checkpoint,
    stored_state,
    with_backbone_path,
)
from graft_core.model.policy import GraftPolicy

POLICY_KIND = "policy"


TRAINING_ONLY_SECTIONS = ("critic",)  # model config sections the deployed policy has no use for


def export_policy(policy: GraftPolicy, out_dir: str | Path, meta: dict | None = None) -> Path:
    """Write the policy's full weights (the prefix included, unless it is an external backbone, which stays
    in its folder) and config to `out_dir`; the config leaves out the critics' section. A loaded policy's
    `cfg.critic` is then the default, which no policy reads: a learner is built from a run's prior and
    settings, never from a deployed folder."""
    return save_checkpoint(
        out_dir, stored_state(policy), policy.cfg, POLICY_KIND, meta, drop_model_sections=TRAINING_ONLY_SECTIONS
    )


def load_policy(directory: str | Path, backbone_path: str | Path | None = None) -> GraftPolicy:
    """A deployed policy folder back into a GraftPolicy (eval mode); an external backbone from its folder,
    or from `backbone_path`."""
    state, cfg, _ = read_checkpoint(directory, kind=POLICY_KIND)
    policy = GraftPolicy(with_backbone_path(cfg, backbone_path))
    load_state_checked(policy, state, Path(directory) / WEIGHTS_FILE)
    return policy.eval()
