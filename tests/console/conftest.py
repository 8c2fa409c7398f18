"""Fixtures of the console API tests: one live tiny run shared by the module, served by a TestClient."""

from __future__ import annotations

import contextlib

import pytest
from fastapi.testclient import TestClient

from console.live.run_manager import RunError, StartRequest
from console.server.app import create_app
from console.server.settings import ServerSettings
from tests.console.helpers import LOOPBACK, tiny_manager, wait_for, wait_running


@pytest.fixture(scope="package")
def console_root(tmp_path_factory):
    return tmp_path_factory.mktemp("console")


@pytest.fixture(scope="package")
def live(console_root):
    """(client, manager) with a run live; its first episode has finished. Its learner is a thread, so tests can
    read its replay (test_api's own runs, and the core tests, exercise the learner process)."""
    manager = tiny_manager(console_root, learner="thread")
    app = create_app(manager, ServerSettings(), with_viewer=False)
    with TestClient(app, base_url=LOOPBACK) as client:
        manager.start(StartRequest(budget_minutes=30, name="live"))
        try:
            wait_running(manager)
            wait_for(lambda: manager.status().get("episode", 0) >= 1, 60)
            yield client, manager
        finally:
            # Tests after this package must not share the machine (or the GL lock) with a run still stepping.
            with contextlib.suppress(RunError):  # it may have finished meanwhile
                manager.stop(wait=60)
