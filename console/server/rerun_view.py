"""Episode logs in the bundled Rerun web viewer: MCAP -> .rrd conversion, and the viewer's assets served by the console.

rerun-sdk's in-process web-viewer server listens on every interface and has no bind option, so the
console does not run it. Instead it takes the viewer's static files (HTML, JS, Wasm) once from the
`rerun` executable that ships in the rerun-sdk wheel, started bound to 127.0.0.1 on a free port and
stopped as soon as the files are copied, and serves them itself under /rerun/. The viewer then
opens `/rerun/index.html?url=<the episode's recording>`: same origin, same token, no network, nothing left
running. This viewer streams a `url=` only when it is an absolute http(s) URL whose path ends in `.rrd`
(a query, such as the token, is kept but does not count), so the link names
`http://<host>/api/runs/.../recording.rrd`.
"""

from __future__ import annotations

import shutil
import socket
import subprocess
import threading
import time
import urllib.request
from pathlib import Path

import numpy as np

from graft_core.episode_log import read_episode

VIEWER_FILES = ("index.html", "re_viewer.js", "re_viewer_bg.wasm", "favicon.ico")
_lock = threading.Lock()
RRD_LAYOUT = 2  # what episode_to_rrd logs; a change here converts cached episodes again


def episode_to_rrd(mcap_path: Path, rrd_path: Path) -> Path:
    """One episode as a Rerun recording: both cameras, TCP pose and path, actions, h_t, reward on a `step` timeline."""
    import rerun as rr

    ep = read_episode(mcap_path)
    record = ep.record
    rec = rr.RecordingStream("graft_episode", recording_id=record.episode_id)
    tmp = rrd_path.with_name(rrd_path.name + ".tmp")
    rec.save(tmp, default_blueprint=_layout(list(record.observations[0]["images"])))
    rec.log("episode", rr.TextDocument(_describe(ep.meta)), static=True)
    tcp = np.asarray([np.asarray(obs["state"], dtype=np.float32)[:3] for obs in record.observations])
    rec.log("world/tcp_path", rr.LineStrips3D([tcp]), static=True)  # where the end effector went
    for t, obs in enumerate(record.observations):
        rec.set_time("step", sequence=t)
        for view, image in obs["images"].items():
            rec.log(f"camera/{view}", rr.Image(image))
        state = np.asarray(obs["state"], dtype=np.float32)
        w, x, y, z = (float(v) for v in state[3:7])
        pose = rr.Transform3D(translation=state[:3], quaternion=rr.Quaternion(xyzw=[x, y, z, w]))
        rec.log("world/ee", pose, rr.TransformAxes3D(0.05))  # the end-effector frame, drawn as axes
        rec.log("state/tool_reading", rr.Scalars(float(state[7])))  # jaw opening (m) or pipette volume (mL)
        if t < len(record.actions):
            for i, name in enumerate(("dx", "dy", "dz", "rx", "ry", "rz", "gripper")):
                rec.log(f"action/{name}", rr.Scalars(float(record.actions[t, i])))
            rec.log("intervention", rr.Scalars(float(record.interventions[t])))
            rec.log("reward", rr.Scalars(float(record.rewards[t])))
    rec.flush()
    rec.disconnect()
    tmp.replace(rrd_path)
    return rrd_path


def _layout(views: list[str]):
    """The viewer's opening layout: the cameras and the end effector above, the step scalars below."""
    import rerun.blueprint as rrb

    cameras = [rrb.Spatial2DView(origin=f"camera/{view}", name=view) for view in views]
    return rrb.Blueprint(
        rrb.Vertical(
            rrb.Horizontal(*cameras, rrb.Spatial3DView(origin="world", name="end effector")),
            rrb.Horizontal(
                rrb.TimeSeriesView(origin="action", name="action"),
                rrb.TimeSeriesView(contents=["intervention", "reward", "state/**"], name="h_t, reward, gripper"),
                rrb.TextDocumentView(origin="episode", name="episode"),
                column_shares=[2, 2, 1],
            ),
        ),
        collapse_panels=False,
    )


def _describe(meta: dict) -> str:
    keys = ("episode_id", "task", "method", "length", "success", "failure_mode", "interventions", "instruction")
    return "\n".join(f"{k}: {meta.get(k)}" for k in keys)


def cached_rrd(mcap_path: Path, cache_dir: Path) -> Path:
    """The episode's .rrd, converted once per version of its log."""
    cache_dir.mkdir(parents=True, exist_ok=True)
    version = f"v{RRD_LAYOUT}_{mcap_path.stat().st_mtime_ns}"
    rrd = cache_dir / f"{mcap_path.parent.name}_{mcap_path.stem}_{version}.rrd"
    with _lock:
        if not rrd.exists():
            episode_to_rrd(mcap_path, rrd)
    return rrd


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def rerun_executable() -> Path:
    import rerun_cli

    return Path(rerun_cli.__file__).parent / "rerun"


def viewer_assets(cache_dir: Path, timeout_s: float = 30.0) -> Path:
    """Folder holding the web viewer's files, copied once from the bundled viewer bound to 127.0.0.1."""
    import rerun

    folder = cache_dir / f"rerun-web-{rerun.__version__}"
    with _lock:
        if all((folder / f).is_file() for f in VIEWER_FILES):
            return folder
        tmp = folder.with_name(folder.name + ".tmp")
        shutil.rmtree(tmp, ignore_errors=True)
        tmp.mkdir(parents=True)
        web, grpc = _free_port(), _free_port()
        cmd = [
            str(rerun_executable()),
            "--serve-web",
            "--bind",
            "127.0.0.1",
            "--web-viewer-port",
            str(web),
            "--port",
            str(grpc),
            "--hide-welcome-screen",
        ]
        proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        try:
            deadline = time.monotonic() + timeout_s
            for name in VIEWER_FILES:
                while True:
                    try:
                        with urllib.request.urlopen(f"http://127.0.0.1:{web}/{name}", timeout=10) as r:
                            (tmp / name).write_bytes(r.read())
                        break
                    except OSError:
                        if time.monotonic() > deadline or proc.poll() is not None:
                            raise RuntimeError("the bundled Rerun viewer did not start") from None
                        time.sleep(0.2)
        finally:
            proc.terminate()
            proc.wait(10)
        shutil.rmtree(folder, ignore_errors=True)
        tmp.replace(folder)
    return folder
