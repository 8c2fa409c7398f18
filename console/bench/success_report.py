"""Tables and curves for `graft bench success`: means with 95% intervals over seeds, beside the paper."""

from __future__ import annotations

import collections
import json
import math
import statistics
from pathlib import Path

import sim
from console.bench.success import PAPER_FINAL10, SuccessBenchConfig, cell_dir
from graft_core.checkpoint import prior_frozen_success
from graft_core.runtime.metrics import read_metrics

SHORT = {name: task.short_name for name, task in sim.TASKS.items()}  # the tables' column names
# Two-sided 95% Student-t quantiles by degrees of freedom (n - 1).
T95 = {1: 12.706, 2: 4.303, 3: 3.182, 4: 2.776, 5: 2.571, 6: 2.447, 7: 2.365, 8: 2.306, 9: 2.262}


def mean_ci(values: list[float]) -> tuple[float, float]:
    """Mean and the half-width of its 95% interval over seeds (0 with one seed)."""
    mean = statistics.fmean(values)
    if len(values) < 2:
        return mean, 0.0
    return mean, T95.get(len(values) - 1, 1.96) * statistics.stdev(values) / math.sqrt(len(values))


def _fmt(values: list[float]) -> str:
    mean, half = mean_ci(values)
    return f"{100 * mean:.0f} ± {100 * half:.0f}" if len(values) > 1 else f"{100 * mean:.0f}"


def _final10_rate(cell: dict) -> float:
    return cell["final10_successes"] / max(cell["final10_episodes"], 1)


def _prior_column(cfg: SuccessBenchConfig, method: str, tasks: list[str]) -> str:
    """The method's frozen success from the prior, per task and over them; "n/a" where it was not measured."""
    prior = prior_frozen_success(cfg.prior_dir, method)
    per_task = " / ".join(f"{100 * prior[t]:.0f}" if t in prior else "n/a" for t in tasks)
    overall = f"{100 * statistics.fmean(prior[t] for t in tasks):.0f}" if all(t in prior for t in tasks) else "n/a"
    return f"{per_task}; {overall}"


def markdown_table(cfg: SuccessBenchConfig, cells: list[dict]) -> str:
    by = {(c["method"], c["task"], c["seed"]): c for c in cells}
    tasks = list(cfg.tasks)
    header = (
        "| Method | " + " | ".join(SHORT.get(t, t) for t in tasks) + " | Overall | Paper (final 10, overall) | "
        f"Prior, frozen ({' / '.join(SHORT.get(t, t) for t in tasks)}; overall) |"
    )
    lines = [
        f"Success (%) over seeds {list(cfg.seeds)}: final 10 training episodes / frozen evaluation "
        f"({cfg.eval_episodes} episodes); mean ± 95% interval over seeds; the paper's final 10 in brackets. "
        "Overall: the tasks' mean per seed, over the seeds that have every task. Prior: the method's own policy "
        "as the prior builds it, frozen, before adaptation (the prior's evaluation.json, `graft eval-prior`).",
        "",
        header,
        "|" + "---|" * (len(tasks) + 4),
    ]
    for method in cfg.methods:
        row = [method]
        for task in tasks:
            got = [by[(method, task, s)] for s in cfg.seeds if (method, task, s) in by]
            final = [_final10_rate(c) for c in got]
            evals = [c["eval_success_rate"] for c in got]
            paper_task = f"[{10 * PAPER_FINAL10[method][task]}]"
            row.append(f"{_fmt(final)} / {_fmt(evals)} {paper_task}" if got else f"n/a {paper_task}")
        # Overall, per seed that has every task, then mean and interval over those seeds.
        complete = [s for s in cfg.seeds if all((method, t, s) in by for t in tasks)]
        per_seed_final = [statistics.fmean(_final10_rate(by[(method, t, s)]) for t in tasks) for s in complete]
        per_seed_eval = [statistics.fmean(by[(method, t, s)]["eval_success_rate"] for t in tasks) for s in complete]
        row.append(f"{_fmt(per_seed_final)} / {_fmt(per_seed_eval)}" if complete else "n/a")
        paper = PAPER_FINAL10[method]
        row.append(
            f"{sum(paper[t] for t in tasks)}/{10 * len(tasks)} ({10 * sum(paper[t] for t in tasks) / len(tasks):.1f}%)"
        )
        row.append(_prior_column(cfg, method, tasks))
        lines.append("| " + " | ".join(row) + " |")
    return "\n".join(lines)


def plot_curves(cfg: SuccessBenchConfig, cells: list[dict], out_path: Path) -> Path:
    """Rolling success, intervention rate and episode length against robot time, one column per task, for
    the finished cells only (a cell still running would draw a curve that stops short)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    tasks = list(cfg.tasks)
    finished = {(c["task"], c["method"], c["seed"]) for c in cells}
    fig, axes = plt.subplots(3, len(tasks), figsize=(4 * len(tasks), 8), squeeze=False, sharex="col")
    keys = [
        ("rolling_success", "rolling success"),
        ("intervention_rate", "intervention rate"),
        ("episode_length", "episode length"),
    ]
    for col, task in enumerate(tasks):
        for method in cfg.methods:
            for seed in cfg.seeds:
                path = cell_dir(cfg, task, method, seed) / "metrics.jsonl"
                if (task, method, seed) not in finished or not path.exists():
                    continue
                rows = read_metrics(path)
                minutes = [r["env_steps"] / 600.0 for r in rows]  # robot minutes at 10 Hz
                for row_i, (key, _) in enumerate(keys):
                    axes[row_i][col].plot(
                        minutes,
                        [r[key] for r in rows],
                        label=method if seed == cfg.seeds[0] else None,
                        color=f"C{cfg.methods.index(method)}",
                        alpha=0.8,
                        lw=1.2,
                    )
        axes[0][col].set_title(SHORT.get(task, task))
        axes[-1][col].set_xlabel("robot time (min at 10 Hz)")
    for row_i, (_, label) in enumerate(keys):
        axes[row_i][0].set_ylabel(label)
    if axes[0][0].get_legend_handles_labels()[0]:
        axes[0][0].legend(fontsize=8)
    fig.tight_layout()
    out_path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out_path, dpi=110)
    plt.close(fig)
    return out_path


def _by_method_task(cfg: SuccessBenchConfig, cells: list[dict]) -> dict[tuple[str, str], list[dict]]:
    grouped: dict[tuple[str, str], list[dict]] = {}
    for c in cells:
        grouped.setdefault((c["method"], c["task"]), []).append(c)
    return grouped


def grounding_table(cfg: SuccessBenchConfig, cells: list[dict]) -> str:
    """Share of each view's attention inside the proposal regions on the frozen evaluation episodes.

    Anchor methods: the raw anchor attention A^v; rl-fm / rl-cp: the action tokens' final-layer attention.
    Chance is the regions' share of the view's patches; 'x chance' is the share over chance, averaged over tasks.
    """
    grouped = _by_method_task(cfg, cells)
    views = sorted({v for c in cells for v in c.get("grounding", {})})
    lines = [
        "Grounding on evaluation episodes: attention share inside the proposal regions (%), per view, "
        "mean over seeds; chance in brackets.",
        "",
        "| Method | " + " | ".join(SHORT.get(t, t) for t in cfg.tasks) + " | x chance (" + ", ".join(views) + ") |",
        "|" + "---|" * (len(cfg.tasks) + 2),
    ]
    for method in cfg.methods:
        row, ratios = [method], {v: [] for v in views}
        for task in cfg.tasks:
            got = grouped.get((method, task), [])
            if not got:
                row.append("n/a")
                continue
            parts = []
            for view in views:
                share = statistics.fmean(c["grounding"].get(view, 0.0) for c in got)
                chance = statistics.fmean(c["grounding_chance"].get(view, 0.0) for c in got)
                parts.append(f"{view} {100 * share:.1f} ({100 * chance:.1f})")
                if chance > 0:
                    ratios[view].append(share / chance)
            row.append(", ".join(parts))
        row.append(", ".join(f"{statistics.fmean(r):.2f}" if r else "n/a" for r in ratios.values()))
        lines.append("| " + " | ".join(row) + " |")
    return "\n".join(lines)


def _machine_name(machine: dict | None) -> str:
    if not machine:
        return "not recorded"
    return f"{machine['cpu']}, {machine['cores']} cores, bf16 {'yes' if machine['bf16'] else 'no'}"


def _sitting_summary(cells: list[dict]) -> str:
    """Wall time of the cells that record their last sitting, and the CPU share the host stole meanwhile."""
    sittings = [c["sitting"] for c in cells if c.get("sitting")]
    if not sittings:
        return ""
    wall = sum(s["wall_s"] for s in sittings)
    text = f" Wall time, training and evaluation, of the {len(sittings)} cells that record it: {wall / 3600:.2f} h"
    timed = [s for s in sittings if s.get("cpu_steal_share") is not None]
    if timed:
        steal = sum(s["wall_s"] * s["cpu_steal_share"] for s in timed) / max(sum(s["wall_s"] for s in timed), 1e-9)
        text += f" (CPU time taken by the host meanwhile: {100 * steal:.0f} %)"
    resumed = sum(bool(s.get("resumed")) for s in sittings)
    if resumed:
        text += f"; {resumed} of them resumed, timed from the resume"
    return text + "."


def _pacing(cfg: SuccessBenchConfig) -> str:
    if cfg.catch_up_s > 0:
        text = f"the loop making up to {cfg.catch_up_s:g} s of lost time (caught-up pacing)"
    else:
        text = "every step at least a period after the last (step-paced)"
    if cfg.updates_per_env_step is not None:
        text += f", and waiting for the learner below {cfg.updates_per_env_step:g} updates per env step"
    return text + ("." if cfg.simulated_human else "; nobody stepping in (no simulated human).")


def _recipe(cfg: SuccessBenchConfig) -> str:
    from graft_core.overrides import dotted

    changes = ", ".join(f"{k}={v}" for k, v in dotted(cfg.overrides).items())
    return f" Recipe: `{cfg.recipe}`" + (f" with {changes}." if changes else ".")


def compute_table(cfg: SuccessBenchConfig, cells: list[dict]) -> str:
    """What each cell actually got: learner updates and the control-loop rate reached, mean over seeds."""
    grouped = _by_method_task(cfg, cells)
    lines = [
        f"Compute per cell (mean over seeds): learner updates in the budget / control loop rate reached (Hz; "
        f"held to at most {10 * cfg.time_compression:g} Hz).",
        "",
        "| Method | " + " | ".join(SHORT.get(t, t) for t in cfg.tasks) + " |",
        "|" + "---|" * (len(cfg.tasks) + 1),
    ]
    machines = collections.Counter(_machine_name(c.get("machine")) for c in cells)
    lines[0] += " Machines: " + "; ".join(f"{name} ({n} cells)" for name, n in machines.most_common()) + "."
    lines[0] += _sitting_summary(cells)
    for method in cfg.methods:
        row = [method]
        for task in cfg.tasks:
            got = grouped.get((method, task), [])
            if not got:
                row.append("n/a")
                continue
            updates = statistics.fmean(c["learner_updates"] for c in got)
            hz = statistics.fmean(c.get("loop_hz", 0.0) for c in got)
            row.append(f"{updates:.0f} / {hz:.0f}")
        lines.append("| " + " | ".join(row) + " |")
    return "\n".join(lines)


def _failure_summary(modes: dict[str, int], top: int = 3) -> str:
    ranked = sorted(modes.items(), key=lambda kv: -kv[1])[:top]
    return ", ".join(f"{mode} {count}" for mode, count in ranked)


def _before_after(rows: list[dict]) -> str:
    """Autonomous successes / episodes on the prior's weights (policy version 0) and on the learner's."""
    parts = []
    for on_prior in (True, False):
        got = [r for r in rows if (r["policy_version"] == 0) == on_prior]
        parts.append(f"{sum(r['autonomous_success'] for r in got)} / {len(got)}")
    return " | ".join(parts)


def adaptation_table(cfg: SuccessBenchConfig, cells: list[dict]) -> str:
    """Per cell: does adaptation keep what the prior could do? Autonomous successes in training before the
    actor first loads the learner's weights and after, beside the frozen evaluation and its failure modes."""
    lines = [
        "Per cell: autonomous successes / episodes in training on the prior's weights (before the first "
        "publication) and on the learner's (after it), and the frozen evaluation's success with its most "
        "common failure modes. bf16: whether the machine ran the prefix's forward passes in bf16 (faster, so "
        "more updates in the same robot time; not recorded by the earliest cells).",
        "",
        "| Task | Method | Seed | bf16 | Learner updates | Before | After | Frozen evaluation |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for c in cells:
        path = cell_dir(cfg, c["task"], c["method"], c["seed"]) / "metrics.jsonl"
        before_after = _before_after(read_metrics(path)) if path.exists() else "n/a | n/a"
        n_eval = c.get("eval_episodes", cfg.eval_episodes)
        evaluation = f"{round(c['eval_success_rate'] * n_eval)}/{n_eval}"
        if c.get("eval_failure_modes"):
            evaluation += f" ({_failure_summary(c['eval_failure_modes'])})"
        machine = c.get("machine")
        bf16 = "n/r" if not machine else ("yes" if machine["bf16"] else "no")
        lines.append(
            f"| {SHORT.get(c['task'], c['task'])} | {c['method']} | {c['seed']} | {bf16} | {c['learner_updates']} "
            f"| {before_after} | {evaluation} |"
        )
    return "\n".join(lines)


def write_report(cfg: SuccessBenchConfig, cells: list[dict]) -> str:
    """table.md (success, grounding, compute, per cell), cells.json and curves.png in the results folder;
    returns the text."""
    total = len(cfg.methods) * len(cfg.tasks) * len(cfg.seeds)
    text = "\n\n".join(
        [
            f"{len(cells)} of {total} cells finished. Budget: {cfg.budget_steps} env steps per cell = "
            f"{cfg.robot_minutes:.1f} robot minutes at 10 Hz, sim at up to {cfg.time_compression:g}x real time, "
            + _pacing(cfg)
            + _recipe(cfg),
            markdown_table(cfg, cells),
            grounding_table(cfg, cells),
            compute_table(cfg, cells),
            adaptation_table(cfg, cells),
        ]
    )
    cfg.out_dir.mkdir(parents=True, exist_ok=True)
    (cfg.out_dir / "table.md").write_text(text + "\n")
    (cfg.out_dir / "cells.json").write_text(json.dumps(cells, indent=2))
    plot_curves(cfg, cells, cfg.out_dir / "curves.png")
    return text
