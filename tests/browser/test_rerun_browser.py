"""An episode opened from the episode-log page in the bundled Rerun web viewer, in headless Chromium.

The viewer paints everything on a canvas, so what it loaded is read through its own JS handle
(`window._handle`): `viewer_state()` and `viewer_control()` answer with the encoded protobuf messages of
rerun's `viewer_control.proto` (GetViewerStateResponse, ViewerControlResponse), decoded here by field number.
"""

from __future__ import annotations

import time

import pytest

from console.live.run_manager import StartRequest
from graft_core.episode_log import read_episode
from tests.browser.conftest import screenshot
from tests.console.helpers import wait_for

pytestmark = pytest.mark.browser

LIVE = ("starting", "running", "paused")
# ViewerControlRequest{get_recording_schema (7): GetRecordingSchemaRequest{}}: the active recording's entities.
GET_RECORDING_SCHEMA = [7 << 3 | 2, 0]


def _fields(data: bytes) -> dict[int, list]:
    """One protobuf message: field number -> values (ints for varints, bytes for length-delimited fields)."""
    out: dict[int, list] = {}
    i = 0

    def varint() -> int:
        nonlocal i
        value = shift = 0
        while True:
            byte = data[i]
            i += 1
            value |= (byte & 0x7F) << shift
            shift += 7
            if byte < 0x80:
                return value

    while i < len(data):
        key = varint()
        number, wire = key >> 3, key & 7
        if wire == 0:
            value = varint()
        elif wire == 2:
            n = varint()
            value, i = data[i : i + n], i + n
        elif wire in (1, 5):
            n = 8 if wire == 1 else 4
            value, i = data[i : i + n], i + n
        else:
            raise ValueError(f"unexpected wire type {wire}")
        out.setdefault(number, []).append(value)
    return out


def _text(message: dict[int, list], number: int) -> str:
    return message.get(number, [b""])[0].decode()


def _viewer_state(page) -> dict:
    """GetViewerStateResponse: recordings (3) with their timelines, views (5), sources still loading (7)."""
    state = _fields(bytes(page.evaluate("Array.from(window._handle.viewer_state())")))
    recordings = {}
    for raw in state.get(3, []):
        recording = _fields(raw)
        timelines = {}
        for raw_timeline in recording.get(2, []):
            timeline = _fields(raw_timeline)
            span = _fields(timeline.get(3, [b""])[0])
            timelines[_text(_fields(timeline[1][0]), 1)] = (span.get(1, [0])[0], span.get(2, [0])[0])
        recordings[_text(recording, 1)] = timelines
    views = []
    for raw in state.get(5, []):
        view = _fields(raw)
        views.append((_text(view, 2), _text(view, 4)))  # (class, origin)
    return {"recordings": recordings, "views": views, "loading": len(state.get(7, []))}


def _entities(page) -> dict[str, set[str]]:
    """GetRecordingSchemaResponse (7 in ViewerControlResponse): its entities (2), each a path (1) and, in this
    viewer version, the names of the archetypes logged on it (3)."""
    raw = page.evaluate(f"window._handle.viewer_control(new Uint8Array({GET_RECORDING_SCHEMA})).then(Array.from)")
    schema = _fields(_fields(bytes(raw))[7][0])
    entities = {}
    for raw_entity in schema.get(2, []):
        entity = _fields(raw_entity)
        entities[_text(entity, 1)] = {name.decode().removeprefix("rerun.archetypes.") for name in entity.get(3, [])}
    return entities


@pytest.fixture(scope="module")
def episode(console):
    """A finished online episode of the live run (started here when no run is live): (run, name, record)."""
    manager = console.manager
    if manager.state not in LIVE:
        manager.start(StartRequest(name="rerun", budget_minutes=30))
    folder = wait_for(lambda: manager.name and console.root / "runs" / manager.name / "episodes", 30)
    log = wait_for(lambda: manager.state in LIVE and next(iter(sorted(folder.glob("*.mcap"))), None), 180)
    wait_for(lambda: len(manager.history()) >= 1, 180)  # the first episode's log is complete
    return manager.name, log.stem, read_episode(log).record


def test_episode_opens_in_rerun_with_cameras_pose_and_scalars(console, browser, episode):
    run, name, record = episode
    context = browser.new_context(viewport={"width": 1500, "height": 950})
    messages, recordings = [], []
    context.on("console", lambda m: messages.append(m.text))
    context.on("requestfinished", lambda r: recordings.append(r) if ".rrd" in r.url or "/rrd" in r.url else None)
    page = context.new_page()
    page.goto(f"{console.url}/episodes.html?run={run}")
    link = page.locator("#rows tr", has_text=name).get_by_role("link", name="Rerun")
    link.wait_for(timeout=20_000)
    with context.expect_page() as opened:
        link.click()
    viewer = opened.value
    viewer.wait_for_function("window._handle !== undefined", timeout=120_000)
    store = f"Recording:graft_episode:{record.episode_id}"

    seen = {}

    def loaded():
        assert not any("Failed to open URL" in m for m in messages), [m for m in messages if "URL" in m]
        seen.update(_viewer_state(viewer))
        return seen if store in seen["recordings"] and not seen["loading"] else None

    try:
        state = wait_for(loaded, 180, 0.5)
    except TimeoutError:
        warnings = [m for m in messages if "WARN" in m or "ERROR" in m]
        raise AssertionError(
            f"{store} not loaded: {seen}, requests {[r.url for r in recordings]}, {warnings}"
        ) from None
    assert recordings, "the viewer never requested the episode's recording"
    response = recordings[-1].response()
    assert response is not None and response.status == 200
    assert recordings[-1].url.startswith(console.url + f"/api/runs/{run}/episodes/{name}/")
    assert state["recordings"][store]["step"] == (0, record.length), "every step of the episode on the timeline"

    entities = _entities(viewer)
    views = record.observations[0]["images"]
    for view in views:
        assert "Image" in entities.get(f"/camera/{view}", set()), (view, entities)
    assert {"Transform3D", "TransformAxes3D"} <= entities.get("/world/ee", set()), entities
    assert "LineStrips3D" in entities.get("/world/tcp_path", set()), entities
    scalars = ["/intervention", "/reward", "/state/tool_reading"]
    scalars += [f"/action/{a}" for a in ("dx", "dy", "dz", "rx", "ry", "rz", "gripper")]
    for scalar in scalars:
        assert "Scalars" in entities.get(scalar, set()), (scalar, entities)
    kinds = dict((origin, cls) for cls, origin in state["views"])
    for view in views:
        assert kinds.get(f"/camera/{view}") == "2D", state["views"]
    assert "3D" in kinds.values() and "TimeSeries" in kinds.values(), state["views"]

    time.sleep(3)  # let the software rasterizer paint the loaded views
    screenshot(viewer, "rerun")
    context.close()
