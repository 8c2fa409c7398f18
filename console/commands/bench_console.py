"""`graft bench console`: control-loop rate with the learner running, take-over latency, camera stream frame rate.

The whole console runs as `graft console` runs it (FastAPI + viser in one process, the run manager's
episode thread at 10 Hz, the learner), and a WebSocket client stands in for a browser on the
camera + attention stream. Take-over latency is measured from the API call to the first step that
executes the person's action (h = 1).

`--clients N [N ...]` measures instead the loop against browsers: for each N, N dashboard clients
(each as web/dashboard.js: /api/options once, /api/runs every 5 s, the /ws status socket and the
/ws/cameras stream) and N 3D view clients (each opens viser's WebSocket as the page does: its
subprotocol, its own page's Origin, and reads every message) connect from another process, as
browsers on the lab machine would; the loop's rate and step period percentiles come from the run,
each client's update rates from the client. `--slow-client` then adds, to the largest N, one client
that reads its sockets very slowly (a tiny receive buffer, one message every few seconds, on the 3D
view and on the camera stream) and measures the others' update rates again beside it.
"""

from __future__ import annotations

import argparse
import json
import os
import random
import socket
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

TARGET_HZ, TARGET_P99_MS, TARGET_TAKEOVER_MS, TARGET_FPS = 10.0, 120.0, 150.0, 5.0
CLIENTS_TARGET_P99_MS, CLIENTS_TARGET_AT = 120.0, 3  # with 3 dashboard + 3 3D view clients
RUNS_POLL_S = 5.0  # web/dashboard.js refreshes the run list this often
SLOW_READ_PERIOD_S, SLOW_RCVBUF = 3.0, 4096  # the slow client: one message per period, a tiny socket buffer


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--task", default="centrifuge_tube_load", help="sim task")
    parser.add_argument("--method", default="graft", help="method preset")
    parser.add_argument("--seconds", type=float, default=60.0, help="control-loop measurement window, s")
    parser.add_argument("--takeovers", type=int, default=10, help="take-over latency samples")
    parser.add_argument("--prior-dir", default=None, help="prior checkpoint (default: the embedded one, else random)")
    parser.add_argument("--num-demos", type=int, default=4, help="demonstrations recorded for the run")
    parser.add_argument("--min-online-windows", type=int, default=20, help="learning starts after this many windows")
    parser.add_argument("--out", default=None, help="also write the figures to this JSON file")
    parser.add_argument("--standalone-steps", type=int, default=30, help="timed learner steps alone afterwards")
    parser.add_argument(
        "--learner", choices=("process", "thread"), default="process", help="where the run's learner runs"
    )
    parser.add_argument(
        "--clients",
        type=int,
        nargs="+",
        default=None,
        metavar="N",
        help="measure the loop with N dashboard + N 3D view clients, for each N given (0: none; --seconds each)",
    )
    parser.add_argument(
        "--slow-client", action="store_true", help="with --clients: add one slow reader to the largest N"
    )


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _prior(prior_dir: str | None, scratch: Path) -> tuple[str, str]:
    """(prior folder, what it is): the embedded prior when present, else random weights of the default size."""
    from console.bench.success import portable_path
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


LATE_MS = 110.0  # a step period this long is a late step (the period is 100 ms)


def replan_figures(plans: list[tuple[float, bool]]) -> dict[str, float]:
    """The chunks the actor took up in the window: how many, how many were prepared in the loop's wait for
    the next period (`ChunkActor.prepare`) rather than sampled inside a step, and their compute time."""
    seconds = [latency * 1e3 for latency, _ in plans]
    return {
        "replans": len(plans),
        "prepared_in_wait": sum(ahead for _, ahead in plans),
        **({f"compute_{k}": v for k, v in _percentiles(seconds).items()} if seconds else {}),
    }


def time_shares(before: dict, after: dict) -> dict[str, float]:
    """How the learner process spent the window (`learner_time/*` of its stats at both ends), as shares."""
    spent = {
        key.split("/", 1)[1]: after[key] - before.get(key, 0.0) for key in after if key.startswith("learner_time/")
    }
    total = sum(spent.values())
    return {k: v / total for k, v in spent.items()} if total > 0 else {}


def late_steps(periods_ms: list[float], positions: list[int], execute_steps: int) -> dict[str, float]:
    """Where the late periods fall: how many, how many end at one of an episode's first three steps (the
    boundary's work: the last episode shipped, new weights loaded), and how many at a step where the actor
    replans (every `execute_steps` steps from the episode's start, unless a person took over)."""
    late = [pos for period, pos in zip(periods_ms, positions, strict=True) if period > LATE_MS]
    return {
        "late_ms": LATE_MS,
        "late": len(late),
        "steps": len(periods_ms),
        "late_at_episode_start": sum(pos < 3 for pos in late),
        "late_at_replan": sum(pos % execute_steps == 0 for pos in late),
    }


def _percentiles(values_ms: list[float]) -> dict[str, float]:
    arr = np.asarray(values_ms, dtype=np.float64)
    return {
        "mean_ms": float(arr.mean()),
        "p50_ms": float(np.percentile(arr, 50)),
        "p99_ms": float(np.percentile(arr, 99)),
        "max_ms": float(arr.max()),
    }


class _Console:
    """The whole console on free loopback ports, with a run started from `args` and its learner running."""

    def __init__(self, args: argparse.Namespace) -> None:
        import httpx
        import uvicorn

        from console.live.run_manager import ManagerConfig, RunManager
        from console.server.app import create_app
        from console.server.settings import ServerSettings

        scratch = Path(tempfile.mkdtemp(prefix="graft-bench-console-"))
        self.prior_dir, self.prior_note = _prior(args.prior_dir, scratch)
        self.manager = RunManager(
            ManagerConfig(
                runs_dir=scratch / "runs",
                prior_dir=self.prior_dir,
                num_demos=args.num_demos,
                overrides={"replay": {"min_online_windows": args.min_online_windows}},
                learner=args.learner,
            )
        )
        self.port, self.viser_port = _free_port(), _free_port()
        self.app = create_app(self.manager, ServerSettings(port=self.port, viser_port=self.viser_port))
        config = uvicorn.Config(self.app, host="127.0.0.1", port=self.port, log_level="warning")
        self.server = uvicorn.Server(config)
        threading.Thread(target=self.server.run, daemon=True).start()
        while not self.server.started:
            time.sleep(0.05)
        self.http = httpx.Client(
            base_url=f"http://127.0.0.1:{self.port}", headers={"X-Graft-Owner": "bench"}, timeout=30
        )
        self.args = args

    def start_run(self) -> None:
        manager, args = self.manager, self.args
        self.http.post(
            "/api/runs", json={"task": args.task, "method": args.method, "budget_minutes": 600}
        ).raise_for_status()
        while manager.state == "starting":
            time.sleep(0.2)
        if manager.state != "running":
            raise RuntimeError(f"the run did not start: {manager.error}")
        learner = manager.run.runtime.learner
        print("waiting for the learner to start ...", flush=True)
        while learner.stats().get("iteration", 0) < 1:
            time.sleep(0.5)

    def close(self) -> None:
        if self.manager.state in ("running", "paused", "starting"):
            self.manager.stop()
        self.server.should_exit = True
        time.sleep(1.0)


def measure(args: argparse.Namespace) -> dict:
    console = _Console(args)
    manager, app, http, port = console.manager, console.app, console.http, console.port
    prior_dir, prior_note = console.prior_dir, console.prior_note
    try:
        console.start_run()
        learner = manager.run.runtime.learner
        from console.bench.standalone import wait_for_warm_cache

        wait_for_warm_cache(learner, 300.0)
        cameras = _CameraClient(f"ws://127.0.0.1:{port}/ws/cameras")
        cameras.start()
        time.sleep(2.0)
        live = manager.live
        live.step_periods.clear()
        live.step_positions.clear()
        actor = manager.run.runtime.actor
        actor.recent_plans.clear()
        stats0 = learner.stats()
        iteration0, t0 = stats0["iteration"], time.monotonic()
        frames0 = len(cameras.times)
        time.sleep(args.seconds)
        elapsed = time.monotonic() - t0
        periods_ms, positions = [p * 1e3 for p in list(live.step_periods)], list(live.step_positions)
        n = min(len(periods_ms), len(positions))  # the loop may have stepped between the two reads
        periods_ms, positions = periods_ms[:n], positions[:n]
        plans = list(actor.recent_plans)
        execute_steps = manager.run.runtime.actor.execute_steps
        frames = cameras.times[frames0:]
        stats1 = learner.stats()
        iterations = stats1["iteration"] - iteration0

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
        run_dir = manager.run.run_dir
    finally:
        console.close()
    from console.bench.standalone import standalone_updates_per_s

    print("timing the same update alone ...", flush=True)
    alone = standalone_updates_per_s(run_dir, args.standalone_steps)
    views = frames[0][1] if frames else 0
    from console.bench.success import machine_summary
    from graft_core.checkpoint import prior_identity

    return {
        "prior_note": prior_note,
        **prior_identity(Path(prior_dir)),  # "prior", "prior_config": fingerprints naming which one ran
        "machine": machine_summary(),
        "task": args.task,
        "method": args.method,
        "learner": args.learner,
        "image_size": image_size,
        "seconds": elapsed,
        "control": {"rate_hz": len(periods_ms) / (sum(periods_ms) / 1e3), **_percentiles(periods_ms)},
        "late_steps": late_steps(periods_ms, positions, execute_steps),
        "replans": replan_figures(plans),
        "learner_time_shares": time_shares(stats0, stats1),
        "cache_misses": stats1.get("cache/misses", 0.0) - stats0.get("cache/misses", 0.0),
        "cache_miss_seconds": stats1.get("cache/miss_seconds", 0.0) - stats0.get("cache/miss_seconds", 0.0),
        "learner_steps_per_s": iterations / elapsed,
        "standalone_steps_per_s": alone,
        "ratio_to_standalone": iterations / elapsed / alone,
        "takeover": _percentiles(latencies),
        "camera_stream": {"frames_per_s_per_view": len(frames) / elapsed, "views": views},
        "viewer_painted_frames": app.state.camera_stream.painted,
    }


def run(args: argparse.Namespace) -> int:
    if args.clients:
        return run_clients(args)
    figures = measure(args)
    control, takeover, stream = figures["control"], figures["takeover"], figures["camera_stream"]
    rows = [
        ("control loop rate (Hz)", control["rate_hz"], f">= {TARGET_HZ:g}"),
        ("control step period p50 (ms)", control["p50_ms"], ""),
        ("control step period p99 (ms)", control["p99_ms"], f"< {TARGET_P99_MS:g}"),
        ("control step period max (ms)", control["max_ms"], ""),
        ("learner updates/s beside the loop", figures["learner_steps_per_s"], "> 0"),
        ("the same update alone (updates/s)", figures["standalone_steps_per_s"], ""),
        ("beside the loop / alone", figures["ratio_to_standalone"], ">= 0.9"),
        ("take over -> first h=1 step p50 (ms)", takeover["p50_ms"], ""),
        ("take over -> first h=1 step p99 (ms)", takeover["p99_ms"], f"< {TARGET_TAKEOVER_MS:g}"),
        ("take over -> first h=1 step max (ms)", takeover["max_ms"], ""),
        ("camera + overlay stream (frames/s per view)", stream["frames_per_s_per_view"], f">= {TARGET_FPS:g}"),
    ]
    late = figures["late_steps"]
    rows += [
        (f"late steps (period > {late['late_ms']:g} ms)", late["late"], f"of {late['steps']}"),
        ("... of them at an episode's first 3 steps", late["late_at_episode_start"], ""),
        ("... of them at a replanning step", late["late_at_replan"], ""),
    ]
    rows += [(f"learner's time: {k}", v, "") for k, v in figures["learner_time_shares"].items()]
    rows += [
        ("... prefix passes for frames new to its cache", figures["cache_misses"], ""),
        ("... seconds spent on them", figures["cache_miss_seconds"], f"of {figures['seconds']:.0f}"),
    ]
    replans = figures["replans"]
    rows += [
        ("replans (chunks taken up)", replans["replans"], ""),
        ("... of them prepared in the wait for the period", replans["prepared_in_wait"], ""),
        ("replan compute p50 (ms)", replans.get("compute_p50_ms", float("nan")), ""),
        ("replan compute p99 (ms)", replans.get("compute_p99_ms", float("nan")), ""),
    ]
    print(
        f"graft bench console: {figures['task']}, {figures['method']}, {figures['prior_note']}, "
        f"{figures['seconds']:.0f} s with the learner running"
    )
    from console.commands.bench import print_figures

    print_figures(rows, decimals=2, target_width=10)
    if args.out:
        Path(args.out).write_text(json.dumps(figures, indent=2))
        print(f"wrote {args.out}")
    return 0


# ----- browsers: dashboard and 3D view clients in another process ---------------------------------------------
def _counting(times: list, stop: threading.Event, receive) -> None:
    """Append the arrival time of every message `receive()` returns until `stop`."""
    while not stop.is_set():
        try:
            receive()
        except TimeoutError:
            continue
        except Exception:  # the server went away, or the socket was closed at the end
            return
        times.append(time.monotonic())


def _dashboard(port: int, stop: threading.Event, out: dict, slow: bool) -> list[threading.Thread]:
    """One dashboard tab as web/dashboard.js opens it; `slow`: only the camera stream, read slowly."""
    import httpx
    from websockets.sync.client import connect

    base, origin = f"127.0.0.1:{port}", f"http://127.0.0.1:{port}"
    threads = []

    def poll_runs() -> None:
        with httpx.Client(base_url=origin, timeout=30) as http:
            http.get("/api/options")
            while not stop.is_set():
                start = time.monotonic()
                try:
                    http.get("/api/runs").raise_for_status()
                    out["runs_ms"].append((time.monotonic() - start) * 1e3)
                except httpx.HTTPError:
                    pass
                stop.wait(RUNS_POLL_S)

    def socket(path: str, times: list) -> None:
        ws = connect(f"ws://{base}{path}", origin=origin, max_size=None, **_slow_socket(slow, port))
        with ws:
            if slow:
                _read_slowly(ws, times, stop)
            else:
                _counting(times, stop, lambda: ws.recv(timeout=1.0))

    if not slow:
        threads.append(threading.Thread(target=poll_runs, daemon=True))
        threads.append(threading.Thread(target=socket, args=("/ws", out["status"]), daemon=True))
    threads.append(threading.Thread(target=socket, args=("/ws/cameras", out["cameras"]), daemon=True))
    return threads


def _viewer(viser_port: int, stop: threading.Event, out: dict, slow: bool) -> list[threading.Thread]:
    """One 3D view page: viser's WebSocket with its subprotocol and its own page's Origin, every message read."""
    import viser
    from websockets.sync.client import connect

    def run() -> None:
        ws = connect(
            f"ws://127.0.0.1:{viser_port}",
            origin=f"http://127.0.0.1:{viser_port}",
            subprotocols=[f"viser-v{viser.__version__}"],
            max_size=None,
            **_slow_socket(slow, viser_port),
        )
        with ws:
            if slow:
                _read_slowly(ws, out["viewer"], stop)
            else:
                _counting(out["viewer"], stop, lambda: out["viewer_bytes"].append(len(ws.recv(timeout=1.0))))

    return [threading.Thread(target=run, daemon=True)]


def _slow_socket(slow: bool, port: int) -> dict:
    """For the slow client: a socket whose receive buffer holds a few KiB, and a websocket queue of one message."""
    if not slow:
        return {}
    import socket as socket_module

    sock = socket_module.socket(socket_module.AF_INET, socket_module.SOCK_STREAM)
    sock.setsockopt(socket_module.SOL_SOCKET, socket_module.SO_RCVBUF, SLOW_RCVBUF)
    sock.connect(("127.0.0.1", port))
    return {"max_queue": 1, "sock": sock}


def _read_slowly(ws, times: list, stop: threading.Event) -> None:
    while not stop.wait(SLOW_READ_PERIOD_S):
        try:
            ws.recv(timeout=1.0)
        except TimeoutError:
            continue
        except Exception:
            return
        times.append(time.monotonic())


def _client_process(port: int, viser_port: int, clients: int, slow: bool, conn) -> None:
    """Runs in its own process: `clients` dashboards and 3D views (and the slow one); reports arrival times."""
    stop = threading.Event()
    outs = [
        {"status": [], "cameras": [], "runs_ms": [], "viewer": [], "viewer_bytes": [], "slow": False}
        for _ in range(clients + int(slow))
    ]
    threads = []
    for i, out in enumerate(outs):
        out["slow"] = i == clients
        threads += _dashboard(port, stop, out, out["slow"]) + _viewer(viser_port, stop, out, out["slow"])
    for t in threads:
        t.start()
    conn.send("started")
    conn.recv()  # the end of the measurement
    stop.set()
    for t in threads:
        t.join(5)
    conn.send(
        [{k: v for k, v in out.items() if k != "viewer_bytes"} | {"bytes": sum(out["viewer_bytes"])} for out in outs]
    )


def _rates(outs: list[dict], t0: float, t1: float) -> dict:
    """Per-client update rates (messages/s in [t0, t1]) of the clients that read at full speed."""
    fast = [o for o in outs if not o["slow"]]

    def per_s(key: str) -> list[float]:
        return [sum(t0 <= t <= t1 for t in o[key]) / (t1 - t0) for o in fast]

    figures = {}
    for key in ("viewer", "cameras", "status"):
        rates = per_s(key)  # none without clients: the loop alone
        figures[key] = {"mean_per_s": float(np.mean(rates)), "min_per_s": float(np.min(rates))} if rates else None
    runs_ms = [ms for o in fast for ms in o["runs_ms"]]
    figures["runs_poll_p99_ms"] = float(np.percentile(runs_ms, 99)) if runs_ms else None
    slow = [o for o in outs if o["slow"]]
    if slow:
        figures["slow_client"] = {
            key: sum(t0 <= t <= t1 for t in slow[0][key]) / (t1 - t0) for key in ("viewer", "cameras")
        }
    return figures


def _rss_mib() -> float:
    import psutil

    return psutil.Process().memory_info().rss / 2**20


def _measure_setting(console: _Console, clients: int, slow: bool, seconds: float) -> dict:
    import multiprocessing

    ctx = multiprocessing.get_context("spawn")
    here, there = ctx.Pipe()
    proc = ctx.Process(target=_client_process, args=(console.port, console.viser_port, clients, slow, there))
    proc.start()
    try:
        here.recv()
        time.sleep(3.0)  # connected, the 3D views' scene replayed
        live = console.manager.live
        live.step_periods.clear()
        rss0, t0 = _rss_mib(), time.monotonic()
        time.sleep(seconds)
        t1 = time.monotonic()
        periods_ms = [p * 1e3 for p in list(live.step_periods)]
        here.send("stop")
        outs = here.recv()
    finally:
        proc.join(30)
        if proc.is_alive():
            proc.kill()
    return {
        "clients": clients,
        "slow_client": slow,
        "seconds": t1 - t0,
        "control": {"rate_hz": len(periods_ms) / (sum(periods_ms) / 1e3), **_percentiles(periods_ms)},
        "updates": _rates(outs, t0, t1),
        "server_rss_growth_mib": _rss_mib() - rss0,
        "load_average_1min": os.getloadavg()[0],  # the machine's other work (tests, other runs) shows here
    }


def measure_clients(args: argparse.Namespace) -> dict:
    console = _Console(args)
    settings = []
    try:
        console.start_run()
        for n in args.clients:
            print(f"{n} dashboard + {n} 3D view clients, {args.seconds:g} s ...", flush=True)
            settings.append(_measure_setting(console, n, False, args.seconds))
        if args.slow_client:
            n = max(args.clients)
            print(f"{n} + {n} clients and one slow reader, {args.seconds:g} s ...", flush=True)
            settings.append(_measure_setting(console, n, True, args.seconds))
    finally:
        console.close()
    from console.bench.success import machine_summary

    return {
        "prior_note": console.prior_note,
        "machine": machine_summary(),
        "task": args.task,
        "method": args.method,
        "settings": settings,
    }


def _mean(rate: dict | None) -> str:
    return "-" if rate is None else f"{rate['mean_per_s']:.2f}"


def run_clients(args: argparse.Namespace) -> int:
    figures = measure_clients(args)
    print(
        f"graft bench console --clients: {figures['task']}, {figures['method']}, {figures['prior_note']}, "
        f"the learner running; each client is a dashboard tab and a 3D view"
    )
    header = (
        f"{'clients':>8} {'slow':>5} {'loop Hz':>8} {'p50 ms':>7} {'p99 ms':>7} {'max ms':>7} "
        f"{'3D msg/s':>9} {'cam fr/s':>9} {'status/s':>9} {'slow 3D/s':>10} {'RSS +MiB':>9} {'load':>5}"
    )
    print(header)
    print("-" * len(header))
    for row in figures["settings"]:
        c, u = row["control"], row["updates"]
        slow = u.get("slow_client", {}).get("viewer")
        print(
            f"{row['clients']:>8} {'yes' if row['slow_client'] else 'no':>5} {c['rate_hz']:>8.2f} {c['p50_ms']:>7.1f} "
            f"{c['p99_ms']:>7.1f} {c['max_ms']:>7.1f} {_mean(u['viewer']):>9} "
            f"{_mean(u['cameras']):>9} {_mean(u['status']):>9} "
            f"{'' if slow is None else f'{slow:.2f}':>10} {row['server_rss_growth_mib']:>9.1f} "
            f"{row['load_average_1min']:>5.2f}"
        )
    at = [r for r in figures["settings"] if r["clients"] == CLIENTS_TARGET_AT and not r["slow_client"]]
    if at:
        c = at[0]["control"]
        met = c["rate_hz"] >= TARGET_HZ * 0.98 and c["p99_ms"] < CLIENTS_TARGET_P99_MS
        verdict = "met" if met else "MISSED"
        print(
            f"target with {CLIENTS_TARGET_AT} + {CLIENTS_TARGET_AT} clients: {TARGET_HZ:g} Hz and p99 < "
            f"{CLIENTS_TARGET_P99_MS:g} ms: {verdict} ({c['rate_hz']:.2f} Hz, p99 {c['p99_ms']:.1f} ms)"
        )
    if args.out:
        Path(args.out).write_text(json.dumps(figures, indent=2))
        print(f"wrote {args.out}")
    return 0
