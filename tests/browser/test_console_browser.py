"""The console in headless Chromium: start a run, take over in the 3D view and by keys, hand back, annotate masks,
download an MCAP; each checked against the episode logs and the live run's replay."""

from __future__ import annotations

import time

import numpy as np
import pytest

from graft_core.episode_log import read_episode, read_proposals
from graft_core.replay.windows import frame_key
from tests.browser.conftest import raise_the_tool, release, screenshot
from tests.console.helpers import wait_for

pytestmark = pytest.mark.browser


def _start_run(console, browser):
    page = browser.new_page(viewport={"width": 1400, "height": 900})
    page.goto(console.url + "/index.html")
    page.fill("#budget", "30")
    page.fill("#name", "browser")
    page.click("#start")
    wait_for(lambda: console.manager.state == "running" and console.manager.frame is not None, 120)
    return page


@pytest.fixture(scope="module")
def dashboard(console, browser):
    page = _start_run(console, browser)
    yield page
    page.close()


def test_viser_view_takes_over_and_hands_back(console, browser, dashboard):
    manager = console.manager
    page = browser.new_page(viewport={"width": 1500, "height": 950})
    try:
        page.goto(console.viser_url)
        take = page.get_by_role("button", name="Take over")
        take.wait_for(timeout=30_000)
        wait_for(lambda: manager.run.runtime.actor.last_chunk is not None, 30)
        wait_for(lambda: len(manager.history()) >= 1, 60)
        screenshot(page, "viser", wait_s=4)
        take.click(force=True)  # the 3D canvas keeps the page busy, so it is never "stable" for Playwright
        owner = wait_for(lambda: manager.driver()["owner"], 10)
        assert owner.startswith("viser-")
        # The gizmo is this tab's only: drive it as its update callback would, then check the arm follows.
        panel = console.app.state.viewer.panels[int(owner.removeprefix("viser-"))]

        def set_goal(goal: np.ndarray, quat: np.ndarray) -> None:
            panel.gizmo.position = goal
            manager.set_goal(owner, goal, quat)

        raise_the_tool(manager, set_goal)
        screenshot(page, "viser_driving", wait_s=1)
        page.get_by_role("button", name="Hand back").click(force=True)
        wait_for(lambda: manager.driver()["owner"] is None, 10)
    finally:
        release(manager)
        page.close()


def test_keys_drive_and_only_those_steps_carry_h1(console, dashboard):
    manager, page = console.manager, dashboard
    episode = manager.status()["episode"]
    wait_for(lambda: manager.status()["episode"] > episode, 60)  # start from a fresh episode
    episode = manager.status()["episode"]
    wait_for(lambda: 2 <= manager.frame.episode_step <= 10, 20, 0.01)
    driven_before = manager.teleop.driven_steps
    page.click("#take")
    wait_for(lambda: manager.driver()["owner"] is not None, 5)
    assert manager.driver()["owner"].startswith("web-")
    for key in ("w", "w", "d", "r"):
        seq = manager.frame.seq
        page.keyboard.press(key)
        wait_for(lambda s=seq: manager.frame.seq > s + 1, 5)
    page.click("#back")
    wait_for(lambda: manager.driver()["owner"] is None, 5)
    driven = manager.teleop.driven_steps - driven_before
    assert manager.status()["episode"] == episode, "the episode must not end while driving"
    wait_for(lambda: manager.status()["episode"] > episode, 60)
    log = console.root / "runs" / "browser" / "episodes" / f"episode_{episode:06d}.mcap"
    record = read_episode(log).record
    steps = np.flatnonzero(record.interventions)
    assert steps.size == driven, "h = 1 on exactly the steps the person drove"
    assert np.all(np.diff(steps) == 1)
    moved = record.actions[steps]
    assert np.any(np.isclose(moved[:, 0], 0.6)) and np.any(np.isclose(moved[:, 1], -0.6))
    assert np.any(np.isclose(moved[:, 2], 0.6))


def test_annotate_masks_saved_and_used(console, browser, dashboard):
    manager = console.manager
    page = browser.new_page(viewport={"width": 1300, "height": 900})
    demos = sorted((console.root / "runs" / "browser" / "demos").glob("*.mcap"))
    name = demos[0].name.removesuffix(".mcap")
    page.goto(f"{console.url}/annotate.html?run=browser&kind=demos&episode={name}")
    canvas = page.locator("#canvas-side")
    canvas.wait_for(timeout=20_000)
    time.sleep(1)
    page.check("input[name=tool][value=box]")
    box = canvas.bounding_box()
    page.mouse.move(box["x"] + 40, box["y"] + 40)
    page.mouse.down()
    page.mouse.move(box["x"] + 150, box["y"] + 120)
    page.mouse.up()
    page.check("input[name=region][value='1']")
    page.check("input[name=tool][value=brush]")
    wrist = page.locator("#canvas-wrist").bounding_box()
    page.mouse.move(wrist["x"] + 200, wrist["y"] + 200)
    page.mouse.down()
    page.mouse.move(wrist["x"] + 260, wrist["y"] + 230)
    page.mouse.up()
    page.fill("#copy-n", "2")
    page.click("#copy")
    screenshot(page, "annotator", wait_s=0.5)
    page.click("#save")
    page.wait_for_function("document.getElementById('msg').textContent.startsWith('saved')", timeout=20_000)
    assert "learner" in page.text_content("#msg")
    saved = read_proposals(demos[0])
    assert {0, 1, 2} <= set(saved)
    side = saved[0].masks[0, 0]  # view side, region 0
    assert saved[0].valid[0, 0] and saved[0].valid[1, 1] and side.max() == 1.0 and side.min() == 0.0
    assert np.array_equal(saved[1].masks, saved[0].masks)
    episode_id = read_episode(demos[0]).record.episode_id
    stored = manager.run.runtime.learner.learner.buffers.frames.proposal_masks(frame_key(episode_id, 0))
    assert np.array_equal(stored.masks, saved[0].masks), "the learner's replay holds the saved masks"
    page.close()


def test_download_mcap_and_read_it_back(console, browser, dashboard, tmp_path):
    page = browser.new_page()
    page.goto(f"{console.url}/episodes.html?run=browser")
    link = page.locator("a.mcap").first
    link.wait_for(timeout=20_000)
    with page.expect_download() as info:
        link.click()
    out = tmp_path / "episode.mcap"
    info.value.save_as(out)
    record = read_episode(out).record
    assert record.actions.shape[1] == 7 and len(record.observations) == record.actions.shape[0] + 1
    screenshot(page, "episodes")
    page.close()


def test_text_from_files_is_never_parsed_as_markup(console, browser, dashboard):
    """A run's spec and an episode's failure mode come from files anyone could hand a researcher."""
    import json
    import shutil

    runs_dir = console.manager.config.runs_dir
    hostile = runs_dir / "hostile"
    (hostile / "episodes").mkdir(parents=True)
    markup = '<img src=x id="injected">'
    (hostile / "run.json").write_text(json.dumps({"task": markup, "method": markup}))
    (runs_dir / "<b>odd").mkdir()  # a folder name no run could have is not listed
    (runs_dir / "<b>odd" / "run.json").write_text("{}")
    try:
        page = browser.new_page()
        page.goto(console.url + "/index.html")
        row = page.locator("#runs tr", has_text="hostile")
        row.wait_for(timeout=15_000)
        assert row.locator("td").nth(1).inner_text() == markup
        assert page.locator("#injected").count() == 0
        assert page.locator("#runs b").count() == 0 and "odd" not in page.locator("#runs").inner_text()
        page.close()
    finally:
        shutil.rmtree(hostile)
        shutil.rmtree(runs_dir / "<b>odd")
