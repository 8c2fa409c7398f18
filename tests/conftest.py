"""Test session set-up: offscreen rendering for the simulation tests, one torch thread.

One intra-op thread keeps the tiny test models fast and avoids oversubscribing a two-core machine
when the learner, actor and simulator threads of a test run at the same time.
"""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")

import torch  # noqa: E402

torch.set_num_threads(1)
