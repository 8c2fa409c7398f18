"""The 3D view's transform gizmo, moved through viser's own browser client: the goal it sets drives the robot.

The viser page in headless Chromium takes over with its button. A drag of the gizmo is then sent the way the
page's viser client sends one: drag-start, update and drag-end messages, msgpack-encoded, on the client's own
websocket (it lives in the client's web worker; the test picks up that socket when the worker next sends,
the take-over click), so the viser server decodes them, moves its gizmo handle and fires the panel's update
callback. The robot's commanded goal must become the gizmo's pose, and the tool must head there.
"""

from __future__ import annotations

import contextlib

import msgspec
import numpy as np
import pytest

from console.live.run_manager import RunError, StartRequest
from tests.browser.conftest import raise_the_tool, release
from tests.console.helpers import wait_for

pytestmark = pytest.mark.browser

GIZMO = "/drive_gizmo"


@pytest.fixture(scope="module")
def running(console):
    """A live run: the one the dashboard tests started, or one of this module's own (stopped at its end)."""
    manager = console.manager
    own = manager.state not in ("running", "paused")
    if own:
        manager.start(StartRequest(budget_minutes=30, name="gizmo"))
    wait_for(lambda: manager.state == "running" and manager.frame is not None, 120)
    yield manager
    if own:
        with contextlib.suppress(RunError):  # it may have finished meanwhile
            manager.stop(wait=60)


# Run in the client's worker: the next message it sends names the socket it sends on.
CATCH_SOCKET = """() => {
    const send = WebSocket.prototype.send;
    WebSocket.prototype.send = function (data) { self.__viserSocket = this; return send.call(this, data); };
}"""
SEND = "(bytes) => self.__viserSocket.send(new Uint8Array(bytes))"


def viser_worker(page):
    """The web worker that holds the viser client's websocket."""
    wait_for(lambda: page.workers, 30)
    for worker in page.workers:
        if worker.evaluate("() => typeof WebSocket !== 'undefined'"):
            return worker
    raise AssertionError(f"no worker of {[w.url for w in page.workers]} can hold a websocket")


def gizmo_drag(client_id: str, position: np.ndarray, wxyz: np.ndarray) -> list[bytes]:
    """What the viser client sends for one drag of the gizmo to `position`, `wxyz`."""
    return [
        viser_message("TransformControlsDragStartMessage", name=GIZMO, owner=client_id),
        viser_message(
            "TransformControlsUpdateMessage",
            name=GIZMO,
            wxyz=[float(x) for x in wxyz],
            position=[float(x) for x in position],
            owner=client_id,
        ),
        viser_message("TransformControlsDragEndMessage", name=GIZMO, owner=client_id),
    ]


def viser_message(kind: str, **fields) -> bytes:
    """A client -> server viser message as its browser client encodes one: msgpack, named by its type."""
    return msgspec.msgpack.encode({"type": kind, **fields})


def test_a_gizmo_drag_from_the_viser_client_sets_the_goal_and_the_arm_follows(console, browser, running):
    manager = running
    page = browser.new_page(viewport={"width": 1400, "height": 900})
    try:
        page.goto(console.viser_url)
        take = page.get_by_role("button", name="Take over")
        take.wait_for(timeout=30_000)
        worker = viser_worker(page)
        worker.evaluate(CATCH_SOCKET)
        take.click(force=True, timeout=90_000)  # the 3D canvas keeps the page busy: never "stable", slow to answer
        owner = wait_for(lambda: manager.driver()["owner"], 10)
        assert owner.startswith("viser-")
        client_id = owner.removeprefix("viser-")
        panel = console.app.state.viewer.panels[int(client_id)]
        wait_for(lambda: panel.gizmo.visible, 10)  # shown to the driver, seated on the tool
        teleop = manager.teleop

        wait_for(lambda: worker.evaluate("() => self.__viserSocket !== undefined"), 10)

        def drag(goal: np.ndarray, quat: np.ndarray) -> None:
            for message in gizmo_drag(client_id, goal, quat):
                worker.evaluate(SEND, list(message))
            # (The page's client may itself report the gizmo where it was seated, on the tool, before the drag.)
            wait_for(lambda: teleop._goal is not None and np.allclose(teleop._goal[0], goal, atol=1e-6), 10, 0.005)
            goal_pos, goal_quat = teleop._goal
            np.testing.assert_allclose(goal_pos, goal, atol=1e-9)  # the commanded goal is the gizmo's pose
            np.testing.assert_allclose(goal_quat, quat / np.linalg.norm(quat), atol=1e-9)
            np.testing.assert_allclose(panel.gizmo.position, goal, atol=1e-9)  # viser moved its handle first
            assert manager.driver()["owner"] == owner

        start = raise_the_tool(manager, drag)
        tcp = manager.frame.tcp_pos
        assert abs(tcp[0] - start[0]) < 0.01 and abs(tcp[1] - start[1]) < 0.01, "it rose straight up"
        page.get_by_role("button", name="Hand back").click(force=True, timeout=90_000)
        wait_for(lambda: manager.driver()["owner"] is None, 10)
    finally:
        release(manager)
        page.close()
