"""A console run on a loopback Ray node: two workers feed one learner, the console lists both workers' episodes,
a person takes over the remote one, drives it and hands it back, and the run goes on when it dies."""

from __future__ import annotations

import dataclasses

import pytest
from fastapi.testclient import TestClient

from tests.console.helpers import LOOPBACK, tiny_manager, wait_for, wait_running

pytestmark = pytest.mark.slow
ray = pytest.importorskip("ray")

ALICE, BOB = {"X-Graft-Owner": "alice"}, {"X-Graft-Owner": "bob"}
HOLD_OPEN = [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0]


def test_a_ray_console_lists_every_workers_episodes_and_a_person_drives_a_remote_worker(tmp_path):
    from console.live.run_manager import RunManager, StartRequest
    from console.server.app import create_app
    from console.server.settings import ServerSettings

    local = tiny_manager(tmp_path)
    manager = RunManager(dataclasses.replace(local.config, backend="ray", workers=2))
    app = create_app(manager, ServerSettings(), with_viewer=False)
    with TestClient(app, base_url=LOOPBACK) as client:
        manager.start(StartRequest(budget_minutes=10, name="ray"))
        try:
            wait_running(manager, 240)

            def both_finished_one() -> list | None:
                listed = client.get("/api/workers").json()
                done = len(listed) == 2 and all(w.get("episodes", 0) >= 1 for w in listed)
                return listed if done else None

            listed = wait_for(both_finished_one, 240, 0.5)
            assert [w["worker"] for w in listed] == [0, 1] and listed[1]["state"] == "running"
            assert manager.status()["workers"][1]["worker"] == 1
            assert client.get("/api/workers/1/metrics").json()[0]["episode"] == 0

            # A person takes the remote worker over: one driver at a time, worker 0 stays the policy's.
            answer = client.post("/api/workers/1/take-over", json={"lease_s": 120}, headers=ALICE)
            assert answer.status_code == 200 and answer.json()["owner"] == "alice"
            assert client.post("/api/workers/1/take-over", headers=BOB).status_code == 409
            assert client.post("/api/workers/1/action", json={"action": HOLD_OPEN}, headers=BOB).status_code == 409
            assert manager.driver()["owner"] is None
            wait_for(lambda: client.get("/api/workers").json()[1]["driver"] == "alice", 10, 0.2)
            before = len(client.get("/api/workers/1/metrics").json())

            def driven_episode() -> dict | None:
                drive = client.post("/api/workers/1/action", json={"action": HOLD_OPEN}, headers=ALICE)
                assert drive.status_code == 200
                rows = client.get("/api/workers/1/metrics").json()
                return rows[before] if len(rows) > before else None

            row = wait_for(driven_episode, 120, 0.1)
            assert row["intervened"] and row["intervention_steps"] > 0 and not row["autonomous_success"]

            view = manager.status()["views"][0]
            image = client.get(f"/api/workers/1/cameras/{view}.png")
            assert image.status_code == 200 and image.headers["content-type"] == "image/png"
            assert image.content[:8] == b"\x89PNG\r\n\x1a\n"
            assert client.get("/api/workers/1/cameras/nowhere.png").status_code == 404
            assert client.post("/api/workers/5/take-over", headers=ALICE).status_code == 404

            assert client.post("/api/workers/1/hand-back", headers=ALICE).json()["owner"] is None
            wait_for(lambda: client.get("/api/workers").json()[1]["driver"] is None, 10, 0.2)

            # The remote worker dies: it is listed so, a person's call to it is refused, worker 0 goes on.
            episodes = manager.status()["episode"]
            ray.kill(manager.ray_workers.actor(1))
            wait_for(lambda: client.get("/api/workers").json()[1]["state"] == "died", 30, 0.2)
            assert client.post("/api/workers/1/take-over", headers=ALICE).status_code == 409
            wait_for(lambda: manager.status()["episode"] > episodes, 60, 0.2)
            assert manager.state == "running"
        finally:
            manager.stop(wait=120)
    assert manager.state == "finished", manager.error
    assert not ray.is_initialized()  # the console's Ray node went with the run
    run_dir = tmp_path / "runs" / "ray"
    assert (run_dir / "checkpoints" / "learner.pt").is_file()
    for worker in (0, 1):
        assert list((run_dir / "workers" / f"w{worker}" / "episodes").glob("*.mcap"))
