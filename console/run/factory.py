"""Builds one adaptation run (sim task + method + prior + demonstrations) for `graft train` and the console.

A run lives in a folder: `run.json` (the spec), `episodes/` (one MCAP log per episode), `metrics.jsonl`
and `checkpoints/`. Resuming rebuilds replay from the demonstrations and the run's own episode logs,
so nothing is lost or counted twice.
"""

from __future__ import annotations

import copy
import dataclasses
import functools
import json
import os
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch

import sim
from graft_core.checkpoint import DEFAULT_PRIOR_DIR, policy_from_prior, prior_identity
from graft_core.config import ModelConfig, RunConfig, method_config
from graft_core.episode_log import EpisodeLogError, list_episode_logs, load_episodes, read_episode
from graft_core.learner import Learner
from graft_core.model.critics import ChunkValue, make_critics
from graft_core.model.policy import GraftPolicy
from graft_core.model.prefix import register_task_instructions
from graft_core.overrides import apply_overrides
from graft_core.recipes import RECIPES, apply_recipe
from graft_core.replay.buffer import ReplayBuffers
from graft_core.runtime.actor import ChunkActor
from graft_core.runtime.interventions import FirstOf, Intervener, OverrideChannel, SimulatedHuman
from graft_core.runtime.learner_link import LearnerLink, restore_learner
from graft_core.runtime.learner_process import LearnerProcess, LearnerStart
from graft_core.runtime.learner_thread import LearnerThread
from graft_core.runtime.metrics import EpisodeOutcome, RunMetrics, read_metrics
from graft_core.runtime.runtime import AdaptationRuntime, RuntimeConfig
from graft_core.types import EpisodeRecord

# The task a run gets when none is named (`make console`'s first run, `graft train`): the Petri dish, the one
# task on which online adaptation has been measured to lift the shipped prior (docs/adaptation.md).
DEFAULT_TASK = "petri_dish_delid"


@dataclass(frozen=True)
class RunSpec:
    """What a run is: everything needed to build it again on resume."""

    task: str = DEFAULT_TASK
    method: str = "graft"
    # The RL recipe (graft_core.recipes). "paper" here so a run folder from before recipes resumes as what it
    # ran; new runs name theirs (graft train and the console default to "stable").
    recipe: str = "paper"
    seed: int = 0
    prior_dir: str = str(DEFAULT_PRIOR_DIR)
    demos_dir: str | None = None  # MCAP demonstrations; None: the run records its own under run_dir/demos
    num_demos: int = 10
    simulated_human: bool = True  # headless runs: the scripted expert steps in when recovery is unlikely
    updates_per_env_step: float | None = None  # the loop waits for the learner below this ratio (None: free)
    realtime_hz: float | None = None  # hold the control loop at this rate (the console's 10 Hz, the bench's sim speed)
    catch_up_s: float = 0.0  # lost time the loop may make up (the bench's sim clock); 0: each step a period apart
    learner_threads: int = 1
    # "process": the learner in a child process (runs); "thread": in a thread of this one (tests, probes),
    # where the control loop's Python starves it.
    learner: str = "process"
    overrides: dict = field(default_factory=dict)  # run-config tweaks, e.g. {"replay": {"batch_size": 32}}
    # Where the prior's pretrained backbone (PaliGemma, pi0) lives on this machine; "": where the prior says.
    backbone_path: str = ""
    device: str = "cpu"  # where the actor's and the learner's policies run ("cuda", "cuda:1")


@dataclass
class Run:
    spec: RunSpec
    run_dir: Path
    env: sim.LabTask  # the task itself (the runtime may step it through a wrapper: the console's LiveEnv)
    runtime: AdaptationRuntime
    person: Intervener  # the person's action source: a plain OverrideChannel headless, the console's Teleop
    human: SimulatedHuman | None
    config: RunConfig


PRIOR_FIXED = ("prefix", "anchors", "expert")  # model sections the prior's weights fix


def run_config_for(spec: RunSpec, prior_model: ModelConfig | None = None) -> RunConfig:
    """The run's config: its method's preset, its seed, its overrides at any depth (checked, naming a bad
    setting), on the prior's model when given (where only the critics, which the prior has not, may change)."""
    if spec.recipe not in RECIPES:
        raise ValueError(f"unknown recipe {spec.recipe!r}; expected one of {sorted(RECIPES)}")
    cfg = apply_recipe(dataclasses.replace(method_config(spec.method), seed=spec.seed), spec.recipe)
    fixed = [f"model.{k}" for k in spec.overrides.get("model", {}) if k in PRIOR_FIXED]
    if fixed:
        raise ValueError(f"{', '.join(fixed)} are the prior's architecture; set them when pretraining it")
    if prior_model is not None:  # the prior's architecture, the run's critics (which the prior has not)
        cfg = dataclasses.replace(cfg, model=dataclasses.replace(prior_model, critic=cfg.model.critic))
    return apply_overrides(cfg, spec.overrides)


def checked_device(device: str) -> str:
    """`device` if policies can run there: "cpu", or "cuda[:N]" where torch sees a CUDA device."""
    if device == "cpu" or (device.startswith("cuda") and torch.cuda.is_available()):
        return device
    raise ValueError(f"device {device!r}: torch sees no such device on this machine (cpu, or cuda[:N] with CUDA)")


def run_policy(spec: RunSpec, device: str | None = None) -> GraftPolicy:
    """The run's method's policy from its prior (an external backbone from `spec.backbone_path` when given),
    its task's instruction registered, on `device` (default: the run's)."""
    device = checked_device(device or spec.device)
    policy = policy_from_prior(spec.prior_dir, spec.method, spec.backbone_path or None).to(device)
    register_task_instructions(policy.prefix, [sim.TASKS[spec.task].instruction])
    return policy


def demonstrations(spec: RunSpec, run_dir: Path, image_size: int, patch_size: int) -> list:
    """The run's demonstration EpisodeRecords, recording them with the scripted expert if needed."""
    demos_dir = Path(spec.demos_dir) if spec.demos_dir else run_dir / "demos"
    records = task_demonstrations(demos_dir, spec.task)
    if len(records) < spec.num_demos:
        if spec.demos_dir:
            raise RuntimeError(
                f"{demos_dir} holds {len(records)} demonstrations of {spec.task}, the run needs {spec.num_demos}"
            )
        from console.run.demos import record_demos

        record_demos(
            spec.task, spec.num_demos, demos_dir, seed=10_000 + spec.seed, image_size=image_size, patch_size=patch_size
        )
        records = task_demonstrations(demos_dir, spec.task)
    return records[: spec.num_demos]


def task_demonstrations(demos_dir: Path, task: str) -> list[EpisodeRecord]:
    """The folder's demonstrations of `task`, in log order; a folder may hold other tasks' (or other
    episodes), which are skipped. An unreadable log is refused, naming the file, rather than skipped."""
    records, errors = [], []
    for path in list_episode_logs(demos_dir) if demos_dir.is_dir() else []:
        try:
            loaded = read_episode(path)
        except EpisodeLogError as e:
            errors.append(e)
            continue
        if loaded.record.is_demonstration and loaded.meta.get("task") == task:
            records.append(loaded.record)
    if errors:
        raise RuntimeError("unreadable demonstrations: " + "; ".join(str(e) for e in errors))
    return records


def replay_from_logs(spec: RunSpec, run_dir: Path, cfg: RunConfig, episodes: list[EpisodeRecord]) -> ReplayBuffers:
    """A run's replay rebuilt from its logs alone: its demonstrations, then `episodes` (its online
    episodes as read from the logs, in order) routed as the learner routed them."""
    buffers = ReplayBuffers.from_run_config(cfg)
    prefix = cfg.model.prefix
    for record in demonstrations(spec, run_dir, prefix.image_size, prefix.patch_size):
        buffers.add_demonstration(record)
    for record in episodes:
        buffers.add_online_episode(record)
    return buffers


LEARNER_CHECKPOINT = "checkpoints/learner.pt"
CACHE_MEMORY_SHARE = 0.4  # of the memory available when the learner starts, at most, for the prefix cache


def expected_frames(spec: RunSpec, budget_steps: int | None, demo_frames: int) -> int | None:
    """Replay frames a run will hold: its demonstrations' and one per env step plus one per episode (its
    first observation), with room for the episode that runs past the budget and for person-made episodes;
    the cache keeps a slot for each, so no frame's prefix runs twice."""
    if budget_steps is None:
        return None
    return demo_frames + int(budget_steps * 1.1) + 1_000


def sized_cache(cfg: RunConfig, frames: int | None) -> RunConfig:
    """The run's prefix cache sized to hold `frames` when the machine's memory allows (else the LRU budget
    evicts beyond what it does hold)."""
    if frames is None or not cfg.cache.enabled:
        return cfg
    available_mb = os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE") / 2**20
    budget_mb = max(cfg.cache.budget_mb, CACHE_MEMORY_SHARE * available_mb)
    return dataclasses.replace(cfg, cache=dataclasses.replace(cfg.cache, budget_mb=budget_mb, frames=frames))


def build_learner(spec: RunSpec, run_dir: Path, budget_steps: int | None, start: LearnerStart) -> Learner:
    """The run's learner as its process builds it: the prior's policy and replay rebuilt from the
    demonstrations and the first `start.episodes` finished episode logs (the checkpoint is restored by
    the caller)."""
    run_dir = Path(run_dir)
    policy = run_policy(spec)
    cfg = run_config_for(spec, policy.cfg)
    episodes, errors = load_episodes(run_dir / "episodes") if (run_dir / "episodes").exists() else ([], [])
    if errors:
        raise RuntimeError("unreadable episode logs: " + "; ".join(str(e) for e in errors))
    if len(episodes) < start.episodes:
        raise RuntimeError(f"{run_dir} holds {len(episodes)} finished episodes; the learner was sent {start.episodes}")
    buffers = replay_from_logs(spec, run_dir, cfg, episodes[: start.episodes])
    cfg = sized_cache(cfg, expected_frames(spec, budget_steps, len(buffers.frames)))
    return Learner(policy, buffers, cfg, device=spec.device)


PRIOR_FILE = "prior.json"  # the fingerprints of the prior a run started from


def check_prior(run_dir: Path, prior_dir: str | Path) -> None:
    """Record the run's prior on its first start; afterwards refuse a prior folder whose files changed, since
    the run's learned weights only fit the prefix they were trained on. Runs made before prior.json existed
    are not checked."""
    path = Path(run_dir) / PRIOR_FILE
    current = prior_identity(prior_dir)
    if not path.exists():
        if not (Path(run_dir) / "episodes").exists():
            path.write_text(json.dumps(current, indent=2))
        return
    recorded = json.loads(path.read_text())
    changed = [key for key, value in recorded.items() if current.get(key) != value]
    if changed:
        what = ", ".join(f"{k} {recorded[k]} -> {current.get(k)}" for k in changed)
        raise ValueError(
            f"{prior_dir} is not the prior {run_dir} started from ({what}); put that prior back or start a new run"
        )


def build_run(
    spec: RunSpec,
    run_dir: Path,
    budget_steps: int | None = None,
    wrap_env: Callable[[sim.LabTask, int], Any] | None = None,
    person: Intervener | None = None,
    learner: LearnerLink | None = None,
) -> Run:
    """Build (or, when run_dir already has episodes, resume) a run. Its learner goes on from the run's
    checkpoint if there is one, and publishes above every policy version a logged episode used.
    `budget_steps` sizes the learner's prefix cache. `wrap_env(task, first_episode)` gives the environment
    the runtime steps (the console's live one); `person` is the person's action source (default: a plain
    override channel), which comes before the simulated human. `learner` is a learner the caller made
    (an env worker's link to a shared one); by default the run makes its own (`spec.learner`)."""
    if spec.learner not in ("process", "thread", "ray"):
        raise ValueError(f'learner must be "process", "thread" or "ray", got {spec.learner!r}')
    if spec.learner == "ray" and learner is None:
        raise ValueError('a "ray" run is an env worker: give it the link to its learner (console.run.ray_backend)')
    run_dir = Path(run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    spec_path = run_dir / "run.json"
    if spec_path.exists():
        saved = RunSpec(**json.loads(spec_path.read_text()))
        if saved != spec:
            raise ValueError(f"{spec_path} describes a different run ({saved}); resume it with its own settings")
    else:
        spec_path.write_text(json.dumps(dataclasses.asdict(spec), indent=2))
    check_prior(run_dir, spec.prior_dir)
    run_config_for(spec)  # a bad setting is refused before the prior is loaded
    policy = run_policy(spec)
    cfg = run_config_for(spec, policy.cfg)
    image_size = policy.cfg.prefix.image_size
    env = sim.make(spec.task, image_size=image_size, patch_size=policy.cfg.prefix.patch_size)

    episodes, errors = load_episodes(run_dir / "episodes") if (run_dir / "episodes").exists() else ([], [])
    if errors:  # resuming past an unreadable log would lose that episode or count it twice
        raise RuntimeError("unreadable episode logs: " + "; ".join(str(e) for e in errors))
    rows = reconcile_metrics(run_dir / "metrics.jsonl", episodes)
    logged_version = max((int(r["policy_version"]) for r in rows), default=0)
    if learner is None:  # made before the actor takes `policy`: a thread's learner trains its own copy
        learner = make_learner_link(spec, run_dir, cfg, policy, episodes, logged_version, budget_steps)
    actor = ChunkActor(
        policy,
        sim.TASKS[spec.task].execute_steps,
        seed=spec.seed,
        device=spec.device,
        value=chunk_value(cfg, policy),
        candidates=cfg.actor.candidates,
    )
    person = person if person is not None else OverrideChannel()
    human = None
    if spec.simulated_human:
        expert = sim.make_expert(env, noise=0.0, seed=spec.seed)
        human = SimulatedHuman(env.recoverable, expert.act)
    intervener = FirstOf(person, human) if human is not None else person  # a person before the simulated human
    runtime = AdaptationRuntime(
        env if wrap_env is None else wrap_env(env, len(episodes)),
        actor,
        learner,
        run_dir,
        RuntimeConfig(
            spec.updates_per_env_step,
            spec.learner_threads,
            1,
            spec.realtime_hz,
            spec.catch_up_s,
            # The actor ships each frame's prefix pass to a learner with a cache (a Ray learner runs its own).
            ship_prefix_dtype=cfg.cache.storage_dtype if cfg.cache.enabled and spec.learner != "ray" else None,
        ),
        intervener,
        meta={"task": spec.task, "method": spec.method, "seed": spec.seed},
        first_episode=len(episodes),
        env_steps=sum(r.length for r in episodes),
        wall_offset_s=rows[-1]["wall_s"] if rows else 0.0,
    )
    for row in rows[-10:]:
        runtime.metrics.window.append(_outcome(row))
    return Run(spec, run_dir, env, runtime, person, human, cfg)


def chunk_value(cfg: RunConfig, policy) -> ChunkValue:
    """The run's critics on the actor's side, to value each chunk it samples once the learner's weights arrive."""
    prefix = policy.cfg.prefix
    with torch.random.fork_rng(devices=[]):  # its first weights are replaced by the learner's: draw nothing else
        critic = make_critics(cfg, policy.prefix.width, policy.prefix.views, prefix.patches_per_view)
    critic = critic.to(next(policy.parameters()).device)
    return ChunkValue(critic, cfg.learner.critic_input, policy.prefix.views, policy.head.expert.state_norm)


def make_learner_link(
    spec: RunSpec,
    run_dir: Path,
    cfg: RunConfig,
    policy,
    episodes: list[EpisodeRecord],
    logged_version: int,
    budget_steps: int | None,
) -> LearnerLink:
    """The run's learner: a supervised process (it builds its own replay from the logs), or a thread."""
    checkpoint = run_dir / LEARNER_CHECKPOINT
    if spec.learner == "process":
        demonstrations(spec, run_dir, cfg.model.prefix.image_size, cfg.model.prefix.patch_size)  # recorded once, here
        build = functools.partial(build_learner, spec, run_dir, budget_steps)
        return LearnerProcess(build, checkpoint, len(episodes), spec.learner_threads, version_floor=logged_version)
    buffers = replay_from_logs(spec, run_dir, cfg, episodes)
    cfg = sized_cache(cfg, expected_frames(spec, budget_steps, 0))
    learner = Learner(copy.deepcopy(policy), buffers, cfg, device=spec.device)
    restore_learner(learner, checkpoint, logged_version)
    return LearnerThread(learner, spec.learner_threads, checkpoint, episodes=len(episodes))


def reconcile_metrics(path: Path, episodes: list) -> list[dict]:
    """Make the metrics file agree with the finished episode logs, which are the record.

    A crash can fall between an episode's log being finished and its metrics row being written (a row
    is then rebuilt from the log, with the previous row's clock), or leave rows of no finished episode
    (they are dropped: that episode runs again). The file is rewritten atomically when it changes.
    """
    rows = read_metrics(path) if path.exists() else []
    by_index = {r["episode"]: r for r in rows if r["episode"] < len(episodes)}
    metrics, env_steps, wall_s, kept = RunMetrics(None), 0, 0.0, []
    for index, record in enumerate(episodes):
        env_steps += record.length
        row = by_index.get(index)
        if row is None:
            intervened = bool(record.interventions.any())
            outcome = EpisodeOutcome(
                episode=index,
                episode_id=record.episode_id,
                env_steps=env_steps,
                wall_s=wall_s,
                length=record.length,
                success=record.success,
                autonomous_success=record.success and not intervened,
                intervened=intervened,
                intervention_steps=int(record.interventions.sum()),
                failure_mode=record.info.get("failure_mode"),
                policy_version=int(record.info.get("policy_version", 0)),
                seed=-1,
            )
            row = metrics.add_episode(outcome, {"rebuilt_from_log": 1.0}, write=False)
        else:
            metrics.add_episode(_outcome(row), write=False)
        wall_s = row["wall_s"]
        kept.append(row)
    if kept != rows:
        tmp = path.with_suffix(".tmp")
        tmp.write_text("".join(json.dumps(r) + "\n" for r in kept))
        tmp.replace(path)
    return kept


def _outcome(row: dict) -> EpisodeOutcome:
    names = {f.name for f in dataclasses.fields(EpisodeOutcome)}
    return EpisodeOutcome(**{k: v for k, v in row.items() if k in names})
