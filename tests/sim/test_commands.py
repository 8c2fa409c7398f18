"""`graft sim snapshot` and `graft bench sim` run and write their files."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from console.cli import main


def _snapshot(out: Path, *extra: str) -> np.ndarray:
    args = ["sim", "snapshot", "--task", "centrifuge_tube_load", "--out", str(out), "--expert-steps", "3", *extra]
    assert main(args) == 0
    return np.array(Image.open(out))


def test_snapshot_writes_both_views(tmp_path: Path, capsys) -> None:
    out = tmp_path / "snap.png"
    picture = _snapshot(out)
    printed = capsys.readouterr().out
    assert picture.shape == (256, 512, 3)  # two 128 px views side by side, upscaled 2x
    assert np.array_equal(picture[::2, ::2], picture[1::2, 1::2])  # each pixel a 2x2 block
    side, wrist = picture[:, :256], picture[:, 256:]
    for half in (side, wrist):
        assert half.std() > 10 and len(np.unique(half.reshape(-1, 3), axis=0)) > 50  # a rendered scene
    assert np.abs(side.astype(int) - wrist.astype(int)).mean() > 10, "the two halves show different cameras"
    # It says what it wrote: the file, the task, the views left to right and the mask colours.
    assert printed.startswith(f"wrote {out}: centrifuge_tube_load, views side | wrist, masks ")
    assert "(red)" in printed
    # The masks are an overlay: without them the same scene is drawn, differing where the masks lie.
    plain = _snapshot(tmp_path / "plain.png", "--no-masks")
    changed = np.any(plain != picture, axis=2).mean()
    assert 0.001 < changed < 0.9, changed


@pytest.mark.slow
def test_bench_sim_writes_json(tmp_path: Path, capsys) -> None:
    out = tmp_path / "bench.json"
    assert (
        main(["bench", "sim", "--task", "petri_dish_delid", "--steps", "20", "--mask-frames", "5", "--out", str(out)])
        == 0
    )
    payload = json.loads(out.read_text())
    assert payload["steps"] == 20 and payload["image_size"] == 128 and list(payload["tasks"]) == ["petri_dish_delid"]
    figures = payload["tasks"]["petri_dish_delid"]
    rates = ("steps_per_s_no_render", "steps_per_s_two_views", "mask_ms_per_frame", "noisy_mask_ms_per_frame")
    assert all(np.isfinite(figures[key]) and figures[key] > 0 for key in rates), figures
    # The derived figures follow from the measured rate: ms per rendered step, and the minutes that a
    # 45-minute run's 27 000 steps take at it.
    assert figures["ms_per_step_two_views"] == pytest.approx(1e3 / figures["steps_per_s_two_views"])
    assert figures["minutes_for_27000_steps"] == pytest.approx(27_000 / figures["steps_per_s_two_views"] / 60)
    # The printed table holds the same figures.
    row = next(line for line in capsys.readouterr().out.splitlines() if line.startswith("petri_dish_delid"))
    printed = [float(v) for v in row.split()[1:]]
    expected = [
        figures[key]
        for key in (
            "steps_per_s_no_render",
            "steps_per_s_two_views",
            "ms_per_step_two_views",
            "mask_ms_per_frame",
            "noisy_mask_ms_per_frame",
            "minutes_for_27000_steps",
        )
    ]
    assert printed == pytest.approx(expected, rel=0.01, abs=0.01)
