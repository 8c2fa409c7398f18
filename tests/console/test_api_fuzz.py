"""The console API fuzzed from its own OpenAPI schema (schemathesis) against a live console on loopback.

A tiny run is live while every operation but `POST /api/run/stop` (which would end it for the rest)
gets a fixed number of generated requests under a fixed seed, valid and invalid ones. Every response
must be documented: no 5xx, a status code the operation lists, a body that matches the schema of that
status, the headers it names, and invalid requests refused. No request may hang (each has a timeout).
A refused request must change nothing: the run's state, who drives, the pause, the runs folder and
every episode log that existed before it are compared before and after each one.

Half of the valid requests to the episode routes name the live run and one of its real logs, so the
fuzzer reaches the handlers behind the 404s (mask saves among them) and not only the lookups.
"""

from __future__ import annotations

import contextlib
import hashlib
import itertools
import socket
import threading
import time
from pathlib import Path

import pytest

schemathesis = pytest.importorskip("schemathesis")  # the dev extra installs it

import uvicorn  # noqa: E402
from schemathesis import GenerationMode  # noqa: E402
from schemathesis.config import SchemathesisConfig  # noqa: E402

from console.live.run_manager import RunError, StartRequest  # noqa: E402
from console.server.app import create_app  # noqa: E402
from console.server.settings import ServerSettings  # noqa: E402
from tests.console.helpers import tiny_manager, wait_for, wait_running  # noqa: E402

pytestmark = pytest.mark.slow

SEED = 20240611
MAX_EXAMPLES = 5  # per operation and generation mode; with the coverage phase's cases, ~700 requests in all
REQUEST_TIMEOUT_S = 10.0  # a request that takes longer counts as a hang
CHECKS = {
    "not_a_server_error": {"enabled": True},
    "status_code_conformance": {"enabled": True},
    "content_type_conformance": {"enabled": True},
    "response_schema_conformance": {"enabled": True},
    "response_headers_conformance": {"enabled": True},
    "negative_data_rejection": {"enabled": True},
    "unsupported_method": {"enabled": True},
    "allow_header_conformance": {"enabled": True},
    # Schema-valid requests may still be refused for what no schema can say (a zero quaternion, masks
    # of another shape than the episode's, a frame past its end): those 422s are documented.
    "positive_data_acceptance": {"enabled": True, "expected-statuses": ["2XX", "3XX", 401, 403, 404, 409, 422]},
}


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class LiveConsole:
    """The FastAPI app under uvicorn on a loopback port, with a tiny run live."""

    def __init__(self, root: Path) -> None:
        self.root = root
        self.manager = tiny_manager(root)
        self.port = _free_port()
        app = create_app(self.manager, ServerSettings(port=self.port), with_viewer=False)
        config = uvicorn.Config(app, host="127.0.0.1", port=self.port, log_level="warning")
        self.server = uvicorn.Server(config)
        self.thread = threading.Thread(target=self.server.run, daemon=True)

    @property
    def url(self) -> str:
        return f"http://127.0.0.1:{self.port}"

    def start(self) -> None:
        self.thread.start()
        wait_for(lambda: self.server.started, 30)
        self.manager.start(StartRequest(budget_minutes=30, name="live"))
        wait_running(self.manager)
        wait_for(lambda: self.manager.status().get("episode", 0) >= 1, 60)  # an episode log exists

    def stop(self) -> None:
        with contextlib.suppress(RunError):  # it may have finished meanwhile
            self.manager.stop(wait=60)
        self.server.should_exit = True
        self.thread.join(60)

    def snapshot(self) -> dict:
        """What a refused request must leave as it was.

        Files: every run folder, and each finished file but those the live run appends to or rewrites on
        its own (metrics, verdicts, learner checkpoints); an episode being written is a `.partial`. Who
        drives is left out while a lease runs, as a lease can run out between two reads by itself.
        """
        manager = self.manager
        teleop, live = manager.teleop, manager.live
        files = {}
        for path in sorted(manager.config.runs_dir.rglob("*")):
            if path.is_file() and path.suffix in (".mcap", ".json"):
                files[str(path.relative_to(self.root))] = hashlib.sha1(path.read_bytes()).hexdigest()
        leased = teleop is not None and teleop._lease_s is not None
        return {
            "state": manager.state,
            "run": manager.name,
            "paused": None if live is None else live.paused,
            "driver": "leased" if leased else (None if teleop is None else teleop.owner),
            "runs": sorted(p.name for p in manager.config.runs_dir.iterdir()),
            "files": files,
        }


def _unchanged(before: dict, after: dict) -> dict:
    """The parts of `before` that differ in `after` (files that appeared since are not a change)."""
    diff = {k: (before[k], after[k]) for k in before if k != "files" and before[k] != after[k]}
    if after["driver"] == "leased" or before["driver"] == "leased":
        diff.pop("driver", None)
    changed = {name for name, digest in before["files"].items() if after["files"].get(name) != digest}
    if changed:
        diff["files"] = sorted(changed)
    return diff


@pytest.fixture(scope="module")
def console(tmp_path_factory):
    c = LiveConsole(tmp_path_factory.mktemp("fuzz"))
    c.start()
    yield c
    c.stop()


def _config() -> SchemathesisConfig:
    return SchemathesisConfig.from_dict(
        {
            "seed": SEED,
            "suppress-health-check": ["all"],
            "request-timeout": REQUEST_TIMEOUT_S,
            "generation": {"max-examples": MAX_EXAMPLES, "mode": "all", "database": "none"},
            "phases": {"stateful": {"enabled": False}},
            "checks": CHECKS,
        }
    )


# The schema the app builds, read at collection (test_the_live_console_serves_this_schema checks that the
# live console serves the same one); the requests go to the live console.
OPENAPI = create_app(None, ServerSettings(), with_viewer=False).openapi()  # the routes need no manager to list
schema = schemathesis.openapi.from_dict(OPENAPI, config=_config()).exclude(path="/api/run/stop")
_turn = itertools.count()


def _aim_at_real_logs(case, console: LiveConsole) -> None:
    """Every other valid request to an episode route names the live run and one of its logs."""
    params = case.path_parameters or {}
    if "run" not in params or case._meta is None or case._meta.generation.mode != GenerationMode.POSITIVE:
        return
    if next(_turn) % 2:
        return
    run_dir = console.manager.config.runs_dir / "live"
    params["run"] = "live"
    if "name" in params:
        kind = params.get("kind") if params.get("kind") in ("episodes", "demos") else "demos"
        logs = sorted((run_dir / kind).glob("*.mcap"))
        if logs:
            params["kind"], params["name"] = kind, logs[0].name.removesuffix(".mcap")
    if "view" in params:
        params["view"], params["t"] = "side", 0


def test_the_live_console_serves_this_schema(console):
    import httpx

    assert httpx.get(f"{console.url}/openapi.json", timeout=REQUEST_TIMEOUT_S).json() == OPENAPI
    files = console.snapshot()["files"]  # what the refusals are compared on: the run's logs among them
    assert any("/demos/" in name for name in files) and any("/episodes/" in name for name in files), files


@schema.parametrize()
def test_every_response_is_documented_and_refusals_change_nothing(case, console):
    _aim_at_real_logs(case, console)
    before = console.snapshot()
    start = time.monotonic()
    response = case.call(base_url=console.url, timeout=REQUEST_TIMEOUT_S)
    elapsed = time.monotonic() - start
    assert elapsed < REQUEST_TIMEOUT_S, f"{case.method} {case.formatted_path} took {elapsed:.1f} s"
    case.validate_response(response)
    if response.status_code >= 400:
        diff = _unchanged(before, console.snapshot())
        assert not diff, f"refused {case.method} {case.formatted_path} ({response.status_code}) changed {diff}"
    assert console.manager.state in ("running", "paused"), console.manager.error
