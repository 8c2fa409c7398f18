"""Frozen configuration dataclasses for every module, and the four method presets.

Numbers taken from the paper are named once here, with the equation they come from.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Literal

VIEWS: tuple[str, ...] = ("side", "wrist")


@dataclass(frozen=True)
class PrefixConfig:
    """The frozen VLM prefix (pi0-shaped: image patches of both views + language tokens)."""

    image_size: int = 128  # input images are (image_size, image_size, 3)
    patch_size: int = 16  # P_v = (image_size / patch_size)^2 patches per view
    views: tuple[str, ...] = VIEWS
    width: int = 256  # d
    depth: int = 4  # L: prefix layers, one expert layer attends to each
    num_heads: int = 4
    num_kv_heads: int = 1  # multi-query attention, as Gemma (pi0's language model) uses
    mlp_width: int = 1024
    vocab_size: int = 1024  # hashed word vocabulary of the embedded tokenizer
    max_text_tokens: int = 16
    # "embedded": the small prefix above; "paligemma": a pretrained PaliGemma (or a pi0 checkpoint's) loaded
    # from the local folder `backbone_path` (docs/backbone.md); its sizes then replace the ones above.
    backbone: Literal["embedded", "paligemma"] = "embedded"
    backbone_path: str = ""

    @property
    def head_dim(self) -> int:
        return self.width // self.num_heads

    @property
    def patches_per_view(self) -> int:
        return (self.image_size // self.patch_size) ** 2

    @property
    def num_tokens(self) -> int:
        return len(self.views) * self.patches_per_view + self.max_text_tokens


@dataclass(frozen=True)
class AnchorConfig:
    """View-specialised visual anchors: eq. (anchor attention) and eq. (reweighting)."""

    enabled: bool = True
    num_anchors: int = 8  # N_v per view
    tau_a: float = 0.5  # cosine-attention temperature, eq. (anchor attention)
    temperature_g: float = 1.5  # T_g, eq. (reweighting)
    alpha_g: float = 0.1  # alpha_g, eq. (reweighting)
    beta_g: float = 0.04  # scale of the centered-tanh adapter before suffix fusion
    hidden: int = 256  # width of the reweighting MLP W_1


@dataclass(frozen=True)
class ExpertConfig:
    """Action expert (suffix transformer attending to the prefix K/V layer by layer) and its head."""

    head: Literal["consistency", "flow"] = "consistency"
    width: int = 128  # suffix token width; attention uses the prefix's head_dim
    num_heads: int = 4  # query heads (a multiple of the prefix's key/value heads)
    mlp_width: int = 512
    horizon: int = 10  # H
    action_dim: int = 7  # A
    state_dim: int = 8
    # Add the state and time embeddings to every action token too (off: only as their own tokens, as
    # pi0 offers the state; `graft bench fit` compares the two).
    fuse_conditioning: bool = True
    # Hide the TCP's planar position from the expert (zeroed after standardising), so where the gripper
    # is over the objects has to be read from the images (`graft bench fit` measures it).
    hide_tcp_xy: bool = False
    # Add a projection of the prefix's pooled context to the state token (and so to every action token):
    # a path from the images that needs no attention to be learnt first (`graft bench fit` measures it).
    fuse_context: bool = False
    # Soft-argmax keypoints per view (a spatial softmax over each view's patch tokens) whose expected
    # positions are added to the state token: a direct readout of where things are (0: none).
    keypoints: int = 0
    # The layers' form: "embedded" (RMSNorm, a plain GELU MLP, no positions in the suffix), or "gemma": pi0's
    # action expert exactly (Gemma's (1 + w) RMSNorm, its gated MLP, rotary positions continuing after the
    # prefix's tokens), so a pi0 checkpoint's expert weights load into it (`graft pretrain --expert-from-pi0`).
    layer_style: Literal["embedded", "gemma"] = "embedded"
    # Steps ahead at which pretraining's lookahead objective predicts the TCP's planar position.
    lookahead_steps: tuple[int, ...] = (10, 20, 30)
    flow_steps: int = 10  # K Euler steps of the flow-matching head
    # Consistency head (Karras/EDM parameterisation, improved consistency training).
    sigma_min: float = 0.002
    sigma_max: float = 80.0
    sigma_data: float = 0.5
    rho: float = 7.0
    cm_steps: int = 40  # discretisation N of the Karras schedule for consistency training
    cm_p_mean: float = -1.1  # lognormal proposal over noise levels (improved CT)
    cm_p_std: float = 2.0


@dataclass(frozen=True)
class CriticConfig:
    hidden: int = 256
    num_critics: int = 2  # twin Q
    polyak_tau: float = 0.005  # target update rate
    # Critics whose minimum makes the target, drawn at random for every critic update (RLPD / REDQ: an
    # ensemble of 10 with the minimum over a random pair); 0 or >= num_critics: the minimum over every critic,
    # eq. (critic_target).
    target_subset: int = 0


@dataclass(frozen=True)
class ModelConfig:
    prefix: PrefixConfig = field(default_factory=PrefixConfig)
    anchors: AnchorConfig = field(default_factory=AnchorConfig)
    expert: ExpertConfig = field(default_factory=ExpertConfig)
    critic: CriticConfig = field(default_factory=CriticConfig)


@dataclass(frozen=True)
class GroundingConfig:
    """Training-only region supervision: eq. (FreeDice) and eq. (grounding_loss)."""

    objective: Literal["none", "union", "freedice"] = "freedice"
    max_proposals: int = 4  # K
    tau_d: float = 0.1  # fixed FreeDice soft-min temperature tau_D (the paper fixes it, value unstated)
    lambda_anc: float = 0.25  # anchor-to-proposal term weight, eq. (FreeDice)
    m_dup: float = 0.90  # redundancy margin, eq. (grounding_loss)
    alpha: float = 0.4  # FreeDice weight, eq. (grounding_loss)
    beta: float = 0.5  # redundancy weight, eq. (grounding_loss)
    period: int = 10  # G: every G iterations an actor-only grounding update


@dataclass(frozen=True)
class ReplayConfig:
    horizon: int = 10  # H: window length
    gamma: float = 0.98  # discount per window, eq. (critic_target)
    min_online_windows: int = 100  # learning starts once online replay holds this many
    batch_size: int = 64  # half online, half demo
    takeover_ends_attempt: bool = False  # True: a takeover is a worthless terminal state for the policy's windows
    # Not the paper (False: a cut-off episode's last state is bootstrapped from): True, as HIL-SERL's robot
    # envs end an episode at its time limit, an episode cut off before it ended (the time limit or a reset)
    # ends its attempt in a worthless terminal state, so a stall to the time limit is worth nothing.
    truncation_ends_attempt: bool = False
    demo_windows: Literal["any_step", "human_start"] = "any_step"  # online windows the demo buffer also takes
    # Not the paper: every window of an autonomous success (no intervention) also enters the demo buffer,
    # so L_BC imitates the policy's own successes (self-imitation) beside the demonstrations.
    successes_to_demo: bool = False
    # Not the paper (0: the demo half is uniform over the demo buffer): this share of the demo half comes
    # from the recorded demonstrations alone, so a person's windows, which soon outnumber them, do not
    # crowd them out of L_BC.
    recorded_demo_share: float = 0.0
    # Not the paper (0: none): every N-th online episode enters neither buffer; its windows are a held-out
    # slice on which the learner measures how its critics rank windows (LearnerConfig.q_gate_period).
    holdout_every: int = 0


@dataclass(frozen=True)
class CacheConfig:
    enabled: bool = True
    storage_dtype: Literal["bfloat16", "float16", "float32"] = "bfloat16"
    budget_mb: float = 2048.0  # memory budget; least recently used frames are evicted beyond it
    frames: int | None = None  # capacity in frames when fewer than budget_mb holds (a run sizes it from its budget)


@dataclass(frozen=True)
class LearnerConfig:
    critic_updates: int = 2  # critic updates per iteration (Algorithm 1)
    actor_updates: int = 1
    lambda_bc: float = 0.5  # eq. (actor_objective)
    lambda_q: float = 1.0  # eq. (actor_objective)
    lambda_gen: float = 0.0  # the head's generative objective (consistency / flow matching); 0: eq. (actor_objective)
    q_warmup: int = 0  # iterations whose actor update is BC only, while the critics learn from the first data
    critic_action_noise: float = 0.0  # std of Gaussian noise added to every chunk the critics read
    bc_source: Literal["all", "demo"] = "all"  # rows L_BC clones: both buffers (eq. actor_objective) or demo only
    # Weight of a conservative (CQL) critic penalty; 0: eq. (critic_objective) alone. It samples
    # `conservative_samples` policy chunks and as many uniform random ones per state.
    conservative_alpha: float = 0.0
    conservative_samples: int = 4
    # What the critics read of the frozen prefix: its pooled context, or every view's patch tokens, each
    # projected to `critic_token_width` channels and kept in patch order (where things are survives).
    critic_input: Literal["context", "view_tokens"] = "context"
    critic_token_width: int = 8
    # False (not the paper): the actor's Q term gets no gradient through the chunk's rotation components
    # (3-5 of the 7), for experts that barely rotate, whose replay cannot tell the critics what a tilt does.
    q_through_rotation: bool = True
    # True (not the paper): the actor's Q term loses the part of dQ/da shared by the whole batch, keeping
    # only how the critics' preference differs from state to state. A fresh critic's action gradient is
    # nearly one direction everywhere (coherence about 0.9), which Adam turns into full-size steps.
    q_centred_gradient: bool = False
    actor_lr: float = 3e-4
    critic_lr: float = 3e-4
    grad_clip: float = 1.0
    publish_period: int = 20  # P: publish the trainable weights every P iterations
    # Not the paper (0: none): the first N iterations update the critics alone (offline, on the
    # demonstrations and the first online windows, as ConRFT's offline stage), the actor untouched.
    critic_warmup: int = 0
    # Not the paper: the critic target is max(y, G), G the window's Monte-Carlo return-to-go (Cal-QL's lower
    # bound used on the target), so young critics reach the return's scale from the first updates.
    target_mc_floor: bool = False
    # Not the paper (0: uncapped, eq. actor_objective): per row, the Q term's pull on the chunk
    # (lambda_q dQ/da) is scaled down to at most q_cap times the batch's mean BC pull (the norm of
    # 2 lambda_bc (pi(s) - a) over the rows L_BC clones), so the critics can re-rank chunks within the
    # policy's own error but never pull harder than imitation holds it.
    q_cap: float = 0.0
    # Not the paper (0: none): the actor's learning rate rises linearly from 0 over its first N updates
    # (counted from the end of the critic warm-up), so a fresh Adam does not start at full-size steps.
    actor_lr_warmup: int = 0
    # Not the paper (0: no gate): every N iterations the critics' Q of the held-out windows
    # (ReplayConfig.holdout_every; at most q_gate_windows of them, at least q_gate_min_windows and both
    # classes) is compared with their Monte-Carlo return: Pearson correlation and the AUC of Q for the
    # windows whose return is positive. The actor's Q term stays off until both reach their thresholds;
    # once open the gate stays open.
    q_gate_period: int = 0
    q_gate_min_corr: float = 0.5
    q_gate_min_auc: float = 0.75
    q_gate_windows: int = 256
    q_gate_min_windows: int = 64
    # Not the paper (False: every held-out window): the gate's figures read only the windows of the policy's
    # own attempts (no person's step inside), so telling a person's driving from the policy's, which a
    # critic can do from the state alone, does not open the gate: the actor's Q term acts on policy states.
    q_gate_policy_windows: bool = False


@dataclass(frozen=True)
class ActorConfig:
    # Not the paper (1: the policy's one sample): value-guided chunk selection, as V-GPS steers a generalist
    # policy with a learned Q-function. At each replanning the actor samples this many chunks from one prefix
    # pass and runs the one the run's critics value most, once the learner publishes them as ready (the Q
    # gate open and the critic warm-up over); before that, one sample as the paper's actor.
    candidates: int = 1


@dataclass(frozen=True)
class RunConfig:
    method: str = "graft"
    # The named set of learning settings the run was made with (graft_core/recipes.py): "paper" is the
    # dataclasses' defaults, eq. (actor_objective) as written; `recipes.apply_recipe` gives another.
    recipe: str = "paper"
    model: ModelConfig = field(default_factory=ModelConfig)
    grounding: GroundingConfig = field(default_factory=GroundingConfig)
    replay: ReplayConfig = field(default_factory=ReplayConfig)
    cache: CacheConfig = field(default_factory=CacheConfig)
    learner: LearnerConfig = field(default_factory=LearnerConfig)
    actor: ActorConfig = field(default_factory=ActorConfig)
    seed: int = 0


def _preset(method: str, head: str, anchors: bool, objective: str) -> RunConfig:
    base = RunConfig()
    model = dataclasses.replace(
        base.model,
        expert=dataclasses.replace(base.model.expert, head=head),
        anchors=dataclasses.replace(base.model.anchors, enabled=anchors),
    )
    grounding = dataclasses.replace(base.grounding, objective=objective)
    return dataclasses.replace(base, method=method, model=model, grounding=grounding)


# The paper's four methods (EXPERIMENTS, Baselines and controlled ablations).
METHODS: dict[str, RunConfig] = {
    "rl-fm": _preset("rl-fm", "flow", anchors=False, objective="none"),
    "rl-cp": _preset("rl-cp", "consistency", anchors=False, objective="none"),
    "graft-union": _preset("graft-union", "consistency", anchors=True, objective="union"),
    "graft": _preset("graft", "consistency", anchors=True, objective="freedice"),
}


def method_config(name: str) -> RunConfig:
    """The preset for a method name, with a clear error for an unknown one."""
    if name not in METHODS:
        raise ValueError(f"unknown method {name!r}; choose one of {', '.join(METHODS)}")
    return METHODS[name]
