"""Named learning recipes: which settings of LearnerConfig, ReplayConfig and CriticConfig a run uses.

Every setting keeps its one definition (and the paper's value as its default) in graft_core/config.py; a
recipe only names values for some of them. `paper` names none: Algorithm 1 with eq. (actor_objective) as
written (0.5 BC + 1 (-Q), twin critics, minimum over both in the target, Polyak 0.005, two critic updates
per actor update). `stable` is the field's established practice for holding a pretrained policy in place
while young critics learn (docs/adaptation.md, "The recipe study"):

- a critic warm-up before any actor update (ConRFT's offline stage): the first `critic_warmup` iterations
  (100: a fifth of the ~500 iterations a 9,000-step cell gives the learner on a two-core CPU) train the
  critics alone, on the demonstrations and the first online windows;
- targets that learn the return's scale at once: y = max(TD target, the window's Monte-Carlo
  return-to-go) (Cal-QL's lower bound), with returns that measure autonomous success (a takeover ends
  the attempt);
- an ensemble of ten LayerNorm critics with the target's minimum over a random pair (RLPD), three critic
  updates per actor update, critics that read the view tokens (where the objects are; the pooled context
  places the dish to 8 mm only);
- an actor update that cannot leave the data: the Q term's pull on each chunk capped at half the batch's
  BC pull, no Q gradient through the wrist's rotations (which the replay cannot tell the critics about),
  a learning rate of 1e-4 reached by a linear warm-up, and L_BC on the demonstrations, the person's
  windows and the policy's own autonomous successes, not its stalls, with the recorded demonstrations a
  fixed half of the demonstration rows;
- a gate: the Q term starts only once the critics rank held-out windows (every tenth online episode,
  never sampled; measured every 10 iterations) by their return (Pearson correlation >= 0.5 and AUC for
  the successful windows >= 0.75), and then stays on.

`apply_recipe(cfg, name)` returns `cfg` with the recipe's values (and every setting another recipe names
back at its default), with `cfg.recipe` set to the name, so a run's config always records its recipe.
"""

from __future__ import annotations

import dataclasses

from graft_core.config import CriticConfig, LearnerConfig, ReplayConfig, RunConfig

# Sections a recipe may name and the dataclass that defines each of their settings.
SECTIONS: dict[str, type] = {"learner": LearnerConfig, "replay": ReplayConfig, "critic": CriticConfig}

RECIPES: dict[str, dict[str, dict[str, object]]] = {
    "paper": {},
    "stable": {
        "learner": {
            "critic_warmup": 100,
            "critic_updates": 3,
            "critic_input": "view_tokens",
            "target_mc_floor": True,
            "q_cap": 0.5,
            "q_through_rotation": False,
            "actor_lr": 1e-4,
            "actor_lr_warmup": 50,
            "bc_source": "demo",
            "q_gate_period": 10,
        },
        "replay": {
            "takeover_ends_attempt": True,
            "demo_windows": "human_start",
            "successes_to_demo": True,
            "recorded_demo_share": 0.5,
            "holdout_every": 10,
        },
        "critic": {"num_critics": 10, "target_subset": 2},
    },
}

DEFAULT_RECIPE = "stable"  # what the console and `graft train` start a run with


def _check_name(name: str) -> None:
    if name not in RECIPES:
        raise ValueError(f"unknown recipe {name!r}; choose one of {', '.join(RECIPES)}")


def _named_keys() -> dict[str, set[str]]:
    """Every setting some recipe names, per section."""
    keys: dict[str, set[str]] = {section: set() for section in SECTIONS}
    for recipe in RECIPES.values():
        for section, values in recipe.items():
            keys[section].update(values)
    return keys


def recipe_settings(name: str) -> dict[str, dict[str, object]]:
    """The full value of every setting some recipe names, under recipe `name`: its own value, else the
    setting's default (the paper's). {section: {key: value}}, sections as in SECTIONS."""
    _check_name(name)
    own = RECIPES[name]
    out: dict[str, dict[str, object]] = {}
    for section, keys in _named_keys().items():
        defaults = SECTIONS[section]()
        out[section] = {k: own.get(section, {}).get(k, getattr(defaults, k)) for k in sorted(keys)}
    return out


def apply_recipe(cfg: RunConfig, name: str) -> RunConfig:
    """`cfg` with recipe `name`'s settings (see `recipe_settings`) and `recipe` = name; the model, grounding
    and cache settings and every setting no recipe names are left as they are."""
    settings = recipe_settings(name)
    learner = dataclasses.replace(cfg.learner, **settings["learner"])
    replay = dataclasses.replace(cfg.replay, **settings["replay"])
    critic = dataclasses.replace(cfg.model.critic, **settings["critic"])
    model = dataclasses.replace(cfg.model, critic=critic)
    return dataclasses.replace(cfg, recipe=name, learner=learner, replay=replay, model=model)


def recipe_deviations(cfg: RunConfig) -> list[str]:
    """ "section.key" of every recipe-named setting where `cfg` differs from its own recipe `cfg.recipe`
    (a run's --set overrides on top of its recipe, for instance); empty when it is the recipe exactly."""
    settings = recipe_settings(cfg.recipe)
    current = {"learner": cfg.learner, "replay": cfg.replay, "critic": cfg.model.critic}
    return [
        f"{section}.{key}"
        for section, values in settings.items()
        for key, value in values.items()
        if getattr(current[section], key) != value
    ]
