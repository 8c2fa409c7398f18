"""Scripted experts, one per task, behind `make_expert(env)`."""

from __future__ import annotations

import gymnasium as gym

from sim.experts.base import ScriptedExpert


def make_expert(env: gym.Env, noise: float = 0.0, seed: int | None = None) -> ScriptedExpert:
    """The scripted expert of `env`'s task. `noise` is the relative std of Gaussian noise on its motions."""
    from sim.experts.centrifuge_tube_load import CentrifugeTubeLoadExpert
    from sim.experts.liquid_transfer import LiquidTransferExpert
    from sim.experts.petri_dish_delid import PetriDishDelidExpert
    from sim.experts.pipette_tip_attach import PipetteTipAttachExpert

    experts = {
        "petri_dish_delid": PetriDishDelidExpert,
        "centrifuge_tube_load": CentrifugeTubeLoadExpert,
        "liquid_transfer": LiquidTransferExpert,
        "pipette_tip_attach": PipetteTipAttachExpert,
    }
    task = env.unwrapped
    return experts[task.name](task, noise=noise, seed=seed)


__all__ = ["ScriptedExpert", "make_expert"]
