"""Replay for online adaptation: episode windows, frame storage, buffers and balanced sampling."""

from graft_core.replay.buffer import ReplayBuffers, WindowBuffer
from graft_core.replay.frames import FrameStore
from graft_core.replay.sampler import make_batch, sample_balanced, sample_proposal_demo
from graft_core.replay.windows import episode_windows, frame_key

__all__ = [
    "FrameStore",
    "ReplayBuffers",
    "WindowBuffer",
    "episode_windows",
    "frame_key",
    "make_batch",
    "sample_balanced",
    "sample_proposal_demo",
]
