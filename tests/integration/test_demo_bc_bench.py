"""`graft bench demo-bc` end to end on the shipped prior: clone one demonstration, evaluate, write the rows."""

from __future__ import annotations

import json

import pytest

from console.cli import main
from console.run.demos import record_demos

pytestmark = pytest.mark.slow

TASK = "petri_dish_delid"


def test_demo_bc_bench_evaluates_before_and_after_each_step_count(tmp_path, capsys):
    record_demos(TASK, 1, tmp_path / "demos", seed=0, proposals="none")
    out = tmp_path / "demo_bc.json"
    args = ["bench", "demo-bc", "--task", TASK, "--demos", str(tmp_path / "demos"), "--steps", "2", "1"]
    assert main([*args, "--episodes", "1", "--out", str(out)]) == 0
    figures = json.loads(out.read_text())
    assert [r["step"] for r in figures["rows"]] == [0, 1, 2]  # step counts sorted, the prior first
    assert figures["rows"][0]["bc_loss"] is None and figures["rows"][2]["bc_loss"] > 0
    for row in figures["rows"]:
        assert row["episodes"] == 1 and row["successes"] + sum(row["failure_modes"].values()) == 1
    assert "| 2 |" in capsys.readouterr().out


def test_demo_bc_bench_refuses_an_empty_folder(tmp_path):
    with pytest.raises(SystemExit, match="no demonstrations"):
        main(["bench", "demo-bc", "--task", TASK, "--demos", str(tmp_path), "--episodes", "1"])
