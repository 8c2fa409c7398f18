"""`graft bench locate` end to end on the shipped prior: every feature set probed, figures written."""

from __future__ import annotations

import json

import pytest

from console.cli import main

pytestmark = pytest.mark.slow


def test_locate_bench_probes_every_feature_set(tmp_path, capsys):
    out = tmp_path / "locate.json"
    assert main(["bench", "locate", "--task", "petri_dish_delid", "--episodes", "12", "--out", str(out)]) == 0
    figures = json.loads(out.read_text())
    # The shipped prior's action expert reads keypoints, so they are probed beside the critics' inputs.
    assert {r["features"] for r in figures["rows"]} == {"pooled context", "view tokens", "action expert's keypoints"}
    for row in figures["rows"]:
        assert len(row["r2"]) == len(row["rmse_mm"]) == len(figures["offset_std_mm"]) >= 2
        assert all(v >= 0 for v in row["rmse_mm"])
    assert "| view tokens |" in capsys.readouterr().out
    with pytest.raises(SystemExit, match="no layouts"):
        main(["bench", "locate", "--task", "petri_dish_delid", "--episodes", "2"])
