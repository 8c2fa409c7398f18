"""`graft bench console`: control-loop rate with the learner running, take-over latency, camera stream frame rate.

The whole console runs as `graft console` runs it (FastAPI + viser in one process, the run manager's
episode thread at 10 Hz, the learner thread), and a WebSocket client stands in for a browser on the
camera + attention stream. Take-over latency is measured from the API call to the first step that
executes the person's action (h = 1).
"""

from __future__ import annotations

import argparse
import json
import random
import socket
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

TARGET_HZ, TARGET_P99_MS, TARGET_TAKEOVER_MS, TARGET_FPS = 10.0, 150.0, 150.0, 5.0


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--task", default="centrifuge_tube_load", help="sim task")
    parser.add_argument("--method", default="graft", help="method preset")
    parser.add_argument("--seconds", type=float, default=60.0, help="control-loop measurement window, s")
    parser.add_argument("--takeovers", type=int, default=10, help="take-over latency samples")
    parser.add_argument("--prior-dir", default=None, help="prior checkpoint (default: the embedded one, else random)")
    parser.add_argument("--num-demos", type=int, default=4, help="demonstrations recorded for the run")
    parser.add_argument("--min-online-windows", type=int, default=20, help="learning starts after this many windows")
    parser.add_argument("--out", default=None, help="also write the figures to this JSON file")


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _prior(prior_dir: str | None, scratch: Path) -> tuple[str, str]:
    """(prior folder, what it is): the embedded prior when present, else random weights of the default size."""
    from console.success_bench import portable_path
    from graft_core.checkpoint import DEFAULT_PRIOR_DIR, PriorModel, save_prior
    from graft_core.config import method_config

    chosen = Path(prior_dir) if prior_dir else DEFAULT_PRIOR_DIR
    if (chosen / "config.json").is_file():
        return str(chosen), f"prior {portable_path(chosen)}"  # no machine's folders in written figures
    # The speed figures depend on the model's size, not its weights.
    save_prior(scratch / "prior", PriorModel(method_config("graft").model))
    return str(scratch / "prior"), "random-weight prior of the default model config"


class _CameraClient(threading.Thread):
    """Counts the camera frames the console streams to a browser over /ws/cameras."""

    def __init__(self, url: str) -> None:
        super().__init__(daemon=True)
        self.url, self.times, self.stop_event = url, [], threading.Event()

    def run(self) -> None:
        from websockets.sync.client import connect

        with connect(self.url, max_size=None) as ws:
            while not self.stop_event.is_set():
                try:
                    message = json.loads(ws.recv(timeout=1.0))
                except TimeoutError:
                    continue
                if message.get("type") == "frame":
                    self.times.append((time.monotonic(), len(message["views"])))


def _percentiles(values_ms: list[float]) -> dict[str, float]:
    arr = np.asarray(values_ms, dtype=np.float64)
    return {
        "mean_ms": float(arr.mean()),
        "p50_ms": float(np.percentile(arr, 50)),
        "p99_ms": float(np.percentile(arr, 99)),
        "max_ms": float(arr.max()),
    }


def measure(args: argparse.Namespace) -> dict:
    import httpx
    import uvicorn

    from console.run_manager import ManagerConfig, RunManager
    from console.server.app import create_app
    from console.server.settings import ServerSettings

    scratch = Path(tempfile.mkdtemp(prefix="graft-bench-console-"))
    prior_dir, prior_note = _prior(args.prior_dir, scratch)
    manager = RunManager(
        ManagerConfig(
            runs_dir=scratch / "runs",
            prior_dir=prior_dir,
            num_demos=args.num_demos,
            overrides={"replay": {"min_online_windows": args.min_online_windows}},
        )
    )
    port, viser_port = _free_port(), _free_port()
    app = create_app(manager, ServerSettings(port=port, viser_port=viser_port))
    server = uvicorn.Server(uvicorn.Config(app, host="127.0.0.1", port=port, log_level="warning"))
    threading.Thread(target=server.run, daemon=True).start()
    while not server.started:
        time.sleep(0.05)
    http = httpx.Client(base_url=f"http://127.0.0.1:{port}", headers={"X-Graft-Owner": "bench"}, timeout=30)
    try:
        http.post(
            "/api/runs", json={"task": args.task, "method": args.method, "budget_minutes": 600}
        ).raise_for_status()
        while manager.state == "starting":
            time.sleep(0.2)
        if manager.state != "running":
            raise RuntimeError(f"the run did not start: {manager.error}")
        learner = manager.run.runtime.learner_thread
        print("waiting for the learner to start ...", flush=True)
        while learner.stats().get("iteration", 0) < 1:
            time.sleep(0.5)
        cameras = _CameraClient(f"ws://127.0.0.1:{port}/ws/cameras")
        cameras.start()
        time.sleep(2.0)
        live = manager.live
        live.step_periods.clear()
        iteration0, t0 = learner.stats()["iteration"], time.monotonic()
        frames0 = len(cameras.times)
        time.sleep(args.seconds)
        elapsed = time.monotonic() - t0
        periods_ms = [p * 1e3 for p in list(live.step_periods)]
        frames = cameras.times[frames0:]
        iterations = learner.stats()["iteration"] - iteration0

        latencies = []
        for _ in range(args.takeovers):
            time.sleep(random.uniform(0.3, 0.9))  # any phase of the control period
            teleop = manager.teleop
            start = time.monotonic()
            http.post("/api/control/take-over").raise_for_status()
            while teleop.first_driven_at is None:
                time.sleep(0.001)
            latencies.append((teleop.first_driven_at - start) * 1e3)
            http.post("/api/control/hand-back").raise_for_status()
        cameras.stop_event.set()
        image_size = manager.run.config.model.prefix.image_size
    finally:
        if manager.state in ("running", "paused", "starting"):
            manager.stop()
        server.should_exit = True
        time.sleep(1.0)
    views = frames[0][1] if frames else 0
    from console.success_bench import machine_summary
    from graft_core.checkpoint import prior_identity

    return {
        "prior_note": prior_note,
        **prior_identity(Path(prior_dir)),  # "prior", "prior_config": fingerprints naming which one ran
        "machine": machine_summary(),
        "task": args.task,
        "method": args.method,
        "image_size": image_size,
        "seconds": elapsed,
        "control": {"rate_hz": len(periods_ms) / (sum(periods_ms) / 1e3), **_percentiles(periods_ms)},
        "learner_steps_per_s": iterations / elapsed,
        "takeover": _percentiles(latencies),
        "camera_stream": {"frames_per_s_per_view": len(frames) / elapsed, "views": views},
        "viewer_painted_frames": app.state.camera_stream.painted,
    }


def run(args: argparse.Namespace) -> int:
    figures = measure(args)
    control, takeover, stream = figures["control"], figures["takeover"], figures["camera_stream"]
    rows = [
        ("control loop rate (Hz)", control["rate_hz"], f">= {TARGET_HZ:g}"),
        ("control step period p50 (ms)", control["p50_ms"], ""),
        ("control step period p99 (ms)", control["p99_ms"], f"< {TARGET_P99_MS:g}"),
        ("control step period max (ms)", control["max_ms"], ""),
        ("learner iterations/s (running)", figures["learner_steps_per_s"], "> 0"),
        ("take over -> first h=1 step p50 (ms)", takeover["p50_ms"], ""),
        ("take over -> first h=1 step p99 (ms)", takeover["p99_ms"], f"< {TARGET_TAKEOVER_MS:g}"),
        ("take over -> first h=1 step max (ms)", takeover["max_ms"], ""),
        ("camera + overlay stream (frames/s per view)", stream["frames_per_s_per_view"], f">= {TARGET_FPS:g}"),
    ]
    print(
        f"graft bench console: {figures['task']}, {figures['method']}, {figures['prior_note']}, "
        f"{figures['seconds']:.0f} s with the learner running"
    )
    width = max(len(r[0]) for r in rows)
    print(f"{'figure':<{width}} {'value':>10} {'target':>10}")
    print("-" * (width + 22))
    for name, value, target in rows:
        print(f"{name:<{width}} {value:>10.2f} {target:>10}")
    if args.out:
        Path(args.out).write_text(json.dumps(figures, indent=2))
        print(f"wrote {args.out}")
    return 0
