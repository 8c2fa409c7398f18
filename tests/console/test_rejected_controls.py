"""A rejected control request changes nothing: the command the robot executes next and the episode log stay as is.

The run is paused (held before its next step), a person has taken over and queued a command, a goal and a
gripper value; then every kind of bad request (bad actions, bad goals, bad gripper values, and good ones from
someone who is not driving) is refused, and after each one the driver's whole command state, the episode
logs on disk and the step counters are compared with what they were before it.
"""

from __future__ import annotations

import hashlib
import json
import math

import numpy as np
import pytest

from graft_core.episode_log import read_episode
from tests.console.helpers import blocked_in_hold, wait_for

ALICE, BOB = {"X-Graft-Owner": "alice"}, {"X-Graft-Owner": "bob"}
NAN, INF = float("nan"), float("inf")

GOOD_ACTION = [0.25, -0.5, 0.0, 0.0, 0.1, 0.0, -0.5]
GOAL = {"position": [0.41, 0.02, 0.23], "wxyz": [0.0, 1.0, 0.0, 0.0]}
GRIPPER = 0.25

BAD = [
    ("action", {"action": [2.0, 0, 0, 0, 0, 0, 1]}, 422),  # out of [-1, 1]
    ("action", {"action": [0, 0, 0, 0, 0, 0, -1.5]}, 422),  # the gripper component out of range
    ("action", {"action": [NAN, 0, 0, 0, 0, 0, 1]}, 422),
    ("action", {"action": [0, 0, INF, 0, 0, 0, 1]}, 422),
    ("action", {"action": [0.0] * 6}, 422),
    ("action", {"action": [0.0] * 8}, 422),
    ("action", {"action": ["x"] * 7}, 422),
    ("action", {}, 422),
    ("goal", {"position": [0.4, 0.0]}, 422),
    ("goal", {"position": [0.4, 0.0, 0.2, 0.1]}, 422),
    ("goal", {"position": [0.4, 0.0, NAN]}, 422),
    ("goal", {"position": [INF, 0.0, 0.2]}, 422),
    ("goal", {"position": [0.4, 0.0, "x"]}, 422),
    ("goal", {"position": [0.4, 0.0, 0.2], "wxyz": [0, 0, 0, 0]}, 422),
    ("goal", {"position": [0.4, 0.0, 0.2], "wxyz": [1, 0, 0]}, 422),
    ("goal", {"position": [0.4, 0.0, 0.2], "wxyz": [NAN, 0, 0, 1]}, 422),
    ("goal", {"position": [0.4, 0.0, 0.2], "wxyz": [INF, 0, 0, 1]}, 422),
    ("gripper", {"value": 3}, 422),
    ("gripper", {"value": -1.01}, 422),
    ("gripper", {"value": NAN}, 422),
    ("gripper", {"value": -INF}, 422),
    ("gripper", {"value": "open"}, 422),
    ("gripper", {}, 422),
]
NOT_THE_DRIVER = [  # well-formed, but from someone who has not taken over
    ("action", {"action": [0.0] * 7}, 409),
    ("goal", {"position": [0.3, 0.0, 0.3]}, 409),
    ("gripper", {"value": -1.0}, 409),
]


def _id(case) -> str:
    path, body, status = case
    return f"{path}-{status}-{json.dumps(body, allow_nan=True)}"


def command_state(manager) -> dict:
    """Everything that decides what the driver's next steps execute."""
    teleop = manager.teleop
    channel = teleop.channel
    with channel._lock:
        pending = None if channel._action is None else channel._action.copy()
        held_gripper = channel._gripper
    with teleop._lock:
        goal = None if teleop._goal is None else tuple(None if x is None else x.copy() for x in teleop._goal)
        gripper = teleop._gripper
    return {
        "owner": channel.owner,
        "pending": pending,
        "held_gripper": held_gripper,
        "goal": goal,
        "gripper": gripper,
    }


def assert_same_state(after: dict, before: dict) -> None:
    assert after.keys() == before.keys()
    for name, value in before.items():
        if name == "goal":
            assert (after[name] is None) == (value is None)
            if value is not None:
                for a, b in zip(after[name], value, strict=True):
                    assert (a is None and b is None) or np.array_equal(a, b), name
        elif isinstance(value, np.ndarray):
            assert np.array_equal(after[name], value), name
        else:
            assert after[name] == value, name


def log_snapshot(manager) -> dict:
    """The run's episode logs (finished and in progress) and verdicts, byte for byte, and the step counters."""
    run_dir = manager.run.run_dir
    files = sorted(p for p in (run_dir / "episodes").iterdir() if p.is_file())
    verdicts = run_dir / "verdicts.jsonl"
    return {
        "logs": {p.name: hashlib.sha256(p.read_bytes()).hexdigest() for p in files},
        "verdicts": verdicts.read_bytes() if verdicts.exists() else b"",
        "env_steps": manager.run.runtime.env_steps,
        "frame_seq": manager.frame.seq,
        "episode": manager.status()["episode"],
    }


@pytest.fixture(scope="class")
def held(live):
    """The live run paused before its next step, driven by alice, with a command, a goal and a gripper queued."""
    client, manager = live
    wait_for(lambda: manager.state == "running" and manager.frame.episode_step >= 1, 30, 0.01)
    assert client.post("/api/run/pause").status_code == 200
    try:
        wait_for(lambda: blocked_in_hold(manager._thread), 10, 0.005)
        assert client.post("/api/control/take-over", headers=ALICE).status_code == 200
        assert client.post("/api/control/action", json={"action": GOOD_ACTION}, headers=ALICE).status_code == 200
        assert client.post("/api/control/goal", json=GOAL, headers=ALICE).status_code == 200
        assert client.post("/api/control/gripper", json={"value": GRIPPER}, headers=ALICE).status_code == 200
        state = command_state(manager)
        # The queued state is what those three requests asked for, so a change to any part of it would show.
        assert state["owner"] == "alice" and state["gripper"] == GRIPPER
        assert np.allclose(state["pending"], GOOD_ACTION) and state["held_gripper"] == pytest.approx(-0.5)
        assert np.allclose(state["goal"][0], GOAL["position"]) and np.allclose(state["goal"][1], GOAL["wxyz"])
        yield client, manager
    finally:
        client.post("/api/control/hand-back", headers=ALICE)
        assert client.post("/api/run/resume").status_code == 200


def post(client, path: str, body: dict, status: int):
    """POST a control request; allow_nan: the JSON parser accepts NaN and Infinity, so they reach the validation."""
    headers = {**(BOB if status == 409 else ALICE), "content-type": "application/json"}
    return client.post(f"/api/control/{path}", content=json.dumps(body, allow_nan=True), headers=headers)


class TestWhilePaused:  # the class scopes the pause: the run resumes before the tests below
    @pytest.mark.parametrize("case", BAD + NOT_THE_DRIVER, ids=_id)
    def test_a_rejected_control_request_changes_neither_the_command_nor_the_log(self, held, case):
        client, manager = held
        path, body, status = case
        state, logs = command_state(manager), log_snapshot(manager)
        response = post(client, path, body, status)
        assert response.status_code == status, response.text
        assert_same_state(command_state(manager), state)
        assert log_snapshot(manager) == logs
        assert manager.state == "paused" and blocked_in_hold(manager._thread)


def test_the_cases_cover_every_drive_route():
    assert {path for path, _, _ in BAD} == {path for path, _, _ in NOT_THE_DRIVER} == {"action", "goal", "gripper"}
    assert any(isinstance(x, float) and math.isnan(x) for _, body, _ in BAD for x in body.get("action", []))


@pytest.mark.slow  # a live run's episode to its end (seconds)
def test_after_rejected_requests_the_log_holds_only_the_accepted_command(live):
    """End to end: the queued command, not any refused one, is what the next step executes and the log keeps."""
    client, manager = live
    start = manager.status()["episode"]
    wait_for(lambda: manager.status()["episode"] > start, 60)  # a fresh episode, far from its end
    episode = manager.status()["episode"]
    wait_for(lambda: manager.status()["episode"] == episode and 2 <= manager.frame.episode_step <= 6, 10, 0.005)
    assert client.post("/api/run/pause").status_code == 200
    try:
        wait_for(lambda: blocked_in_hold(manager._thread), 10, 0.005)
        assert manager.status()["episode"] == episode
        assert client.post("/api/control/take-over", headers=ALICE).status_code == 200
        assert client.post("/api/control/action", json={"action": GOOD_ACTION}, headers=ALICE).status_code == 200
        for path, body, status in BAD + NOT_THE_DRIVER:
            assert post(client, path, body, status).status_code == status
    finally:
        assert client.post("/api/run/resume").status_code == 200
    try:
        wait_for(lambda: not manager.teleop.channel.pending, 10, 0.005)  # the next step took the command
        seq = manager.frame.seq
        wait_for(lambda: manager.frame.seq >= seq + 2, 10, 0.005)  # and a step or two of holding
    finally:
        client.post("/api/control/hand-back", headers=ALICE)
    wait_for(lambda: manager.status()["episode"] > episode, 60)
    record = read_episode(manager.run.run_dir / "episodes" / f"episode_{episode:06d}.mcap").record
    driven = np.flatnonzero(record.interventions)
    assert driven.size >= 2
    np.testing.assert_allclose(record.actions[driven[0]], GOOD_ACTION, atol=1e-6)
    hold = np.array([0, 0, 0, 0, 0, 0, GOOD_ACTION[6]], np.float32)
    for t in driven[1:]:  # then the robot holds, with the gripper of the accepted command
        np.testing.assert_allclose(record.actions[t], hold, atol=1e-6)
