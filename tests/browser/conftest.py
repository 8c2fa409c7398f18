"""Browser-tier fixtures: the whole console (FastAPI + viser + a tiny live run) on free ports, and headless Chromium."""

from __future__ import annotations

import contextlib
import os
import socket
import threading
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
import uvicorn

from console.live.run_manager import RunError
from console.server.app import create_app
from console.server.settings import ServerSettings
from tests.console.helpers import tiny_manager, wait_for

CHROMIUM = "/usr/bin/chromium"
CHROMIUM_ARGS = [
    "--no-sandbox",
    "--disable-gpu",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--enable-unsafe-swiftshader",
]
# Set to a folder (e.g. docs) to keep the screenshots the tests take.
SCREENSHOT_DIR = os.environ.get("GRAFT_SCREENSHOT_DIR")


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Console:
    def __init__(self, root: Path) -> None:
        self.manager = tiny_manager(root, max_episode_steps=60, learner="thread")  # a test reads its replay
        self.port, self.viser_port = free_port(), free_port()
        settings = ServerSettings(port=self.port, viser_port=self.viser_port)
        self.app = create_app(self.manager, settings)
        self.server = uvicorn.Server(uvicorn.Config(self.app, host="127.0.0.1", port=self.port, log_level="warning"))
        self.thread = threading.Thread(target=self.server.run, daemon=True)
        self.root = root

    @property
    def url(self) -> str:
        return f"http://127.0.0.1:{self.port}"

    @property
    def viser_url(self) -> str:
        return f"http://127.0.0.1:{self.viser_port}"

    def start(self) -> None:
        self.thread.start()
        wait_for(lambda: self.server.started, 30)

    def stop(self) -> None:
        # A run the browser started must not go on stepping beside the tests that follow.
        with contextlib.suppress(RunError):  # it may have finished meanwhile
            self.manager.stop(wait=60)
        self.server.should_exit = True
        self.thread.join(60)


@pytest.fixture(scope="package")
def console(tmp_path_factory):
    if not Path(CHROMIUM).exists():
        pytest.skip("Debian's chromium is not installed (apt-get install -y chromium)")
    c = Console(tmp_path_factory.mktemp("browser"))
    c.start()
    yield c
    c.stop()


@pytest.fixture(scope="package")
def browser(console):
    from playwright.sync_api import sync_playwright

    with sync_playwright() as p:
        b = p.chromium.launch(executable_path=CHROMIUM, headless=True, args=CHROMIUM_ARGS)
        yield b
        b.close()


def screenshot(page, name: str, wait_s: float = 0.0) -> None:
    if wait_s:
        time.sleep(wait_s)
    if SCREENSHOT_DIR:
        page.screenshot(path=str(Path(SCREENSHOT_DIR) / f"console_{name}.png"))


def raise_the_tool(manager, set_goal: Callable[[np.ndarray, np.ndarray], None], attempts: int = 3) -> np.ndarray:
    """Early in a fresh episode, `set_goal(position, wxyz)` 3 cm above the tool; wait until it rises 15 mm.

    A new episode drops the goal (the arm starts elsewhere), and a slow machine may end the episode before the
    arm gets there: then try again in the next one, up to `attempts` episodes. Returns where the tool started.
    """
    for _attempt in range(attempts):
        episode = manager.frame.episode
        wait_for(lambda e=episode: manager.frame.episode > e, 60, 0.005)
        episode = manager.frame.episode
        # Past the episode's first steps: the gizmo's re-seating on the tool (and its echo) come before the goal.
        wait_for(lambda e=episode: manager.frame.episode != e or manager.frame.episode_step >= 3, 10, 0.005)
        if manager.frame.episode != episode:
            continue
        start, quat = manager.frame.tcp_pos.copy(), manager.frame.tcp_quat_wxyz.copy()
        set_goal(start + np.array([0.0, 0.0, 0.03]), quat)
        wait_for(lambda s=start, e=episode: manager.frame.tcp_pos[2] > s[2] + 0.015 or manager.frame.episode != e, 30)
        if manager.frame.episode == episode:
            return start
    raise AssertionError(f"in {attempts} episodes the tool never rose to its goal before the episode ended")


def release(manager) -> None:
    """Hand back for whoever still drives, so a failed test leaves the next one a robot it can take over."""
    owner = manager.driver()["owner"]
    if owner is not None:
        with contextlib.suppress(RunError):
            manager.hand_back(owner)
