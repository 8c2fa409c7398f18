"""`graft sim snapshot` and `graft bench sim` run and write their files."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from console.cli import main


def test_snapshot_writes_both_views(tmp_path: Path) -> None:
    out = tmp_path / "snap.png"
    assert main(["sim", "snapshot", "--task", "centrifuge_tube_load", "--out", str(out), "--expert-steps", "3"]) == 0
    picture = np.array(Image.open(out))
    assert picture.shape == (256, 512, 3)


@pytest.mark.slow
def test_bench_sim_writes_json(tmp_path: Path) -> None:
    out = tmp_path / "bench.json"
    assert (
        main(["bench", "sim", "--task", "petri_dish_delid", "--steps", "20", "--mask-frames", "5", "--out", str(out)])
        == 0
    )
    figures = json.loads(out.read_text())["tasks"]["petri_dish_delid"]
    assert figures["steps_per_s_two_views"] > 0 and figures["mask_ms_per_frame"] > 0
