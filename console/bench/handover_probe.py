"""Where the policy was when a person took over: a run's logged episodes replayed in the sim.

An episode log holds the seed its episode was reset with and every action that was executed, so the sim
replays it exactly; the replay is checked against the logged robot state at every step and refused if it
drifts (another task version, or a log that is not the run's). At the handover, the first step a person or
the simulated human drove, or at the end of an episode nobody took over, the probe reads where the tool
centre point was against each of the task's objects (`object_positions()`) and why recovery looked
unlikely then (`trouble_reason()`); over the policy's own steps before it, the closest it came to each and
its lowest point near each (where it grasped or pressed). Across episodes, the layout gain says how far
those lowest points follow each object where the layout puts it: the follow bench's gain (the slope of the
TCP's planar position on the object's, per axis; 1: it goes wherever the object is; 0: to the same place
on every layout), read at those points.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from pathlib import Path
from statistics import median

import numpy as np

REPLAY_TOLERANCE = 1e-5  # largest |replayed - logged| robot-state entry accepted (MuJoCo replays bit-exactly)
DESCENT_RADIUS_MM = 50.0  # a descent onto an object: the lowest the TCP came within this planar distance of it


@dataclass
class Offset:
    """The tool centre point against one object, millimetres: planar distance and height above it."""

    xy_mm: float
    z_mm: float
    step: int
    tcp_xy_m: tuple[float, float]  # where the tool centre point was, world x, y


@dataclass
class Handover:
    episode_id: str
    seed: int
    policy_version: int
    length: int
    success: bool
    handover_step: int | None  # the first driven step; None when nobody took over
    reason: str | None  # trouble_reason() at the handover ("late", "in_trouble", "terminal") or None
    at_handover: dict[str, Offset]  # at the handover, or at the episode's last step
    closest: dict[str, Offset]  # over the policy's own steps: the planar closest approach to each object
    descent: dict[str, Offset]  # over them: the lowest point within DESCENT_RADIUS_MM of each (a grasp, a press)
    placed_xy_m: dict[str, tuple[float, float]]  # each object's world x, y at the episode's first step


def _offset(tcp: np.ndarray, target: np.ndarray, step: int) -> Offset:
    d = tcp - target
    xy = (round(float(tcp[0]), 5), round(float(tcp[1]), 5))
    return Offset(round(float(np.hypot(d[0], d[1])) * 1000, 1), round(float(d[2]) * 1000, 1), step, xy)


def replay_handover(task, meta: dict, steps: list[dict]) -> Handover:
    """Replay one logged episode on `task` (a `sim` task, built with render=False) and read its handover."""
    obs, _ = task.reset(seed=int(meta["seed"]))
    handover = next((s["t"] for s in steps if s["intervention"]), None)
    placed = {name: (float(pos[0]), float(pos[1])) for name, pos in task.object_positions().items()}
    closest: dict[str, Offset] = {}
    descent: dict[str, Offset] = {}
    for step in steps if handover is None else steps[: handover + 1]:
        drift = float(np.abs(np.asarray(obs["state"]) - np.asarray(step["state"])).max())
        if drift > REPLAY_TOLERANCE:
            raise ValueError(
                f"episode {meta['episode_id']} does not replay: the robot state differs from the log by {drift:.2e} "
                f"at step {step['t']} (another task version, or a log of another run)"
            )
        if step["t"] == handover:
            break  # the sim now holds the state the person took over in
        tcp = task.arm_state().tcp_pos_world
        for name, pos in task.object_positions().items():
            here = _offset(tcp, pos, step["t"])
            if name not in closest or here.xy_mm < closest[name].xy_mm:
                closest[name] = here
            if here.xy_mm <= DESCENT_RADIUS_MM and (name not in descent or here.z_mm < descent[name].z_mm):
                descent[name] = here
        obs, *_ = task.step(np.asarray(step["action"], dtype=np.float32))
    at_step = len(steps) if handover is None else handover
    tcp = task.arm_state().tcp_pos_world
    at = {name: _offset(tcp, pos, at_step) for name, pos in task.object_positions().items()}
    reason = None if handover is None else task.trouble_reason()
    return Handover(
        episode_id=meta["episode_id"],
        seed=int(meta["seed"]),
        policy_version=int(steps[0]["policy_version"]) if steps else 0,
        length=len(steps),
        success=bool(meta["success"]),
        handover_step=handover,
        reason=reason,
        at_handover=at,
        closest=closest,
        descent=descent,
        placed_xy_m=placed,
    )


def probe_run(run_dir: str | Path, episodes: int | None = None) -> tuple[str, list[Handover]]:
    """(task, handovers) of a run's logged policy episodes, in episode order (the first `episodes`)."""
    import sim
    from graft_core.episode_log import list_episode_logs, read_steps

    folder = Path(run_dir) / "episodes"
    paths = list_episode_logs(folder)[:episodes] if folder.is_dir() else []
    if not paths:
        raise FileNotFoundError(f"no episode logs in {folder}")
    task_name = None
    results: list[Handover] = []
    task = None
    for path in paths:
        meta, steps = read_steps(path)
        if meta.get("is_demonstration"):
            continue
        if task is None:
            task_name = meta["task"]
            task = sim.make(task_name, render=False)
        elif meta["task"] != task_name:
            raise ValueError(f"{path}: task {meta['task']!r} in a run of {task_name!r}")
        results.append(replay_handover(task, meta, steps))
    if task is None:
        raise FileNotFoundError(f"no policy episodes in {folder}")
    return task_name, results


def summarise(handovers: list[Handover]) -> dict:
    """Counts by reason, and per reason the median offsets to each object at the handover."""
    groups: dict[str, list[Handover]] = {}
    for h in handovers:
        key = "not taken over" if h.handover_step is None else h.reason or "no trouble"
        groups.setdefault(key, []).append(h)
    out = {}
    for key, group in sorted(groups.items()):
        names = group[0].at_handover
        out[key] = {
            "episodes": len(group),
            "successes": sum(h.success for h in group),
            "median_step": median(h.handover_step if h.handover_step is not None else h.length for h in group),
            "median_at_handover": {
                n: {
                    "xy_mm": median(h.at_handover[n].xy_mm for h in group),
                    "z_mm": median(h.at_handover[n].z_mm for h in group),
                }
                for n in names
            },
            "median_closest_xy_mm": {
                n: median(xy) if (xy := [h.closest[n].xy_mm for h in group if n in h.closest]) else None for n in names
            },
            "median_descent": {
                n: {"xy_mm": median(h.descent[n].xy_mm for h in hit), "z_mm": median(h.descent[n].z_mm for h in hit)}
                for n in names
                if (hit := [h for h in group if n in h.descent])
            },
        }
    return out


def layout_gain(handovers: list[Handover], name: str) -> list[float] | None:
    """[x, y] gain of the TCP's planar position at its lowest point near object `name` on where the layout
    put the object (`follow_gains`' slope, one object), over the episodes with such a descent; None with
    too few of them for the fit or an object that did not move."""
    from console.bench.follow_probe import follow_gains

    hit = [h for h in handovers if name in h.descent]
    placed = np.array([h.placed_xy_m[name] for h in hit]).reshape(-1, 1, 2)  # (N, 1, 2)
    reached = np.array([h.descent[name].tcp_xy_m for h in hit]).reshape(-1, 2)  # (N, 2)
    if len(hit) == 0 or np.any(placed.std(axis=0) < 1e-6):
        return None
    try:
        gain = follow_gains(reached, placed)  # (1, 2)
    except ValueError:  # too few episodes for the fit
        return None
    return [round(float(g), 3) for g in gain[0]]


def run_parts(handovers: list[Handover]) -> dict[str, list[Handover]]:
    """The run's episodes whole and by half (does it change as the run learns?)."""
    half = len(handovers) // 2
    return {"all": handovers, "first_half": handovers[:half], "second_half": handovers[half:]}


def layout_gains(handovers: list[Handover]) -> dict[str, dict[str, list[float] | None]]:
    """Each object's layout gain over the whole run and over its first and second half of episodes (does
    the grasp come to follow the object as the run learns?)."""
    parts = run_parts(handovers)
    names = handovers[0].placed_xy_m if handovers else {}
    return {n: {part: layout_gain(group, n) for part, group in parts.items()} for n in names}


def placement_errors(handovers: list[Handover]) -> dict[str, dict[str, list[float] | None]]:
    """Per object, over the whole run and its first and second half of episodes: the median |x| and |y|
    (mm) of the lowest point near it from where the layout put it, and how many such descents there were.
    A gain near 1 with an error of millimetres is a press on the right object in the wrong place."""
    parts = run_parts(handovers)
    names = handovers[0].placed_xy_m if handovers else {}
    out: dict[str, dict[str, list[float] | None]] = {}
    for name in names:
        out[name] = {}
        for part, group in parts.items():
            hit = [h for h in group if name in h.descent]
            if not hit:
                out[name][part] = None
                continue
            error = np.abs(
                np.array([h.descent[name].tcp_xy_m for h in hit]) - np.array([h.placed_xy_m[name] for h in hit])
            )  # (N, 2) m
            x_mm, y_mm = np.median(error, axis=0) * 1000
            out[name][part] = [round(float(x_mm), 1), round(float(y_mm), 1), len(hit)]
    return out


def as_json(handovers: list[Handover]) -> list[dict]:
    return [asdict(h) for h in handovers]
