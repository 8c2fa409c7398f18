"""A tiny model configuration so learner and actor tests run in seconds."""

from __future__ import annotations

import dataclasses

from graft_core.config import RunConfig, method_config


def tiny_run_config(method: str = "graft", **replay_overrides) -> RunConfig:
    """The method's preset shrunk to 32 px images, 8 px patches, width 64, two layers."""
    base = method_config(method)
    model = base.model
    model = dataclasses.replace(
        model,
        prefix=dataclasses.replace(
            model.prefix,
            image_size=32,
            patch_size=8,
            width=64,
            depth=2,
            num_heads=2,
            mlp_width=128,
            max_text_tokens=8,
        ),
        expert=dataclasses.replace(model.expert, width=32, mlp_width=64, num_heads=2, cm_steps=10),
        anchors=dataclasses.replace(model.anchors, num_anchors=4, hidden=32),
        critic=dataclasses.replace(model.critic, hidden=32),
    )
    replay = dataclasses.replace(base.replay, batch_size=8, min_online_windows=10, **replay_overrides)
    learner = dataclasses.replace(base.learner, publish_period=2)
    grounding = dataclasses.replace(base.grounding, period=2)
    return dataclasses.replace(base, model=model, replay=replay, learner=learner, grounding=grounding)
