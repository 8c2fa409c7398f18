"""`graft bench handovers RUN`: where the policy was when a person took over (console.bench.handover_probe)."""

from __future__ import annotations

import argparse
from pathlib import Path

from console.commands.bench import write_figures


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("run", type=Path, help="a run folder with episodes/ (a `graft train` run or a Table 1 cell)")
    parser.add_argument("--episodes", type=int, default=None, help="only the first N episode logs")
    parser.add_argument("--out", type=Path, default=None, help="also write the figures as JSON here")


def run(args: argparse.Namespace) -> int:
    from console.bench.handover_probe import (
        DESCENT_RADIUS_MM,
        as_json,
        layout_gains,
        placement_errors,
        probe_run,
        summarise,
    )

    try:
        task, handovers = probe_run(args.run, args.episodes)
    except (FileNotFoundError, ValueError) as e:
        raise SystemExit(f"graft bench handovers: {e}") from e
    names = list(handovers[0].at_handover)
    print(f"{task}: {len(handovers)} policy episodes of {args.run}")
    print(
        "| episode | policy version | handover step | why | success | "
        + " | ".join(f"{n} at handover xy / z (mm)" for n in names)
        + " |"
    )
    print("|---|---|---|---|---|" + "---|" * len(names))
    for h in handovers:
        where = " | ".join(f"{h.at_handover[n].xy_mm:.0f} / {h.at_handover[n].z_mm:+.0f}" for n in names)
        step = "-" if h.handover_step is None else h.handover_step
        print(f"| {h.episode_id} | {h.policy_version} | {step} | {h.reason or '-'} | {h.success} | {where} |")
    summary = summarise(handovers)
    print("\nBy why the person stepped in: episodes, successes after it, median step; median xy / z (mm) to each")
    print("object at the handover; median closest xy (mm) the policy came to each before it; median xy / z of its")
    print(f"lowest point within {DESCENT_RADIUS_MM:g} mm of each (a grasp or a press)")
    for key, group in summary.items():
        where = ", ".join(f"{n} {v['xy_mm']:.0f} / {v['z_mm']:+.0f}" for n, v in group["median_at_handover"].items())
        closest = ", ".join(f"{n} {v:.0f}" for n, v in group["median_closest_xy_mm"].items() if v is not None)
        head = f"{group['episodes']} episodes, {group['successes']} successes, step {group['median_step']:g}"
        low = ", ".join(f"{n} {v['xy_mm']:.0f} / {v['z_mm']:+.0f}" for n, v in group["median_descent"].items())
        print(f"- {key}: {head}; at the handover {where}; closest {closest}; lowest {low}")
    gains = layout_gains(handovers)
    print("\nLayout gain of that lowest point (x, y: 1 follows the object wherever the layout puts it, 0 goes to")
    print("the same place on every layout), over all episodes / the first half / the second half:")
    for name, parts in gains.items():
        text = " / ".join("-" if g is None else f"{g[0]:.2f}, {g[1]:.2f}" for g in parts.values())
        print(f"- {name}: {text}")
    errors = placement_errors(handovers)
    print("\nIts error from the object, median |x|, |y| (mm) and descents, over all / first half / second half:")
    for name, parts in errors.items():
        text = " / ".join("-" if e is None else f"{e[0]:.1f}, {e[1]:.1f} ({e[2]})" for e in parts.values())
        print(f"- {name}: {text}")
    figures = {
        "task": task,
        "run": str(args.run),
        "summary": summary,
        "layout_gain": gains,
        "placement_error": errors,
    }
    write_figures(args.out, {**figures, "episodes": as_json(handovers)})
    return 0
