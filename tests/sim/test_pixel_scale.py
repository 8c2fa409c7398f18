"""`sim.pixel_scale` and `graft sim pixels`: the width of a pixel where a task is decided."""

from __future__ import annotations

import math

import numpy as np
import pytest

import sim
from console.cli import main
from sim.pixel_scale import measure, pixel_width_mm


def test_pixel_width_follows_the_pinhole() -> None:
    env = sim.make("pipette_tip_attach", render=False)
    env.reset(seed=0)
    camera = env.model.camera("wrist").id
    axis = -env.data.cam_xmat[camera].reshape(3, 3)[:, 2]
    ahead = env.data.cam_xpos[camera] + 0.2 * axis
    half = math.tan(math.radians(float(env.model.cam_fovy[camera])) / 2)
    assert pixel_width_mm(env.model, env.data, "wrist", ahead, 128) == pytest.approx(2 * 0.2 * half / 128 * 1000)
    # Twice the pixels, half the width; a point off the axis at the same depth has the same width.
    assert pixel_width_mm(env.model, env.data, "wrist", ahead, 256) == pytest.approx(0.2 * half / 128 * 1000)
    side_step = np.cross(axis, [0.0, 0.0, 1.0])
    off_axis = ahead + 0.03 * side_step / np.linalg.norm(side_step)
    assert pixel_width_mm(env.model, env.data, "wrist", off_axis, 128) == pytest.approx(2 * 0.2 * half / 128 * 1000)
    assert math.isnan(pixel_width_mm(env.model, env.data, "wrist", env.data.cam_xpos[camera] - 0.1 * axis, 128))
    env.close()


def test_pipette_tolerance_is_below_a_pixel(capsys) -> None:
    rows = measure("pipette_tip_attach", seeds=1)
    assert set(rows) >= {"tip0", "tip1", "tip2", "tip_rack"}
    # The expert seats the middle tip: it comes within a millimetre of it, 14 mm (the spacing) from the others.
    assert rows["tip1"]["nearest_mm"] < 1.5
    assert rows["tip0"]["nearest_mm"] == pytest.approx(14.0, abs=1.0)
    for view in ("side", "wrist"):
        assert 1.0 < rows["tip1"][f"{view}_mm_per_px"] < 2.5  # the 1 mm tolerance is under one pixel
    assert main(["sim", "pixels", "--task", "pipette_tip_attach", "--seeds", "1"]) == 0
    printed = capsys.readouterr().out.splitlines()
    assert printed[0] == "pipette_tip_attach, 128 px views, medians over 1 expert episodes"
    tip1 = next(line.split() for line in printed if line.startswith("tip1"))
    assert [float(v) for v in tip1[1:]] == pytest.approx(
        [rows["tip1"][key] for key in ("nearest_mm", "side_mm_per_px", "wrist_mm_per_px")], abs=0.05
    )


def test_scale_refuses_no_seeds() -> None:
    with pytest.raises(SystemExit, match="at least 1"):
        main(["sim", "pixels", "--task", "pipette_tip_attach", "--seeds", "0"])
