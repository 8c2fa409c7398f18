"""`graft bench success`: the paper's Table 1 in simulation, cell by cell (method x task x seed), resumable.

Every cell adapts the same prior with the same 10 demonstrations of its task under the same budget, with
the simulated human stepping in when the task says recovery is unlikely, then evaluates the frozen
policy. Budget: the paper gives each method 45 minutes of robot time at 10 Hz (27,000 env steps) with the
learner running as fast as it can beside the robot. Here the sim steps `time_compression` times faster
than real time (the control loop is held to at most 10 Hz x compression; 8x = 80 Hz is about what the
loop sustains on two cores) while the learner runs free on its own thread, so a slower learner (RL-FM)
gets fewer updates in the same robot time, as on the real robot; per robot-second the learner gets
1 / compression of the wall time it would get at real time (and a CPU learner is itself slower than the
paper's GPU one; the README maps the budget to the paper's). Each cell records the loop rate it actually reached and its
learner updates, so the mapping can be checked cell by cell. A finished cell writes `cell.json`
and is never run again; an interrupted cell resumes from its run folder.
"""

from __future__ import annotations

import dataclasses
import json
import math
from dataclasses import dataclass, field
from pathlib import Path

import sim
from console.bench.cpu_clock import SittingClock
from console.bench.standalone import standalone_updates_per_s
from console.run.evaluation import EVAL_SEED, evaluate
from console.run.factory import RunSpec, run_config_for
from console.run.training import Budget, open_run, train, trained_actor, trained_policy
from graft_core.checkpoint import DEFAULT_PRIOR_DIR, prior_identity
from graft_core.recipes import RECIPES
from graft_core.runtime.metrics import ROLLING_EPISODES, read_metrics

METHODS = ("rl-fm", "rl-cp", "graft-union", "graft")
TASKS = ("petri_dish_delid", "centrifuge_tube_load", "liquid_transfer", "pipette_tip_attach")
PAPER_FINAL10 = {  # Table 1: successes in the final 10 episodes (PD, CT, PL, PT)
    "rl-fm": {"petri_dish_delid": 2, "centrifuge_tube_load": 0, "liquid_transfer": 0, "pipette_tip_attach": 2},
    "rl-cp": {"petri_dish_delid": 3, "centrifuge_tube_load": 3, "liquid_transfer": 9, "pipette_tip_attach": 5},
    "graft-union": {"petri_dish_delid": 7, "centrifuge_tube_load": 2, "liquid_transfer": 8, "pipette_tip_attach": 6},
    "graft": {"petri_dish_delid": 9, "centrifuge_tube_load": 9, "liquid_transfer": 8, "pipette_tip_attach": 7},
}


@dataclass(frozen=True)
class SuccessBenchConfig:
    out_dir: Path = Path("results/success")
    methods: tuple[str, ...] = METHODS
    tasks: tuple[str, ...] = TASKS
    seeds: tuple[int, ...] = (0, 1, 2)
    budget_steps: int = 27_000  # the paper's 45 minutes at 10 Hz
    time_compression: float = 8.0  # sim steps this many times faster than real time
    # Lost time the control loop may make up (schedule.RateSchedule): a replan's sampling overruns its period,
    # and a sim clock, unlike a robot, can run the next steps back to back to keep its 10 Hz x compression.
    catch_up_s: float = 1.0
    # None: the learner runs free beside the loop (the protocol). A number: the loop also waits whenever the
    # learner has fewer than this many updates per env step, so a cell's learning does not depend on what
    # else the machine runs (a recipe study's pieces are compared at equal updates).
    updates_per_env_step: float | None = None
    # True (the protocol): the scripted expert steps in when the task says recovery is unlikely, as a person
    # would. False: nobody steps in, as in a console run that is only watched.
    simulated_human: bool = True
    eval_episodes: int = 50
    prior_dir: Path = DEFAULT_PRIOR_DIR
    learner_threads: int = 1
    # After training, the cell's update timed alone this many times (its cache filled first), for the ratio of
    # the learner's speed beside the loop to its own; 0: not timed.
    standalone_steps: int = 10
    recipe: str = "paper"  # every cell of a folder under one recipe: its settings record it, and others are refused
    # Run-config changes on top of the recipe, as `graft train --set` takes them ({"learner": {"lambda_q": 0.0}}):
    # one piece of a recipe study. Recorded in every cell's settings, like the recipe's own values.
    overrides: dict = field(default_factory=dict)

    @property
    def robot_minutes(self) -> float:
        return self.budget_steps / 10.0 / 60.0


def quick_config(out_dir: Path) -> SuccessBenchConfig:
    """A 15-minute smoke version: two methods, one task, one seed, a short budget, few eval episodes."""
    return SuccessBenchConfig(
        out_dir=out_dir,
        methods=("rl-cp", "graft"),
        tasks=("centrifuge_tube_load",),
        seeds=(0,),
        budget_steps=1_500,
        time_compression=8.0,
        catch_up_s=1.0,
        eval_episodes=5,
        standalone_steps=3,
    )


SETTINGS_FILE = "settings.json"  # a cell's learning settings (and its task's version), written when it starts
TASK_VERSION_KEY = "task_version"


def learning_settings(method: str, recipe: str = "paper", overrides: dict | None = None) -> dict:
    """The method's learning settings under `recipe` and `overrides` as a cell records them: learner, replay,
    grounding, cache, the recipe's name, the critics' architecture and the method name (not the seed, and not
    the rest of the model, which the prior fixes)."""
    cfg = run_config_for(RunSpec(method=method, recipe=recipe, overrides=overrides or {}))
    settings = {k: v for k, v in dataclasses.asdict(cfg).items() if k not in ("model", "seed")}
    return {**settings, "critic": dataclasses.asdict(cfg.model.critic)}


def changed_settings(recorded: object, current: dict) -> list[str]:
    """ "section.key" of every setting whose recorded value differs from the current one, or that no longer
    exists. A setting the cell does not record was added since; a new setting must default to the behaviour
    it extends, so it is not a change."""
    if not isinstance(recorded, dict):
        return ["(no settings recorded)"]
    changed = []
    for name, value in recorded.items():
        if isinstance(value, dict) and isinstance(current.get(name), dict):
            changed += [f"{name}.{k}" for k, v in value.items() if k not in current[name] or current[name][k] != v]
        elif name not in current or current[name] != value:
            changed.append(name)
    return changed


def checked_cell(path: Path, prior: dict[str, str], settings: dict, cfg: SuccessBenchConfig) -> dict:
    """A finished cell's cell.json, refused when another prior, other learning settings or another protocol
    (`check_finished_protocol`) made it.

    `prior` is `prior_identity`; cells made before the config was fingerprinted record only the weights'.
    """
    cell = json.loads(path.read_text())
    for key, current in prior.items():
        if cell.get(key) != current and (key == "prior" or key in cell):
            raise RuntimeError(
                f"{path} was made from {key} {cell.get(key)}, not the current {current}: "
                "give the new prior its own --out"
            )
    check_settings(path, cell.get("settings"), settings)
    check_finished_protocol(path, cell, cfg)
    return cell


def check_settings(path: Path, recorded: object, current: dict) -> None:
    changed = changed_settings(recorded, current)
    if changed:
        raise RuntimeError(
            f"{path} was made under other learning settings ({', '.join(changed)}): "
            "give the new settings their own --out"
        )


def protocol(cfg: SuccessBenchConfig, task: str) -> dict:
    """What makes cells comparable beside the prior and the learning settings: budget, sim speed and its
    pacing, evaluation size and the task's version (how its episodes are judged, the simulated human's cue
    included)."""
    return {
        "budget_steps": cfg.budget_steps,
        "time_compression": cfg.time_compression,
        "catch_up_s": cfg.catch_up_s,
        "updates_per_env_step": cfg.updates_per_env_step,
        "simulated_human": cfg.simulated_human,
        "eval_episodes": cfg.eval_episodes,
        "task_version": sim.TASKS[task].version,
    }


def check_finished_protocol(path: Path, cell: dict, cfg: SuccessBenchConfig) -> None:
    """A finished cell made under another budget, sim speed or pacing, evaluation size or task version is
    refused. Cells from before the pacing was recorded were paced step by step (catch_up_s 0)."""
    recorded = {
        "budget_steps": (cell.get("budget") or {}).get("env_steps"),
        "time_compression": cell.get("time_compression"),
        "catch_up_s": cell.get("catch_up_s", 0.0),
        "updates_per_env_step": cell.get("paced_updates_per_env_step"),  # cells from before: free-running
        "simulated_human": cell.get("simulated_human", True),  # cells from before: the expert stepped in
        "eval_episodes": cell.get("eval_episodes"),
        "task_version": cell.get("task_version", 1),  # cells from before tasks had versions: version 1
    }
    _refuse_other_protocol(path, recorded, protocol(cfg, cell["task"]))


def check_started_protocol(run_dir: Path, task_version: int, cfg: SuccessBenchConfig, task: str) -> None:
    """An interrupted cell resumes only under the budget, sim speed and pacing and task version it started
    with (its budget.json, run.json and settings.json say them), so a cell stopped part-way is never finished
    under others."""
    recorded = {"task_version": task_version}
    budget = run_dir / "budget.json"
    if budget.exists():
        recorded["budget_steps"] = json.loads(budget.read_text()).get("env_steps")
    spec = run_dir / "run.json"
    if spec.exists():
        saved = json.loads(spec.read_text())
        hz = saved.get("realtime_hz")
        recorded["time_compression"] = None if hz is None else hz / 10.0
        recorded["catch_up_s"] = saved.get("catch_up_s", 0.0)
        recorded["updates_per_env_step"] = saved.get("updates_per_env_step")
        recorded["simulated_human"] = saved.get("simulated_human", True)
    current = protocol(cfg, task)
    _refuse_other_protocol(run_dir, recorded, {k: current[k] for k in recorded})


def _same(a: object, b: object) -> bool:
    """Equal, with floats compared to rounding (a sim speed comes back from run.json as realtime_hz / 10)."""
    if isinstance(a, (int, float)) and isinstance(b, (int, float)) and not isinstance(a, bool):
        return math.isclose(a, b, rel_tol=1e-9)
    return a == b


def _refuse_other_protocol(path: Path, recorded: dict, current: dict) -> None:
    changed = [f"{k} {recorded.get(k)} (now {v})" for k, v in current.items() if not _same(recorded.get(k), v)]
    if changed:
        raise RuntimeError(
            f"{path} was made under another protocol ({', '.join(changed)}): give this protocol its own --out"
        )


def portable_path(path: Path) -> str:
    """`path` relative to the working directory when it lies inside it, so committed run.json files name no
    machine's folders and a clone elsewhere resumes the same cells."""
    path = Path(path).resolve()
    try:
        return str(path.relative_to(Path.cwd().resolve()))
    except ValueError:
        return str(path)


def cell_dir(cfg: SuccessBenchConfig, task: str, method: str, seed: int) -> Path:
    return cfg.out_dir / "runs" / task / method / f"s{seed}"


def cell_file(cfg: SuccessBenchConfig, task: str, method: str, seed: int) -> Path:
    """The finished cell's record: it exists once, and only once, the cell is done."""
    return cell_dir(cfg, task, method, seed) / "cell.json"


def run_cell(cfg: SuccessBenchConfig, task: str, method: str, seed: int, progress: bool = True) -> dict:
    """Train (or resume) one cell to its budget, evaluate the frozen policy, write and return cell.json."""
    run_dir = cell_dir(cfg, task, method, seed)
    done = cell_file(cfg, task, method, seed)
    prior, settings = prior_identity(cfg.prior_dir), learning_settings(method, cfg.recipe, cfg.overrides)
    if done.exists():
        return checked_cell(done, prior, settings, cfg)
    clock = SittingClock()  # this sitting's wall time and CPU steal, training and evaluation together
    started = run_dir / SETTINGS_FILE
    version = sim.TASKS[task].version
    resumed = started.exists()
    if resumed:  # an interrupted cell resumes only under the settings it started with
        recorded = json.loads(started.read_text())
        started_version = recorded.pop(TASK_VERSION_KEY, 1) if isinstance(recorded, dict) else 1
        check_settings(started, recorded, settings)
        check_started_protocol(run_dir, started_version, cfg, task)
    else:
        run_dir.mkdir(parents=True, exist_ok=True)
        started.write_text(json.dumps({**settings, TASK_VERSION_KEY: version}, indent=2))
    spec = RunSpec(
        task=task,
        method=method,
        recipe=cfg.recipe,
        seed=seed,
        prior_dir=portable_path(cfg.prior_dir),
        demos_dir=portable_path(cfg.out_dir / "demos" / task),
        simulated_human=cfg.simulated_human,
        realtime_hz=10.0 * cfg.time_compression,
        catch_up_s=cfg.catch_up_s,
        updates_per_env_step=cfg.updates_per_env_step,
        learner_threads=cfg.learner_threads,
        overrides=cfg.overrides,
    )
    _ensure_demos(cfg, task)
    run, budget = open_run(run_dir, spec, Budget(env_steps=cfg.budget_steps))
    train(run, budget, progress=progress)
    rows = read_metrics(run_dir / "metrics.jsonl")
    final = rows[-ROLLING_EPISODES:]
    policy, _, iteration = trained_policy(run_dir)
    learning = learning_rate(rows)
    alone = standalone_updates_per_s(run_dir, cfg.standalone_steps) if cfg.standalone_steps > 0 and learning else 0.0
    # The policy as the run acted: with its critics choosing its chunks when the run did (actor.candidates).
    result = evaluate(policy.eval(), task, cfg.eval_episodes, make_actor=trained_actor(run_dir, policy, EVAL_SEED))
    cell = {
        "task": task,
        "method": method,
        "seed": seed,
        "episodes": len(rows),
        "env_steps": rows[-1]["env_steps"] if rows else 0,
        "learner_updates": iteration,
        "learner": spec.learner,
        # How much the learner got: per second of this cell's training and per env step (the paper's ~2.2).
        "learner_updates_per_s": iteration / rows[-1]["wall_s"] if rows and rows[-1]["wall_s"] > 0 else 0.0,
        "updates_per_env_step": iteration / rows[-1]["env_steps"] if rows and rows[-1]["env_steps"] else 0.0,
        # Updates/s once learning had begun, against the same update timed alone after the cell (its cache full).
        "learner_updates_per_s_learning": learning,
        "standalone_updates_per_s": alone,
        "ratio_to_standalone": learning / alone if alone > 0 else None,
        "train_wall_s": rows[-1]["wall_s"] if rows else 0.0,
        "loop_hz": (rows[-1]["env_steps"] / rows[-1]["wall_s"]) if rows and rows[-1]["wall_s"] > 0 else 0.0,
        "final10_successes": sum(r["autonomous_success"] for r in final),
        "final10_episodes": len(final),
        "final10_interventions": sum(r["intervened"] for r in final),
        "eval_success_rate": result.success_rate,
        "eval_episodes": result.episodes,
        "eval_failure_modes": result.failure_modes,
        "grounding": result.grounding,
        "grounding_chance": result.chance,
        "budget": dataclasses.asdict(budget),
        "time_compression": cfg.time_compression,
        "catch_up_s": cfg.catch_up_s,
        "paced_updates_per_env_step": cfg.updates_per_env_step,
        "simulated_human": cfg.simulated_human,
        "task_version": version,
        "machine": machine_summary(),
        "sitting": {**clock.summary(), "resumed": resumed},
        **prior,
        "settings": settings,
    }
    done.write_text(json.dumps(cell, indent=2))
    return cell


def learning_rate(rows: list[dict]) -> float:
    """Learner updates per second of wall time from the first episode that ended with the learner updating
    to the last (0 when it never updated): the cell's speed with the start-up left out."""
    started = [r for r in rows if float(r.get("learner", {}).get("iteration", 0)) > 0]
    if len(started) < 2:
        return 0.0
    first, last = started[0], started[-1]
    seconds = last["wall_s"] - first["wall_s"]
    updates = float(last["learner"]["iteration"]) - float(first["learner"]["iteration"])
    return updates / seconds if seconds > 0 else 0.0


def machine_summary() -> dict:
    """What a cell ran on: its learner updates depend on it (bf16 hardware runs the prefix's cache misses in
    bf16, several times faster than the float32 an AVX2-only CPU must use)."""
    import os
    import platform

    from graft_core.precision import bf16_autocast_is_fast

    model = platform.processor() or platform.machine()
    cpuinfo = Path("/proc/cpuinfo")
    if cpuinfo.exists():
        names = [
            line.split(":", 1)[1].strip() for line in cpuinfo.read_text().splitlines() if line.startswith("model name")
        ]
        model = names[0] if names else model
    return {"cpu": model, "cores": os.cpu_count(), "bf16": bf16_autocast_is_fast("cpu")}


def _ensure_demos(cfg: SuccessBenchConfig, task: str) -> None:
    """The task's 10 demonstrations, recorded once and shared by every method and seed."""
    from console.run.demos import record_demos
    from graft_core.checkpoint import read_config

    prefix = read_config(cfg.prior_dir)["model"]["prefix"]
    record_demos(
        task,
        10,
        cfg.out_dir / "demos" / task,
        seed=10_000,
        image_size=int(prefix["image_size"]),
        patch_size=int(prefix["patch_size"]),
    )


def check_config(cfg: SuccessBenchConfig) -> None:
    """Refuse unknown methods or tasks and empty grids before any cell starts."""
    for kind, given, known in (("method", cfg.methods, METHODS), ("task", cfg.tasks, TASKS)):
        unknown = [g for g in given if g not in known]
        if unknown or not given:
            raise ValueError(f"unknown or no {kind}s {unknown or list(given)}; choose from {list(known)}")
    if not cfg.seeds or cfg.budget_steps <= 0 or cfg.time_compression <= 0 or cfg.eval_episodes <= 0:
        raise ValueError("seeds, a positive budget, time compression and eval episode count are required")
    if cfg.recipe not in RECIPES:
        raise ValueError(f"unknown recipe {cfg.recipe!r}; choose from {sorted(RECIPES)}")
    if cfg.updates_per_env_step is not None and cfg.updates_per_env_step <= 0:
        raise ValueError(f"updates_per_env_step must be positive (or None: free), got {cfg.updates_per_env_step}")
    if cfg.catch_up_s < 0:
        raise ValueError(f"catch_up_s must be 0 or more, got {cfg.catch_up_s}")


def finished_cells(cfg: SuccessBenchConfig) -> list[dict]:
    """cell.json of every finished cell of this grid, in grid order (refused as `run_cell` refuses them)."""
    prior = prior_identity(cfg.prior_dir)
    cells = []
    for seed in cfg.seeds:
        for task in cfg.tasks:
            for method in cfg.methods:
                path = cell_file(cfg, task, method, seed)
                if path.exists():
                    cells.append(checked_cell(path, prior, learning_settings(method, cfg.recipe, cfg.overrides), cfg))
    return cells


def run_all(cfg: SuccessBenchConfig, progress: bool = True, on_cell=None) -> list[dict]:
    """Every cell in a fixed order (seed-major, so partial results cover every method early).

    `on_cell(finished)` runs after each cell this sitting trains, with every finished cell of the grid, so the
    table and curves are current after an interruption and never show fewer cells than are done (cells
    finished in an earlier sitting are checked, not reported one by one).
    """
    check_config(cfg)
    cells = []
    for seed in cfg.seeds:
        for task in cfg.tasks:
            for method in cfg.methods:
                trains = not cell_file(cfg, task, method, seed).exists()
                cells.append(run_cell(cfg, task, method, seed, progress))
                if trains and on_cell is not None:
                    on_cell(finished_cells(cfg))
    return cells
