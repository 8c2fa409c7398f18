"""Driving the robot without a live run: gripper hold at take-over, leases, pauses, resets, uploads, masks, gizmo."""

from __future__ import annotations

import threading
from types import SimpleNamespace

import numpy as np
import pytest
from fastapi import FastAPI, HTTPException
from fastapi.testclient import TestClient
from pydantic import BaseModel

from console.live.live_env import EpisodeEnded, LiveEnv, Verdict
from console.live.run_manager import ManagerConfig, RunError, RunManager
from console.live.teleop import Teleop
from console.server.episodes import MaskShape
from console.server.limits import BodySizeLimit
from console.server.routes_masks import _check
from console.server.schemas import FrameMasks
from console.viewer.intervention_panel import InterventionPanel
from graft_core.runtime.interventions import OverrideChannel
from tests.console.helpers import blocked_in_hold, wait_for

STATE = np.array([0.4, 0.0, 0.2, 1.0, 0.0, 0.0, 0.0, 0.04], np.float32)


class FakeTask:
    """The parts of a LabTask that LiveEnv touches; the gripper starts open at each reset."""

    def __init__(self) -> None:
        self.model, self.data = SimpleNamespace(ncam=0), None
        self.steps, self.gripper_command = 0, 1.0

    def _obs(self) -> dict:
        return {"images": {}, "instruction": "x", "state": STATE.copy()}

    def reset(self, **_) -> tuple[dict, dict]:
        self.steps, self.gripper_command = 0, 1.0
        return self._obs(), {}

    def step(self, action):
        self.steps += 1
        self.gripper_command = float(action[6])
        return self._obs(), 0.0, False, False, {}

    def scene_geoms(self) -> list:
        return []

    def close(self) -> None:
        pass


class FakeRuntime:
    """What the manager reads of a runtime (status) and asks of it (reset)."""

    episode_index = env_steps = 0
    wall_s = 0.0

    def __init__(self) -> None:
        self.reset_requested = threading.Event()
        self.actor = SimpleNamespace(policy_version=0, last_chunk=None)
        self.metrics = SimpleNamespace(rolling=dict)
        self.learner = SimpleNamespace(stats=dict)

    def request_reset(self) -> None:
        self.reset_requested.set()

    def pacing(self) -> None:  # an unpaced run
        return None


class TimedTask(FakeTask):
    """A fake task whose episodes end (truncated) after `length` steps."""

    def __init__(self, length: int) -> None:
        super().__init__()
        self.length = length

    def step(self, action):
        obs, reward, terminated, _, info = super().step(action)
        return obs, reward, terminated, self.steps >= self.length, info


def live_manager(tmp_path, task: FakeTask | None = None) -> tuple[RunManager, LiveEnv, Teleop]:
    """A manager in the running state over a fake task, as `_build` wires it."""
    manager = RunManager(ManagerConfig(runs_dir=tmp_path / "runs"))
    prefix = SimpleNamespace(views=("side", "wrist"), image_size=32, patch_size=8)
    config = SimpleNamespace(model=SimpleNamespace(prefix=prefix))
    spec = SimpleNamespace(prior_dir=str(tmp_path / "no-prior"), task="fake", method="graft")
    manager.run = run = SimpleNamespace(runtime=FakeRuntime(), run_dir=tmp_path, config=config, spec=spec)
    live = LiveEnv(
        task or FakeTask(),
        None,
        first_episode=run.runtime.episode_index,
        on_verdict=lambda episode, verdict, applied: manager._record_verdict(run.run_dir, episode, verdict, applied),
    )
    live.reset(seed=0)
    teleop = Teleop(OverrideChannel(), gripper_now=lambda: live.gripper_command)
    manager.live, manager.teleop, manager.state = live, teleop, "running"
    return manager, live, teleop


def verdict_lines(tmp_path) -> list[dict]:
    import json

    path = tmp_path / "verdicts.jsonl"
    return [json.loads(line) for line in path.read_text().splitlines()] if path.exists() else []


def closed_grip(live: LiveEnv) -> None:
    """The policy closes the gripper on a tube."""
    for _ in range(3):
        live.step(np.array([0.1, 0, 0, 0, 0, 0, -1.0], np.float32))


# ----- 1: taking over keeps the grip ------------------------------------------------------------------------
def test_taking_over_keeps_a_closed_grip_closed(tmp_path):
    manager, live, teleop = live_manager(tmp_path)
    closed_grip(live)
    answer = manager.take_over("alice")
    assert answer == {"owner": "alice", "gripper": -1.0}
    held = teleop.action({"state": STATE})  # no command yet: hold still, gripper as the policy left it
    assert held[:6].tolist() == [0.0] * 6 and held[6] == -1.0
    assert manager.status()["gripper"] == -1.0  # the dashboard's key presses start from this
    teleop.set_goal("alice", STATE[:3] + [0.01, 0, 0], None)  # a gizmo drag keeps the grip too
    assert teleop.action({"state": STATE})[6] == -1.0


def test_a_goal_beyond_the_range_is_refused_and_a_huge_quaternion_still_normalises(tmp_path):
    manager, live, teleop = live_manager(tmp_path)
    manager.take_over("alice")
    with pytest.raises(ValueError, match="within"):
        teleop.set_goal("alice", np.array([1e200, 0.0, 0.2]), None)
    with np.errstate(all="raise"):  # no overflow on the way: the quaternion is scaled before its norm
        teleop.set_goal("alice", STATE[:3], np.array([1e200, 0.0, 0.0, 1e200]))
    unit = np.array([1.0, 0.0, 0.0, 1.0]) / np.sqrt(2.0)
    assert np.allclose(teleop._goal[1], unit)
    for tiny in (np.zeros(4), np.full(4, 1e-9), np.array([np.inf, 0.0, 0.0, 0.0])):
        with pytest.raises(ValueError, match="non-zero quaternion"):
            teleop.set_goal("alice", STATE[:3], tiny)


def test_a_new_episode_holds_its_reset_gripper_while_a_person_drives(tmp_path):
    manager, live, teleop = live_manager(tmp_path)
    closed_grip(live)
    manager.take_over("alice")
    teleop.reset()  # the runtime resets the intervener, then the environment
    live.reset(seed=1)
    assert teleop.action({"state": STATE})[6] == 1.0


# ----- 2: a driver that goes away hands back ----------------------------------------------------------------
def test_a_lease_hands_back_when_the_driver_goes_quiet():
    now, expired = [100.0], []
    teleop = Teleop(OverrideChannel(), on_expired=expired.append, clock=lambda: now[0])
    teleop.take_over("web-1", 1.0, lease_s=10)
    now[0] += 8
    teleop.heartbeat("web-1")
    now[0] += 8
    teleop.command("web-1", np.array([0.5, 0, 0, 0, 0, 0, 1.0]))  # driving renews the lease too
    now[0] += 8
    assert teleop.action({"state": STATE}) is not None and teleop.owner == "web-1"
    now[0] += 3  # 11 s without a word
    assert teleop.action({"state": STATE}) is None  # the policy acts again
    assert teleop.owner is None and expired == ["web-1"]
    with pytest.raises(PermissionError):
        teleop.heartbeat("web-1")
    teleop.take_over("api", 1.0)  # no lease: an API script keeps control until it hands back
    now[0] += 1e6
    assert teleop.expire_lease() is None and teleop.owner == "api"
    with pytest.raises(ValueError, match="lease_s"):
        Teleop(OverrideChannel()).take_over("x", 1.0, lease_s=0)


def test_a_lease_expires_while_paused_when_the_status_is_read(tmp_path):
    manager, live, teleop = live_manager(tmp_path)
    now = [0.0]
    teleop.clock = lambda: now[0]
    manager.take_over("web-1", lease_s=5)
    now[0] = 6.0
    assert manager.status()["driver"] is None


# ----- 7, 8: pause, take-over, reset --------------------------------------------------------------------------
def test_a_paused_step_holds_before_the_action_is_chosen_and_a_reset_wakes_it(tmp_path):
    manager, live, _ = live_manager(tmp_path)
    live.pause()
    manager.state = "paused"
    # step() itself no longer blocks: an action chosen before a pause is not kept for after it.
    done = threading.Event()
    threading.Thread(target=lambda: (live.step(np.zeros(7, np.float32)), done.set()), daemon=True).start()
    assert done.wait(2.0)
    released = threading.Event()
    holder = threading.Thread(target=lambda: (live.hold(), released.set()), daemon=True)
    holder.start()
    # hold() blocks while paused: its thread is seen waiting inside it, and has not come out of it.
    wait_for(lambda: blocked_in_hold(holder), 5, 0.005)
    assert not released.is_set() and holder.is_alive(), "hold() must block while paused"
    answer = manager.reset_episode("alice")
    assert answer["reset"] and answer["paused"]
    assert manager.run.runtime.reset_requested.is_set()
    assert released.wait(2.0), "a reset asked for while paused must take effect now"
    assert live.paused  # and the run stays paused
    again = threading.Event()
    second = threading.Thread(target=lambda: (live.hold(), again.set()), daemon=True)
    second.start()
    wait_for(lambda: blocked_in_hold(second), 5, 0.005)  # the wake was used up: the next hold blocks again
    assert not again.is_set()
    live.resume()
    assert again.wait(2.0)


# ----- 6: the gizmo follows the tool into each new episode -------------------------------------------------
def test_the_gizmo_is_reseated_on_the_tool_at_each_new_episode():
    panel = InterventionPanel.__new__(InterventionPanel)
    panel.gizmo = SimpleNamespace(position=np.zeros(3), wxyz=np.array([1.0, 0, 0, 0]))
    panel._episode = None

    def frame(episode, pos):
        return SimpleNamespace(episode=episode, tcp_pos=np.asarray(pos), tcp_quat_wxyz=np.array([0, 1.0, 0, 0]))

    panel.follow(frame(1, [0.4, 0.0, 0.2]))
    assert panel.gizmo.position.tolist() == [0.4, 0.0, 0.2]
    panel.gizmo.position = np.array([0.6, 0.1, 0.3])  # the person dragged it during episode 1
    panel.follow(frame(1, [0.5, 0.0, 0.2]))
    assert panel.gizmo.position.tolist() == [0.6, 0.1, 0.3]  # mid-episode it stays where they put it
    panel.follow(frame(2, [0.3, -0.1, 0.25]))
    assert panel.gizmo.position.tolist() == [0.3, -0.1, 0.25] and panel.gizmo.wxyz.tolist() == [0, 1.0, 0, 0]


def test_live_frames_count_episodes():
    live = LiveEnv(FakeTask(), None)
    live.reset(seed=0)
    first = live.frame.episode
    live.step(np.zeros(7, np.float32))
    assert live.frame.episode == first
    live.reset(seed=1)
    assert live.frame.episode == first + 1


STEP = np.zeros(7, np.float32)


def test_each_step_period_is_recorded_with_its_steps_place_in_the_episode():
    from console.commands.bench_console import late_steps

    live = LiveEnv(FakeTask(), None)
    live.reset(seed=0)
    for _ in range(3):
        live.step(STEP)
    live.reset(seed=1)  # the gap across a reset is no control period
    for _ in range(2):
        live.step(STEP)
    assert list(live.step_positions) == [1, 2, 1] and len(live.step_periods) == 3
    figures = late_steps([100.0, 130.0, 150.0, 100.0, 111.0], [1, 2, 3, 10, 20], execute_steps=10)
    assert figures == {
        "late_ms": 110.0,
        "late": 3,
        "steps": 5,
        "late_at_episode_start": 1,
        "late_at_replan": 1,
    }


def test_the_bench_counts_the_replans_prepared_in_the_wait():
    from console.commands.bench_console import replan_figures

    figures = replan_figures([(0.030, False), (0.020, True), (0.040, True)])
    assert figures["replans"] == 3 and figures["prepared_in_wait"] == 2
    assert figures["compute_p50_ms"] == pytest.approx(30.0) and figures["compute_max_ms"] == pytest.approx(40.0)
    assert replan_figures([]) == {"replans": 0, "prepared_in_wait": 0}


# ----- 8b: a verdict judges the running episode, and its fate is recorded ----------------------------------


def test_a_verdict_ends_the_episode_at_its_next_step_and_is_recorded_as_applied(tmp_path):
    manager, live, _ = live_manager(tmp_path, TimedTask(length=5))
    live.step(STEP)
    assert manager.mark("alice", True) == {"episode": 0, "success": True, "by": "alice"}
    assert verdict_lines(tmp_path) == [], "written once its fate is known, not when given"
    _, reward, terminated, truncated, info = live.step(STEP)
    assert terminated and not truncated and reward == 1.0 and info["success"] and info["judged_by"] == "alice"
    [line] = verdict_lines(tmp_path)
    assert (line["episode"], line["success"], line["by"], line["applied"]) == (0, True, "alice", True)


def test_a_verdict_after_the_episodes_last_step_is_refused_naming_that_episode(tmp_path):
    manager, live, _ = live_manager(tmp_path, TimedTask(length=2))
    live.step(STEP)
    *_, truncated, _ = live.step(STEP)
    assert truncated  # the episode has ended; the runtime has not reset yet
    with pytest.raises(RunError, match="episode 0 has ended") as refused:
        manager.mark("alice", True)
    assert refused.value.status == 409
    live.reset(seed=1)
    assert manager.mark("alice", False)["episode"] == 1  # the next episode can be judged once it runs
    *_, terminated, _, info = live.step(STEP)
    assert terminated and info["failure_mode"] == "judged failure"
    assert [(v["episode"], v["applied"]) for v in verdict_lines(tmp_path)] == [(1, True)]


def test_a_verdict_whose_episode_the_runtime_ends_first_is_recorded_as_dropped(tmp_path):
    manager, live, _ = live_manager(tmp_path, TimedTask(length=50))
    live.step(STEP)
    manager.mark("bob", True)
    live.reset(seed=1)  # the runtime ended the episode another way (a reset request) before the next step
    *_, terminated, truncated, info = live.step(STEP)
    assert not (terminated or truncated) and "judged_by" not in info, "the next episode is not judged by it"
    manager.mark("bob", False)
    live.close()  # the run stops before the verdict's step
    assert [(v["episode"], v["success"], v["applied"]) for v in verdict_lines(tmp_path)] == [
        (0, True, False),
        (1, False, False),
    ]


def test_no_episode_can_be_judged_before_the_first_reset_and_a_resumed_run_counts_from_its_own():
    judged = []
    live = LiveEnv(TimedTask(length=9), None, first_episode=7, on_verdict=lambda *a: judged.append(a))
    with pytest.raises(EpisodeEnded, match="no episode has started"):
        live.set_verdict(Verdict(True, "alice"))
    live.reset(seed=0)
    assert live.set_verdict(Verdict(True, "alice")) == 7
    live.step(STEP)
    assert judged == [(7, Verdict(True, "alice"), True)]


# ----- 9: chunked uploads over the limit --------------------------------------------------------------------
class _Body(BaseModel):
    data: str


def _limited_app(limit: int) -> TestClient:
    app = FastAPI()
    app.add_middleware(BodySizeLimit, max_bytes=limit)

    @app.put("/echo")
    def echo(body: _Body) -> dict:
        return {"n": len(body.data)}

    return TestClient(app)


def _chunks(payload: bytes, size: int = 64):
    for i in range(0, len(payload), size):
        yield payload[i : i + size]


def test_an_oversized_chunked_upload_gets_413():
    client = _limited_app(1000)
    big = b'{"data": "' + b"x" * 2000 + b'"}'
    response = client.put("/echo", content=_chunks(big), headers={"content-type": "application/json"})
    assert response.status_code == 413 and "limit" in response.json()["detail"]
    small = b'{"data": "' + b"x" * 100 + b'"}'
    response = client.put("/echo", content=_chunks(small), headers={"content-type": "application/json"})
    assert response.status_code == 200 and response.json() == {"n": 100}
    response = client.put("/echo", content=big, headers={"content-type": "application/json"})  # Content-Length
    assert response.status_code == 413


# ----- 3: ragged masks --------------------------------------------------------------------------------------
@pytest.mark.parametrize("which", ["masks", "valid"])
def test_ragged_masks_are_a_422_naming_the_problem(which):
    shape = MaskShape(("side", "wrist"), 2, 32, 8)  # V=2, K=2, P=16
    masks = np.zeros((2, 2, 16)).tolist()
    valid = [[False, False], [False, False]]
    if which == "masks":
        masks[1][0] = [0.0] * 15
    else:
        valid[1] = [False]
    with pytest.raises(HTTPException) as err:
        _check({3: FrameMasks(masks=masks, valid=valid)}, shape, 10)
    assert err.value.status_code == 422
    assert f"frame 3: {which} is ragged" in err.value.detail
