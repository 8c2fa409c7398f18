"""Console API: every bad input gets a 4xx saying what is wrong and changes nothing; the good paths do what they say."""

from __future__ import annotations

import json
import shutil
import urllib.parse

import numpy as np
import pytest
from fastapi.testclient import TestClient
from starlette.websockets import WebSocketDisconnect

from console.server.app import create_app
from console.server.settings import ServerSettings
from graft_core.episode_log import read_episode, read_proposals
from graft_core.replay.windows import frame_key
from tests.console.helpers import LOOPBACK, blocked_in_hold, tiny_manager, wait_for, wait_running

ALICE, BOB = {"X-Graft-Owner": "alice"}, {"X-Graft-Owner": "bob"}


def detail(response) -> str:
    body = response.json()["detail"]
    return body if isinstance(body, str) else str(body)


def test_openapi_lists_the_routes(live):
    client, _ = live
    paths = client.get("/openapi.json").json()["paths"]
    for path in (
        "/api/status",
        "/api/runs",
        "/api/control/take-over",
        "/api/control/action",
        "/api/control/mark",
        "/api/runs/{run}/{kind}",
        "/api/runs/{run}/{kind}/{name}/mcap",
        "/api/runs/{run}/{kind}/{name}/proposals",
        "/api/runs/{run}/{kind}/{name}/rrd",
    ):
        assert path in paths, path


@pytest.mark.parametrize(
    ("body", "words"),
    [
        ({"task": "no_such_task"}, "unknown task"),
        ({"method": "ppo"}, "unknown method"),
        ({"budget_minutes": 0}, "greater than 0"),
        ({"budget_minutes": 1e9}, "budget_minutes"),
        ({"name": "../escape"}, "run name"),
    ],
)
def test_start_rejects_bad_requests(live, body, words):
    client, manager = live
    before = manager.name
    response = client.post("/api/runs", json=body)
    assert response.status_code == 422
    assert words in detail(response)
    assert manager.name == before and manager.state == "running", manager.error


def test_a_second_run_cannot_start_while_one_is_live(live):
    client, manager = live
    response = client.post("/api/runs", json={"name": "another"})
    assert response.status_code == 409 and "stop it" in detail(response)
    assert manager.name == "live"


@pytest.mark.parametrize(
    ("action", "status", "words"),
    [
        ([0.0] * 6, 422, "at least 7"),
        ([0.0] * 8, 422, "at most 7"),
        ([2.0, 0, 0, 0, 0, 0, 1], 422, "[-1, 1]"),
        (["x"] * 7, 422, "number"),
    ],
)
def test_actions_are_validated(live, action, status, words):
    client, manager = live
    assert client.post("/api/control/take-over", headers=ALICE).status_code == 200
    try:
        response = client.post("/api/control/action", json={"action": action}, headers=ALICE)
        assert response.status_code == status
        assert words in detail(response)
    finally:
        assert client.post("/api/control/hand-back", headers=ALICE).status_code == 200
    assert manager.driver()["owner"] is None


def test_only_one_person_drives(live):
    client, manager = live
    assert client.post("/api/control/take-over", headers=ALICE).json()["owner"] == "alice"
    try:
        for path, body in (("take-over", None), ("action", {"action": [0.0] * 7}), ("hand-back", None)):
            response = client.post(f"/api/control/{path}", json=body, headers=BOB)
            assert response.status_code == 409, path
            assert "alice" in detail(response) or "take over" in detail(response)
        assert client.post("/api/control/goal", json={"position": [0.4, 0, 0.2]}, headers=BOB).status_code == 409
        assert client.post("/api/control/mark", json={"success": True}, headers=BOB).status_code == 409
        assert manager.driver()["owner"] == "alice"
    finally:
        client.post("/api/control/hand-back", headers=ALICE)


def test_bad_goal_and_gripper(live):
    client, _ = live
    client.post("/api/control/take-over", headers=ALICE)
    try:
        assert client.post("/api/control/goal", json={"position": [0.4, 0]}, headers=ALICE).status_code == 422
        response = client.post(
            "/api/control/goal", json={"position": [0.4, 0, 0.2], "wxyz": [0, 0, 0, 0]}, headers=ALICE
        )
        assert response.status_code == 422 and "quaternion" in detail(response)
        response = client.post("/api/control/goal", json={"position": [1e200, 0, 0.2]}, headers=ALICE)
        assert response.status_code == 422 and "within" in detail(response)
        response = client.post("/api/control/gripper", json={"value": 3}, headers=ALICE)
        assert response.status_code == 422 and "[-1, 1]" in detail(response)
    finally:
        client.post("/api/control/hand-back", headers=ALICE)


def test_bad_owner_header(live):
    client, _ = live
    response = client.post("/api/control/take-over", headers={"X-Graft-Owner": "a b/c"})
    assert response.status_code == 422 and "X-Graft-Owner" in detail(response)


def test_unknown_runs_episodes_frames(live):
    client, _ = live
    assert client.get("/api/runs/nope/episodes").status_code == 404
    assert client.get("/api/runs/live/videos").status_code == 404
    assert client.get("/api/runs/live/episodes/episode_999999/mcap").status_code == 404
    assert client.get("/api/runs/live/episodes/..%2Frun.json/mcap").status_code == 404
    demos = client.get("/api/runs/live/demos").json()["episodes"]
    name = demos[0]["name"]
    response = client.get(f"/api/runs/live/demos/{name}/frames/100000/side.png")
    assert response.status_code == 404 and "outside" in detail(response)
    response = client.get(f"/api/runs/live/demos/{name}/frames/0/top.png")
    assert response.status_code == 404 and "unknown view" in detail(response)
    assert client.get(f"/api/runs/live/demos/{name}/frames/0/side.png").headers["content-type"] == "image/png"


def _demo(client):
    name = client.get("/api/runs/live/demos").json()["episodes"][0]["name"]
    info = client.get(f"/api/runs/live/demos/{name}").json()
    return name, info


def test_bad_masks_change_nothing(live, console_root):
    client, _ = live
    name, info = _demo(client)
    path = console_root / "runs" / "live" / "demos" / f"{name}.mcap"
    before = read_proposals(path)
    v, k, p = len(info["views"]), info["max_proposals"], info["grid"] ** 2
    good = np.zeros((v, k, p)).tolist()
    cases = [
        ({"0": {"masks": np.zeros((v, k, p + 1)).tolist(), "valid": [[False] * k] * v}}, "expected (V, K, P)"),
        ({"0": {"masks": good, "valid": [[False] * (k + 1)] * v}}, "expected (V, K)"),
        ({"0": {"masks": (np.ones((v, k, p)) * 2).tolist(), "valid": [[True] * k] * v}}, "[0, 1]"),
        ({str(info["frames"] + 5): {"masks": good, "valid": [[False] * k] * v}}, "outside"),
    ]
    for frames, words in cases:
        response = client.put(f"/api/runs/live/demos/{name}/proposals", json={"frames": frames})
        assert response.status_code == 422, words
        assert words in detail(response)
    assert client.put("/api/runs/live/demos/nope/proposals", json={"frames": {}}).status_code == 404
    after = read_proposals(path)
    assert sorted(after) == sorted(before)
    assert all(np.array_equal(after[t].masks, before[t].masks) for t in before)


def test_oversized_upload_is_refused(live, console_root):
    client, manager = live
    name, _ = _demo(client)
    path = console_root / "runs" / "live" / "demos" / f"{name}.mcap"
    stamp = path.stat().st_mtime_ns
    limit = client.app.state.settings.max_upload_bytes
    response = client.put(
        f"/api/runs/live/demos/{name}/proposals",
        content=b"{" + b" " * (limit + 10) + b"}",
        headers={"content-type": "application/json"},
    )
    assert response.status_code == 413 and "limit" in detail(response)
    assert path.stat().st_mtime_ns == stamp


def test_saved_masks_reach_the_log_and_the_learner(live, console_root):
    client, manager = live
    name, info = _demo(client)
    buffers = manager.run.runtime.learner.learner.buffers
    had_masks = set(info["proposal_frames"])  # the recorded demo's own, if any
    # First frame 2 gets masks of its own, so the save below has a frame whose masks it takes away.
    v, k, p = len(info["views"]), info["max_proposals"], info["grid"] ** 2
    earlier = np.zeros((v, k, p), np.float32)
    earlier[0, 0, :2] = 1.0
    earlier_valid = np.zeros((v, k), bool)
    earlier_valid[0, 0] = True
    body = {"frames": {"2": {"masks": earlier.tolist(), "valid": earlier_valid.tolist()}}}
    assert client.put(f"/api/runs/live/demos/{name}/proposals", json=body).status_code == 200
    assert buffers.frames.proposal_masks(frame_key(info["episode_id"], 2)).any_valid
    _, info = _demo(client)
    assert 2 in info["proposal_frames"]
    masks = np.zeros((v, k, p), np.float32)
    masks[0, 0, :3] = 1.0
    masks[1, 1, 5] = 0.5
    valid = np.zeros((v, k), bool)
    valid[0, 0] = valid[1, 1] = True
    body = {"frames": {"1": {"masks": masks.tolist(), "valid": valid.tolist()}}}
    response = client.put(f"/api/runs/live/demos/{name}/proposals", json=body)
    assert response.status_code == 200, response.text
    assert response.json()["live"] and response.json()["replay_frames_updated"] >= 1
    saved = read_proposals(console_root / "runs" / "live" / "demos" / f"{name}.mcap")
    assert sorted(saved) == [1] and np.array_equal(saved[1].masks, masks)
    stored = buffers.frames.proposal_masks(frame_key(info["episode_id"], 1))
    assert np.array_equal(stored.masks, masks) and np.array_equal(stored.valid, valid)
    # The frames that lost their masks stop supervising the anchors: frame 2 (given masks above) and any
    # frame the recorded demo had masks for.
    dropped = sorted((had_masks | set(info["proposal_frames"])) - {1})
    assert 2 in dropped
    for t in dropped:
        assert not buffers.frames.proposal_masks(frame_key(info["episode_id"], t)).any_valid, t
    got = client.get(f"/api/runs/live/demos/{name}/proposals").json()["frames"]
    assert list(got) == ["1"]


@pytest.mark.slow  # a live run (seconds)
def test_takeover_steps_carry_h1_in_the_log(live, console_root):
    client, manager = live
    start_episode = manager.status()["episode"]
    wait_for(lambda: manager.status()["episode"] > start_episode, 30)  # a fresh episode from its first step
    episode = manager.status()["episode"]
    wait_for(lambda: manager.status()["episode"] == episode and 3 <= manager.frame.episode_step <= 8, 10, 0.01)
    driven_before = manager.teleop.driven_steps  # counts every person's step since the run began
    client.post("/api/control/take-over", headers=ALICE)
    sent = []
    for i in range(4):
        action = [0.3, -0.2 * (i % 2), 0.0, 0.0, 0.0, 0.0, 1.0]
        assert client.post("/api/control/action", json={"action": action}, headers=ALICE).status_code == 200
        sent.append(action)
        # Send the next action only once a step has taken this one (a newer command replaces a pending one).
        wait_for(lambda: not manager.teleop.channel.pending, 5, 0.005)
    client.post("/api/control/hand-back", headers=ALICE)
    driven = manager.teleop.driven_steps - driven_before
    wait_for(lambda: manager.status()["episode"] > episode, 30)
    log = console_root / "runs" / "live" / "episodes" / f"episode_{episode:06d}.mcap"
    record = read_episode(log).record
    h = record.interventions
    steps = np.flatnonzero(h)
    assert steps.size >= len(sent)
    assert np.all(np.diff(steps) == 1), "the driven steps are one contiguous block"
    assert steps[-1] + 1 < record.length, "control went back to the policy inside the episode"
    assert h.sum() == driven, "every step the person drove, and no other, carries h = 1"
    executed = record.actions[steps]
    for action in sent:
        assert np.any(np.all(np.isclose(executed, action, atol=1e-6), axis=1)), action
    # Steps not driven are the policy's.
    assert not h[: steps[0]].any() and not h[steps[-1] + 1 :].any()


def test_mark_success_ends_the_episode_with_that_outcome(live):
    client, manager = live
    # An episode the policy alone drives (earlier tests may have taken the current one over), marked once it has
    # stepped: the environment's reset drops a verdict given before it, as one meant for the episode that ended.
    started = manager.frame.episode  # the environment's count of resets
    wait_for(lambda: manager.frame.episode > started and manager.frame.episode_step >= 1, 30, 0.01)
    response = client.post("/api/control/mark", json={"success": True}, headers=ALICE)
    assert response.status_code == 200
    episode = response.json()["episode"]  # the episode the verdict judges
    wait_for(lambda: manager.status()["episode"] > episode, 10)
    row = [r for r in manager.history() if r["episode"] == episode][0]
    assert row["success"] and row["autonomous_success"] and row["length"] < 25
    rows = client.get("/api/runs/live/episodes").json()["episodes"]
    row = [r for r in rows if r["name"] == f"episode_{episode:06d}"][0]
    assert row["success"] and row["judged_by"] == "alice"  # the Episodes page says who judged it
    verdicts = [json.loads(line) for line in (manager.run.run_dir / "verdicts.jsonl").read_text().splitlines()]
    assert {"episode": episode, "success": True, "by": "alice", "applied": True}.items() <= verdicts[-1].items()


def test_a_reset_while_paused_takes_effect_and_the_run_stays_paused(live):
    client, manager = live
    runtime, episodes_thread = manager.run.runtime, manager._thread  # the thread that steps the environment
    for _ in range(5):  # until the pause holds an episode that has taken steps (not one just begun)
        episode = manager.status()["episode"]
        wait_for(lambda e=episode: manager.live.episode == e and manager.frame.episode_step >= 2, 30, 0.01)
        assert client.post("/api/run/pause").status_code == 200
        wait_for(lambda: blocked_in_hold(episodes_thread), 10, 0.005)  # the pause holds it before its next step
        if manager.live.episode == episode == manager.status()["episode"] and manager.frame.episode_step > 0:
            break
        assert client.post("/api/run/resume").status_code == 200
    try:
        steps, resets = runtime.env_steps, manager.frame.episode
        answer = client.post("/api/control/reset", headers=ALICE).json()
        assert answer["reset"] and answer["paused"]
        wait_for(lambda: manager.status()["episode"] > episode, 30)
        assert manager.state == "paused"
        row = [r for r in manager.history() if r["episode"] == episode][0]
        assert row["failure_mode"] == "reset" and row["env_steps"] == steps  # ended without another step
        # The next episode has begun and is held again before its first step, until resumed.
        wait_for(lambda: manager.frame.episode > resets and blocked_in_hold(episodes_thread), 10, 0.005)
        assert manager.status()["episode"] == episode + 1
        assert runtime.env_steps == steps, "no step is taken while paused"
        assert manager.frame.episode_step == 0, "the next episode waits at its start until resumed"
    finally:
        assert client.post("/api/run/resume").status_code == 200


def test_take_over_answers_the_held_gripper_and_a_lease_is_renewed_by_heartbeats(live):
    client, manager = live
    response = client.post("/api/control/take-over", json={"lease_s": 30}, headers=ALICE)
    try:
        assert response.status_code == 200
        body = response.json()
        assert body["owner"] == "alice" and -1.0 <= body["gripper"] <= 1.0
        assert client.post("/api/control/heartbeat", headers=ALICE).status_code == 200
        assert client.post("/api/control/heartbeat", headers=BOB).status_code == 409
        bad = client.post("/api/control/take-over", json={"lease_s": 0}, headers=ALICE)
        assert bad.status_code == 422
    finally:
        client.post("/api/control/hand-back", headers=ALICE)
    assert manager.driver()["owner"] is None


def test_a_stale_mask_save_is_a_409_and_changes_nothing(live, console_root):
    client, _ = live
    name, info = _demo(client)
    v, k, p = len(info["views"]), info["max_proposals"], info["grid"] ** 2
    url = f"/api/runs/live/demos/{name}/proposals"
    loaded = client.get(url).json()
    revision = loaded["revision"]
    frame = {"masks": np.zeros((v, k, p)).tolist(), "valid": [[False] * k] * v}
    first = client.put(url, json={"frames": {"2": frame}, "revision": revision})
    assert first.status_code == 200 and first.json()["revision"] == revision + 1
    path = console_root / "runs" / "live" / "demos" / f"{name}.mcap"
    stamp = path.stat().st_mtime_ns
    stale = client.put(url, json={"frames": {"3": frame}, "revision": revision})  # loaded before the first save
    assert stale.status_code == 409 and "reload" in detail(stale)
    assert path.stat().st_mtime_ns == stamp and client.get(url).json()["revision"] == revision + 1


def test_mcap_download_reads_back(live, tmp_path):
    client, _ = live
    rows = client.get("/api/runs/live/episodes").json()["episodes"]
    response = client.get(f"/api/runs/live/episodes/{rows[0]['name']}/mcap")
    assert response.status_code == 200
    out = tmp_path / "download.mcap"
    out.write_bytes(response.content)
    assert read_episode(out).record.actions.shape == (rows[0]["length"], 7)


def test_token_guards_data_and_control(tmp_path):
    manager = tiny_manager(tmp_path)
    settings = ServerSettings.for_host("0.0.0.0", 8000, 8080)
    assert settings.token
    with TestClient(create_app(manager, settings, with_viewer=False)) as client:
        assert client.get("/api/health").status_code == 200
        for method, path in (("get", "/api/status"), ("get", "/api/runs"), ("post", "/api/control/take-over")):
            response = getattr(client, method)(path)
            assert response.status_code == 401 and "token" in detail(response)
        assert client.get("/api/status", headers={"Authorization": f"Bearer {settings.token}"}).status_code == 200
        assert client.get(f"/api/status?token={settings.token}").status_code == 200
        assert client.get("/api/status?token=wrong").status_code == 401
        with pytest.raises(WebSocketDisconnect):
            with client.websocket_connect("/ws") as ws:
                ws.receive_text()
        with client.websocket_connect(f"/ws?token={settings.token}") as ws:
            assert '"status"' in ws.receive_text()


def test_a_loopback_console_refuses_other_sites_and_rebound_names(tmp_path):
    manager = tiny_manager(tmp_path)
    with TestClient(create_app(manager, ServerSettings(), with_viewer=False), base_url=LOOPBACK) as client:
        status_ws = LOOPBACK.replace("http", "ws") + "/ws"  # TestClient's relative WebSocket URLs name "testserver"
        assert client.get("/api/status").status_code == 200
        own_page = {"Origin": LOOPBACK, "Sec-Fetch-Site": "same-origin"}
        assert client.post("/api/control/take-over", headers=own_page).status_code == 409  # allowed: no live run
        attacks = (
            {"Origin": "https://evil.example"},  # a cross-site form post or fetch
            {"Origin": "http://127.0.0.1:8888"},  # another local server's page (a notebook, a saved file)
            {"Origin": "null"},  # a sandboxed or file page
            {"Sec-Fetch-Site": "cross-site"},  # an <img> or <script> GET from another site sends no Origin
            {"Host": "evil.example:8000"},  # a DNS-rebound name that resolves to 127.0.0.1
        )
        for headers in attacks:
            response = client.post("/api/control/take-over", headers=headers)
            assert response.status_code == 403 and "loopback" in detail(response), headers
            assert client.get("/api/runs", headers=headers).status_code == 403
            with pytest.raises(WebSocketDisconnect) as refused:
                with client.websocket_connect(status_ws, headers=headers) as ws:
                    ws.receive_text()
            assert refused.value.code == 4403 and "loopback" in refused.value.reason
        assert client.get("/api/health", headers=attacks[0]).status_code == 200  # liveness stays open
        forwarded = {"Host": "localhost:9000", "Origin": "http://localhost:9000"}  # an SSH forward to another port
        assert client.get("/api/status", headers=forwarded).status_code == 200
        with client.websocket_connect(status_ws, headers={"Origin": LOOPBACK}) as ws:
            assert '"status"' in ws.receive_text()
        for ipv6 in ({"Host": "[::1]:8000"}, {"Host": "[::1]:8000", "Origin": "http://[::1]:8000"}):
            assert client.get("/api/status", headers=ipv6).status_code == 200


def test_runs_listing_skips_folders_it_cannot_serve(tmp_path, live):
    client, manager = live
    runs_dir = manager.config.runs_dir
    for name, spec in (("not-an-object", "[1, 2]"), ("bad json", "{"), ("fine\n", "{}")):
        (runs_dir / name).mkdir(exist_ok=True)
        (runs_dir / name / "run.json").write_text(spec)
    try:
        response = client.get("/api/runs")
        assert response.status_code == 200
        names = [r["name"] for r in response.json()]
        assert "live" in names and not {"not-an-object", "bad json", "fine\n"} & set(names)
    finally:
        for name in ("not-an-object", "bad json", "fine\n"):
            shutil.rmtree(runs_dir / name)


@pytest.mark.slow  # a live run (seconds)
def test_a_console_run_keeps_its_learner_and_a_restart_under_its_name_goes_on_from_it(tmp_path):
    from console.live.run_manager import StartRequest
    from console.run.training import trained_policy

    manager = tiny_manager(tmp_path, realtime_hz=200.0)
    manager.start(StartRequest(budget_minutes=5, name="again"))
    wait_running(manager)
    wait_for(lambda: manager.run.runtime.learner.iteration >= 3, 120)
    manager.stop()
    assert manager.state == "finished", manager.error
    run_dir = tmp_path / "runs" / "again"
    _, spec, iteration = trained_policy(run_dir)  # what `graft export` reads
    assert spec.task == manager.request.task and iteration == manager.run.runtime.learner.iteration >= 3
    episodes = manager.status()["episode"]

    # A new start under the name builds the run from its logs and its learner checkpoint (its learner
    # process started paused, so no update can run before the check).
    run = manager._build(StartRequest(budget_minutes=5, name="again"))
    learner = run.runtime.learner
    learner.pause()
    learner.start()
    try:
        wait_for(lambda: learner.stats()["state"] == "running" and learner.publisher.latest() is not None, 120)
        assert learner.iteration == iteration, "the learner started over from the prior"
        assert run.runtime.episode_index == episodes
        assert learner.publisher.latest().version == iteration  # the actor starts from those weights
    finally:
        learner.stop(save=False)
        manager.live.close()


@pytest.mark.slow  # a live run (seconds)
def test_a_paced_console_run_waits_for_its_learner_records_the_ratio_and_says_so(tmp_path):
    from console.live.run_manager import StartRequest
    from console.viewer.status_panel import pacing_line

    # A sim at 200 Hz outruns the learner process, so keeping 0.5 updates per env step makes the loop wait.
    manager = tiny_manager(tmp_path, realtime_hz=200.0, updates_per_env_step=0.5)
    manager.start(StartRequest(budget_minutes=5, name="paced"))
    wait_running(manager)
    try:
        wait_for(lambda: (manager.status().get("pacing") or {}).get("held_s", 0) > 0.5, 120)
        runtime = manager.run.runtime
        start_steps, start_iteration = runtime._pacing_origin
        assert runtime.learner.iteration >= start_iteration + 0.5 * (runtime.env_steps - 1 - start_steps)
        pacing = manager.status()["pacing"]
        assert pacing["updates_per_env_step"] == 0.5 and 0 < pacing["held_share"] <= 1
        assert json.loads((tmp_path / "runs" / "paced" / "run.json").read_text())["updates_per_env_step"] == 0.5
        line = pacing_line({**pacing, "held_share": 0.4})
        assert "waits for the learner 40% of the time" in line and "0.5 updates per env step" in line
        assert pacing_line({**pacing, "held_share": 0.01}) == ""  # a wait too short to notice is not said
    finally:
        manager.stop(wait=60)


def test_control_without_a_live_run(tmp_path):
    manager = tiny_manager(tmp_path)
    with TestClient(create_app(manager, ServerSettings(), with_viewer=False), base_url=LOOPBACK) as client:
        response = client.post("/api/control/take-over")
        assert response.status_code == 409 and "no live run" in detail(response)
        assert client.post("/api/run/pause").status_code == 409
        assert client.post("/api/run/stop").status_code == 409


@pytest.mark.slow  # 4.9 s of the fast tier's minute
def test_episode_converts_to_rerun_and_opens_in_the_bundled_viewer(live, console_root, tmp_path):
    from rerun.chunk import RrdReader

    client, manager = live
    name = client.get("/api/runs/live/episodes").json()["episodes"][0]["name"]
    response = client.get(f"/api/runs/live/episodes/{name}/rrd")
    assert response.status_code == 200
    assert response.content[:4] == b"RRF2", "not a Rerun .rrd stream"
    response_bytes = response.content
    rrd = tmp_path / "episode.rrd"
    rrd.write_bytes(response.content)
    record = read_episode(console_root / "runs" / "live" / "episodes" / f"{name}.mcap").record
    reader = RrdReader(rrd)
    assert [(r.application_id, r.recording_id) for r in reader.recordings()] == [("graft_episode", record.episode_id)]
    rows: dict[str, int] = {}
    for chunk in reader.stream():
        rows[chunk.entity_path] = rows.get(chunk.entity_path, 0) + chunk.num_rows
    frames, steps = len(record.observations), record.length
    for view in record.observations[0]["images"]:  # every camera image of the episode, one per frame
        assert rows.get(f"/camera/{view}") == frames, (view, rows)
    assert rows.get("/world/ee") == frames
    assert rows.get("/intervention") == rows.get("/reward") == rows.get("/action/gripper") == steps
    # The viewer streams a url= only when it is absolute and its path ends in .rrd: a relative path, or one
    # ending in /rrd, leaves it on its welcome page ("Failed to parse URL").
    response = client.get(f"/api/runs/live/episodes/{name}/rerun", follow_redirects=False)
    assert response.status_code == 307
    location = urllib.parse.urlsplit(response.headers["location"])
    assert location.path == "/rerun/index.html"
    (url,) = urllib.parse.parse_qs(location.query)["url"]
    assert url == f"{LOOPBACK}/api/runs/live/episodes/{name}/recording.rrd"
    assert client.get(url).content == response_bytes
    assert client.get("/rerun/secrets.txt").status_code == 404
    # With a token: the recording's URL carries it; the viewer's own files, loaded by relative URLs, need none.
    settings = ServerSettings.for_host("0.0.0.0", 8000, 8080)
    tokened = TestClient(create_app(manager, settings, with_viewer=False))  # no lifespan: the live run goes on
    response = tokened.get(f"/api/runs/live/episodes/{name}/rerun?token={settings.token}", follow_redirects=False)
    (url,) = urllib.parse.parse_qs(urllib.parse.urlsplit(response.headers["location"]).query)["url"]
    assert urllib.parse.urlsplit(url).path.endswith("/recording.rrd") and f"token={settings.token}" in url
    assert tokened.get(url).content == response_bytes
    assert tokened.get(url.split("?")[0]).status_code == 401
    assert tokened.get("/rerun/index.html").status_code == 200


def test_a_local_run_is_one_worker_that_the_worker_routes_reach(live):
    client, manager = live
    listed = client.get("/api/workers").json()
    assert [w["worker"] for w in listed] == [0] and listed[0]["episodes"] >= 1 and listed[0]["driver"] is None
    assert "workers" not in manager.status()  # the status lists workers for a Ray run only
    assert len(client.get("/api/workers/0/metrics").json()) == len(manager.history())
    view = manager.status()["views"][0]
    image = client.get(f"/api/workers/0/cameras/{view}.png")
    assert image.status_code == 200 and image.content[:4] == b"\x89PNG"
    assert client.post("/api/workers/1/take-over", headers=ALICE).status_code == 404
    try:
        assert client.post("/api/workers/0/take-over", json={"lease_s": 30}, headers=ALICE).json()["owner"] == "alice"
        assert manager.driver()["owner"] == "alice"  # the same robot as /api/control
        assert client.post("/api/workers/0/action", json={"action": [0] * 6 + [1]}, headers=BOB).status_code == 409
    finally:
        assert client.post("/api/workers/0/hand-back", headers=ALICE).status_code == 200
    assert manager.driver()["owner"] is None
