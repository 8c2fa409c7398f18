"""`graft bench success` bookkeeping: config checks, finished cells, and the tables built from them."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest
from PIL import Image

import sim
from console.bench.success import (
    SETTINGS_FILE,
    SuccessBenchConfig,
    cell_dir,
    changed_settings,
    check_config,
    finished_cells,
    learning_settings,
    portable_path,
    prior_identity,
    run_cell,
)
from console.bench.success_report import (
    adaptation_table,
    compute_table,
    grounding_table,
    markdown_table,
    mean_ci,
    write_report,
)
from console.cli import main


def _cell(method, task, seed, final10, eval_rate, share=0.2, chance=0.1, updates=300, hz=75.0):
    return {
        "task": task,
        "method": method,
        "seed": seed,
        "final10_successes": final10,
        "final10_episodes": 10,
        "eval_success_rate": eval_rate,
        "grounding": {"side": share, "wrist": share / 2},
        "grounding_chance": {"side": chance, "wrist": chance},
        "learner_updates": updates,
        "loop_hz": hz,
        # the default protocol: the full budget, 8x sim speed caught up to 1 s, 50 evaluation episodes
        "budget": {"env_steps": 27_000, "minutes": None},
        "time_compression": 8.0,
        "catch_up_s": 1.0,
        "eval_episodes": 50,
        "task_version": sim.TASKS[task].version,
    }


def _cell_folder(cfg, task, method, seed=0):
    folder = cell_dir(cfg, task, method, seed)
    folder.mkdir(parents=True)
    return folder


def _recorded_cell(cfg, method, task, seed=0):
    """A finished cell as this code, prior and settings would record it."""
    cell = {**_cell(method, task, seed, 1, 0.1), **prior_identity(cfg.prior_dir)}
    return {**cell, "settings": learning_settings(method)}


def _cfg(tmp_path, **kw):
    return SuccessBenchConfig(out_dir=tmp_path, methods=("rl-cp", "graft"), tasks=("liquid_transfer",), **kw)


def test_mean_ci_uses_student_t_over_seeds():
    mean, half = mean_ci([0.2, 0.4, 0.6])
    assert mean == pytest.approx(0.4)
    assert half == pytest.approx(4.303 * 0.2 / 3**0.5)
    assert mean_ci([0.5]) == (0.5, 0.0)


def test_tables_report_each_method_from_its_cells(tmp_path):
    cfg = _cfg(tmp_path, seeds=(0, 1))
    cells = [
        _cell("rl-cp", "liquid_transfer", 0, 2, 0.1, updates=400, hz=70.0),
        _cell("rl-cp", "liquid_transfer", 1, 4, 0.3, updates=200, hz=80.0),
        _cell("graft", "liquid_transfer", 0, 9, 0.8, share=0.5, chance=0.1),
    ]
    table = markdown_table(cfg, cells)
    rl_cp = next(line for line in table.splitlines() if line.startswith("| rl-cp"))
    assert "30 ± " in rl_cp and "20 ± " in rl_cp  # final-10 mean 30 %, eval mean 20 %
    assert "9/10 (90.0%)" in rl_cp  # the paper's liquid-transfer figure for RL-CP
    graft = next(line for line in table.splitlines() if line.startswith("| graft"))
    assert "| 90 / 80 [80] |" in graft  # one seed: no interval; the paper's 8/10 on liquid transfer beside it
    grounding = grounding_table(cfg, cells)
    assert "side 50.0 (10.0)" in grounding and "5.00" in grounding  # 50 % inside vs 10 % chance
    compute = compute_table(cfg, cells)
    assert "300 / 75" in next(line for line in compute.splitlines() if line.startswith("| rl-cp"))
    assert "Machines: not recorded (3 cells)." in compute
    cells[0]["machine"] = {"cpu": "AMD EPYC", "cores": 2, "bf16": False}
    assert "not recorded (2 cells); AMD EPYC, 2 cores, bf16 no (1 cells)" in compute_table(cfg, cells)
    assert "Wall time" not in compute_table(cfg, cells)  # no cell records its sitting
    cells[0]["sitting"] = {"wall_s": 5400.0, "cpu_steal_share": 0.3, "resumed": False}
    cells[1]["sitting"] = {"wall_s": 1800.0, "cpu_steal_share": None, "resumed": True}
    compute = compute_table(cfg, cells)
    assert "of the 2 cells that record it: 2.00 h (CPU time taken by the host meanwhile: 30 %)" in compute
    assert "1 of them resumed, timed from the resume" in compute


def test_a_cell_records_the_machine_it_ran_on():
    import os

    from console.bench.success import machine_summary
    from graft_core.precision import bf16_autocast_is_fast

    machine = machine_summary()
    assert machine["cores"] == os.cpu_count() and machine["bf16"] == bf16_autocast_is_fast("cpu")
    assert isinstance(machine["cpu"], str) and machine["cpu"]


def test_per_cell_table_splits_training_at_the_first_publication(tmp_path):
    cfg = _cfg(tmp_path, seeds=(0,))
    folder = _cell_folder(cfg, "liquid_transfer", "rl-cp")
    episodes = [(0, True), (0, False), (0, True), (1, False), (2, True), (3, False), (3, False)]
    rows = [
        {"kind": "episode", "episode": i, "policy_version": v, "autonomous_success": ok}
        for i, (v, ok) in enumerate(episodes)
    ]
    rows.insert(2, {"kind": "learner", "iteration": 20})  # learner reports are not episodes
    (folder / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
    cell = {
        **_cell("rl-cp", "liquid_transfer", 0, 1, 0.2, updates=120),
        "eval_episodes": 50,
        "eval_failure_modes": {"timeout": 5, "collision": 30, "misalignment": 4, "premature release": 1},
        "machine": {"cpu": "AMD EPYC", "cores": 2, "bf16": False},
    }
    no_log = {**_cell("graft", "liquid_transfer", 0, 0, 0.0), "eval_episodes": 50, "eval_failure_modes": {}}
    table = adaptation_table(cfg, [cell, no_log]).splitlines()
    assert (
        table[-2] == "| PL | rl-cp | 0 | no | 120 | 2 / 3 | 1 / 4 | 10/50 (collision 30, timeout 5, misalignment 4) |"
    )
    assert table[-1] == "| PL | graft | 0 | n/r | 300 | n/a | n/a | 0/50 |"


def test_overall_pairs_tasks_by_seed_and_skips_seeds_missing_a_task(tmp_path):
    cfg = SuccessBenchConfig(
        out_dir=tmp_path, methods=("graft",), tasks=("petri_dish_delid", "liquid_transfer"), seeds=(0, 1, 2)
    )
    cells = [
        _cell("graft", "petri_dish_delid", 0, 10, 1.0),
        _cell("graft", "petri_dish_delid", 2, 0, 0.0),
        _cell("graft", "liquid_transfer", 1, 6, 0.6),  # seed 1 lacks the Petri dish: not in the overall
        _cell("graft", "liquid_transfer", 2, 4, 0.2),
    ]
    row = next(line for line in markdown_table(cfg, cells).splitlines() if line.startswith("| graft"))
    overall = row.split(" | ")[3]
    # Only seed 2 has both tasks: final 10 (0 + 40) / 2 = 20 %, evaluation (0 + 20) / 2 = 10 %; one seed, no interval.
    assert overall == "20 / 10"


@pytest.mark.slow  # 3.8 s of the fast tier's minute
def test_write_report_keeps_partial_results_and_report_only_reads_them(tmp_path, capsys):
    cfg = _cfg(tmp_path, seeds=(0,))
    cell = {
        **_cell("rl-cp", "liquid_transfer", 0, 3, 0.25),
        **prior_identity(cfg.prior_dir),
        "settings": learning_settings("rl-cp"),
    }
    folder = _cell_folder(cfg, "liquid_transfer", "rl-cp")
    (folder / "cell.json").write_text(json.dumps(cell))
    rows = [
        {
            "kind": "episode",
            "env_steps": 600 * i,
            "rolling_success": i / 10,
            "intervention_rate": 0.5,
            "episode_length": 40,
            "policy_version": i // 2,
            "autonomous_success": i > 5,
        }
        for i in range(1, 11)
    ]
    (folder / "metrics.jsonl").write_text("".join(json.dumps(row) + "\n" for row in rows))
    assert finished_cells(cfg) == [cell]
    text = write_report(cfg, finished_cells(cfg))
    assert text.startswith("1 of 2 cells finished")
    # Each method's own frozen start from the shipped prior stands in its row (rl-cp on liquid transfer: 0/50).
    rl_cp = next(line for line in text.splitlines() if line.startswith("| rl-cp"))
    assert rl_cp.endswith("| 0; 0 |") and "Prior, frozen (PL; overall)" in text
    assert (tmp_path / "table.md").read_text().strip() == text
    assert json.loads((tmp_path / "cells.json").read_text()) == [cell]
    with Image.open(tmp_path / "curves.png") as png:
        picture = np.asarray(png.convert("RGB")).astype(int)
    height, width, _ = picture.shape
    # Three rows of plots over one column per task: one task gives a tall picture of a sensible size.
    assert len(cfg.tasks) == 1 and 1.5 < height / width < 2.5 and 300 <= width <= 2000, (width, height)
    assert (picture.min(axis=2) < 200).mean() > 0.01, "a blank picture"  # axes, ticks and labels are drawn
    # The finished cell's curves are drawn in its method's colour (rl-cp is the first method: C0, at alpha 0.8).
    curve = 0.8 * np.array([0x1F, 0x77, 0xB4]) + 0.2 * 255
    assert (np.abs(picture - curve).max(axis=2) < 25).sum() > 100, "no curve of the finished cell"
    args = ["bench", "success", "--out", str(tmp_path), "--methods", "rl-cp", "graft"]
    assert main([*args, "--tasks", "liquid_transfer", "--seeds", "0", "--report-only"]) == 0
    assert "1 of 2 cells finished" in capsys.readouterr().out


def test_unknown_method_or_task_is_refused_before_any_cell(tmp_path):
    with pytest.raises(ValueError, match="unknown or no methods"):
        check_config(SuccessBenchConfig(out_dir=tmp_path, methods=("rl-xx",)))
    with pytest.raises(ValueError, match="unknown or no tasks"):
        check_config(SuccessBenchConfig(out_dir=tmp_path, tasks=("mop_floor",)))
    with pytest.raises(SystemExit, match="unknown or no tasks"):
        main(["bench", "success", "--out", str(tmp_path), "--tasks", "mop_floor"])
    assert not (tmp_path / "runs").exists()


def test_run_specs_name_paths_relative_to_the_checkout(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "graft_core" / "assets").mkdir(parents=True)
    assert portable_path(tmp_path / "graft_core" / "assets" / "prior") == "graft_core/assets/prior"
    assert portable_path("results/success/demos/x") == "results/success/demos/x"
    outside = tmp_path.parent / "elsewhere"
    assert portable_path(outside) == str(outside.resolve())


def test_a_cell_from_another_prior_or_other_settings_is_refused_not_mixed_in(tmp_path):
    prior = tmp_path / "prior"
    prior.mkdir()
    (prior / "model.safetensors").write_bytes(b"weights of the new prior")
    (prior / "config.json").write_text('{"model": {}}')
    cfg = SuccessBenchConfig(out_dir=tmp_path / "out", prior_dir=prior)
    folder = _cell_folder(cfg, "liquid_transfer", "graft")
    settings = learning_settings("graft")
    same = {**_cell("graft", "liquid_transfer", 0, 1, 0.1), **prior_identity(prior), "settings": settings}
    other_q = {**settings, "learner": {**settings["learner"], "lambda_q": 0.1}}
    for stale, message in (
        ({"prior": "0" * 16}, "give the new prior its own --out"),
        ({"prior_config": "0" * 16}, "made from prior_config 0+, not the current"),
        ({"settings": other_q}, r"other learning settings \(learner.lambda_q\)"),
        ({"settings": {**settings, "method": "rl-cp"}}, r"\(method\)"),
        ({"settings": None}, "no settings recorded"),
    ):
        (folder / "cell.json").write_text(json.dumps({**same, **stale}))
        with pytest.raises(RuntimeError, match=message):
            run_cell(cfg, "liquid_transfer", "graft", 0, progress=False)
    (folder / "cell.json").write_text(json.dumps(same))
    assert run_cell(cfg, "liquid_transfer", "graft", 0, progress=False) == same
    # A setting added after the cell was made (so not recorded in it) is not a change.
    older = {**settings, "learner": {k: v for k, v in settings["learner"].items() if k != "critic_action_noise"}}
    (folder / "cell.json").write_text(json.dumps({**same, "settings": older}))
    assert run_cell(cfg, "liquid_transfer", "graft", 0, progress=False)["settings"] == older
    # A cell made before the prior's config was fingerprinted is judged by its weights alone.
    weights_only = {k: v for k, v in same.items() if k != "prior_config"}
    (folder / "cell.json").write_text(json.dumps(weights_only))
    assert run_cell(cfg, "liquid_transfer", "graft", 0, progress=False) == weights_only


def test_the_command_adapts_the_prior_it_is_given_and_refuses_a_folder_without_one(tmp_path, capsys):
    import shutil

    from graft_core.checkpoint import DEFAULT_PRIOR_DIR

    args = ["bench", "success", "--out", str(tmp_path / "out"), "--tasks", "liquid_transfer", "--methods", "graft"]
    with pytest.raises(SystemExit, match="no prior at"):
        main([*args, "--prior", str(tmp_path / "missing"), "--report-only"])
    tuned = tmp_path / "tuned"
    shutil.copytree(DEFAULT_PRIOR_DIR, tuned)
    (tuned / "config.json").write_text((tuned / "config.json").read_text().replace('"meta": {', '"meta": {"x": 1, ', 1))
    cfg = SuccessBenchConfig(out_dir=tmp_path / "out", methods=("graft",), tasks=("liquid_transfer",), seeds=(0,))
    _cell_folder(cfg, "liquid_transfer", "graft")
    (cell_dir(cfg, "liquid_transfer", "graft", 0) / "cell.json").write_text(
        json.dumps(_recorded_cell(cfg, "graft", "liquid_transfer"))
    )
    assert main([*args, "--seeds", "0", "--report-only"]) == 0  # the shipped prior's cell
    with pytest.raises(RuntimeError, match="prior_config"):  # made from the shipped prior, not the one given
        main([*args, "--seeds", "0", "--prior", str(tuned), "--report-only"])


def test_an_interrupted_cell_resumes_only_under_the_settings_it_started_with(tmp_path):
    cfg = SuccessBenchConfig(out_dir=tmp_path)
    folder = _cell_folder(cfg, "petri_dish_delid", "rl-cp")
    started = learning_settings("rl-cp")
    started["learner"]["lambda_gen"] = 1.0
    (folder / SETTINGS_FILE).write_text(json.dumps(started))
    with pytest.raises(
        RuntimeError, match=r"settings.json was made under other learning settings \(learner.lambda_gen\)"
    ):
        run_cell(cfg, "petri_dish_delid", "rl-cp", 0, progress=False)
    assert not (folder / "cell.json").exists()


def test_a_cell_made_under_another_budget_sim_speed_pacing_or_evaluation_is_refused(tmp_path):
    cfg = SuccessBenchConfig(out_dir=tmp_path)
    folder = _cell_folder(cfg, "liquid_transfer", "graft")
    same = _recorded_cell(cfg, "graft", "liquid_transfer")
    for other, message in (
        ({"budget": {"env_steps": 1_500, "minutes": None}}, r"budget_steps 1500 \(now 27000\)"),
        ({"time_compression": 4.0}, r"time_compression 4.0 \(now 8.0\)"),
        ({"catch_up_s": 0.0}, r"catch_up_s 0.0 \(now 1.0\)"),
        ({"paced_updates_per_env_step": 0.05}, r"updates_per_env_step 0.05 \(now None\)"),
        ({"simulated_human": False}, r"simulated_human False \(now True\)"),
        ({"eval_episodes": 5}, r"eval_episodes 5 \(now 50\)"),
    ):
        (folder / "cell.json").write_text(json.dumps({**same, **other}))
        with pytest.raises(RuntimeError, match=r"another protocol \(" + message):
            run_cell(cfg, "liquid_transfer", "graft", 0, progress=False)
        with pytest.raises(RuntimeError, match="another protocol"):
            finished_cells(SuccessBenchConfig(out_dir=tmp_path, methods=("graft",), tasks=("liquid_transfer",)))
    (folder / "cell.json").write_text(json.dumps(same))
    assert run_cell(cfg, "liquid_transfer", "graft", 0, progress=False) == same
    # A cell from before the pacing was recorded was step-paced: it belongs to a catch_up_s 0 table.
    step_paced = {k: v for k, v in same.items() if k != "catch_up_s"}
    (folder / "cell.json").write_text(json.dumps(step_paced))
    with pytest.raises(RuntimeError, match=r"catch_up_s 0.0 \(now 1.0\)"):
        run_cell(cfg, "liquid_transfer", "graft", 0, progress=False)
    assert run_cell(dataclasses.replace(cfg, catch_up_s=0.0), "liquid_transfer", "graft", 0, progress=False)
    # A cell whose loop waited for the learner belongs to a table of its own pacing only.
    paced = {**same, "paced_updates_per_env_step": 0.05}
    (folder / "cell.json").write_text(json.dumps(paced))
    assert run_cell(dataclasses.replace(cfg, updates_per_env_step=0.05), "liquid_transfer", "graft", 0, progress=False)
    # A cell trained with nobody stepping in belongs to a table without the simulated human only.
    (folder / "cell.json").write_text(json.dumps({**same, "simulated_human": False}))
    assert run_cell(dataclasses.replace(cfg, simulated_human=False), "liquid_transfer", "graft", 0, progress=False)
    with pytest.raises(ValueError, match="updates_per_env_step must be positive"):
        check_config(dataclasses.replace(cfg, updates_per_env_step=0.0))


def test_an_interrupted_cell_resumes_only_under_the_budget_sim_speed_and_pacing_it_started_with(tmp_path):
    cfg = SuccessBenchConfig(out_dir=tmp_path)
    folder = _cell_folder(cfg, "petri_dish_delid", "rl-cp")
    (folder / SETTINGS_FILE).write_text(json.dumps(learning_settings("rl-cp")))
    (folder / "budget.json").write_text(json.dumps({"env_steps": 1_500, "minutes": None}))  # a quick cell
    (folder / "run.json").write_text(json.dumps({"realtime_hz": 80.0, "catch_up_s": 1.0}))
    with pytest.raises(RuntimeError, match=r"another protocol \(budget_steps 1500 \(now 27000\)\)"):
        run_cell(cfg, "petri_dish_delid", "rl-cp", 0, progress=False)
    (folder / "budget.json").write_text(json.dumps({"env_steps": 27_000, "minutes": None}))
    (folder / "run.json").write_text(json.dumps({"realtime_hz": 40.0, "catch_up_s": 1.0}))
    with pytest.raises(RuntimeError, match=r"time_compression 4.0 \(now 8.0\)"):
        run_cell(cfg, "petri_dish_delid", "rl-cp", 0, progress=False)
    (folder / "run.json").write_text(json.dumps({"realtime_hz": 80.0}))  # started step-paced
    with pytest.raises(RuntimeError, match=r"catch_up_s 0.0 \(now 1.0\)"):
        run_cell(cfg, "petri_dish_delid", "rl-cp", 0, progress=False)
    (folder / "run.json").write_text(json.dumps({"realtime_hz": 80.0, "catch_up_s": 1.0, "simulated_human": False}))
    with pytest.raises(RuntimeError, match=r"simulated_human False \(now True\)"):
        run_cell(cfg, "petri_dish_delid", "rl-cp", 0, progress=False)
    assert json.loads((folder / "budget.json").read_text())["env_steps"] == 27_000, "the budget was rewritten"


def test_a_cell_from_an_earlier_version_of_its_task_is_refused(tmp_path):
    assert sim.TASKS["centrifuge_tube_load"].version == 2  # its simulated human's cue changed
    cfg = SuccessBenchConfig(out_dir=tmp_path)
    folder = _cell_folder(cfg, "centrifuge_tube_load", "graft")
    cell = _recorded_cell(cfg, "graft", "centrifuge_tube_load")
    del cell["task_version"]
    (folder / "cell.json").write_text(json.dumps(cell))  # made before tasks had versions: version 1
    with pytest.raises(RuntimeError, match=r"task_version 1 \(now 2\)"):
        run_cell(cfg, "centrifuge_tube_load", "graft", 0, progress=False)
    (folder / "cell.json").write_text(json.dumps({**cell, "task_version": 2}))
    assert run_cell(cfg, "centrifuge_tube_load", "graft", 0, progress=False)["task_version"] == 2
    # An interrupted cell that started under version 1 does not finish under version 2.
    started = _cell_folder(cfg, "centrifuge_tube_load", "rl-cp")
    (started / SETTINGS_FILE).write_text(json.dumps(learning_settings("rl-cp")))
    with pytest.raises(RuntimeError, match=r"task_version 1 \(now 2\)"):
        run_cell(cfg, "centrifuge_tube_load", "rl-cp", 0, progress=False)


@pytest.mark.slow  # 1.3 s of the fast tier's minute
def test_the_quick_bench_writes_elsewhere_than_the_committed_table(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    assert main(["bench", "success", "--quick", "--report-only"]) == 0
    assert (tmp_path / "runs" / "success_quick" / "table.md").exists()
    assert not (tmp_path / "results").exists()
    assert "runs/success_quick" in capsys.readouterr().out


def test_changed_settings_names_each_difference():
    current = {"method": "graft", "learner": {"lambda_q": 1.0, "q_warmup": 0}}
    assert changed_settings(current, current) == []
    assert changed_settings({"method": "graft", "learner": {"lambda_q": 0.5, "q_warmup": 3}}, current) == [
        "learner.lambda_q",
        "learner.q_warmup",
    ]
    # A setting that no longer exists (removed or renamed) is a change too.
    assert changed_settings({"learner": {"lambda_q": 1.0, "old_knob": 2}, "gone": 1}, current) == [
        "learner.old_knob",
        "gone",
    ]


def test_a_resumed_bench_reports_every_finished_cell_and_only_after_cells_it_trains(tmp_path, monkeypatch):
    import console.bench.success as bench

    cfg = SuccessBenchConfig(out_dir=tmp_path, methods=("rl-cp", "graft"), tasks=("liquid_transfer",), seeds=(0, 1))
    for method, seed in (("rl-cp", 0), ("graft", 1)):  # finished in an earlier sitting, one of them late in the grid
        _cell_folder(cfg, "liquid_transfer", method, seed).joinpath("cell.json").write_text(
            json.dumps(_recorded_cell(cfg, method, "liquid_transfer", seed))
        )
    real_run_cell = bench.run_cell

    def fake_run_cell(cfg, task, method, seed, progress=True):
        done = cell_dir(cfg, task, method, seed) / "cell.json"
        if not done.exists():  # "train" it: write what a finished cell records
            done.parent.mkdir(parents=True, exist_ok=True)
            done.write_text(json.dumps(_recorded_cell(cfg, method, task, seed)))
        return real_run_cell(cfg, task, method, seed, progress)

    monkeypatch.setattr(bench, "run_cell", fake_run_cell)
    reports = []
    cells = bench.run_all(cfg, progress=False, on_cell=reports.append)
    assert [(c["method"], c["seed"]) for c in cells] == [("rl-cp", 0), ("graft", 0), ("rl-cp", 1), ("graft", 1)]
    # Two cells trained in this sitting, so two reports; the first already holds the late finished cell.
    assert [len(r) for r in reports] == [3, 4]
    assert ("graft", 1) in [(c["method"], c["seed"]) for c in reports[0]]


def test_a_study_piece_set_on_top_of_the_recipe_is_recorded_reported_and_kept_apart(tmp_path, capsys):
    plain = _cfg(tmp_path, seeds=(0,), recipe="stable")
    piece = dataclasses.replace(plain, overrides={"learner": {"lambda_q": 0.0}})
    settings = learning_settings("graft", "stable", piece.overrides)
    assert settings["learner"]["lambda_q"] == 0.0 and settings["recipe"] == "stable"
    assert settings["learner"]["critic_warmup"] == learning_settings("graft", "stable")["learner"]["critic_warmup"]
    folder = _cell_folder(piece, "liquid_transfer", "graft")
    cell = {**_cell("graft", "liquid_transfer", 0, 1, 0.1), **prior_identity(piece.prior_dir), "settings": settings}
    (folder / "cell.json").write_text(json.dumps(cell))
    assert finished_cells(piece) == [cell]
    with pytest.raises(RuntimeError, match=r"other learning settings \(learner.lambda_q\)"):
        finished_cells(plain)  # the recipe without the piece does not take the piece's cell
    assert "Recipe: `stable` with learner.lambda_q=0.0." in write_report(piece, finished_cells(piece))
    args = ["bench", "success", "--out", str(tmp_path), "--methods", "rl-cp", "graft", "--tasks", "liquid_transfer"]
    assert main([*args, "--seeds", "0", "--recipe", "stable", "--set", "learner.lambda_q=0", "--report-only"]) == 0
    assert "1 of 2 cells finished" in capsys.readouterr().out
    with pytest.raises(SystemExit, match="unknown setting 'learner.lamda_q'"):
        main([*args, "--recipe", "stable", "--set", "learner.lamda_q=0", "--report-only"])


def test_a_cells_learning_rate_leaves_out_the_time_before_the_first_update():
    from console.bench.success import learning_rate

    rows = [
        {"wall_s": 10.0, "learner": {"iteration": 0.0}},
        {"wall_s": 30.0, "learner": {"iteration": 4.0}},  # learning began during this episode
        {"wall_s": 50.0, "learner": {"iteration": 24.0}},
        {"wall_s": 70.0, "learner": {"iteration": 44.0}},
    ]
    assert learning_rate(rows) == 1.0  # (44 - 4) updates in (70 - 30) s
    assert learning_rate(rows[:2]) == 0.0 and learning_rate([]) == 0.0  # too little to time
