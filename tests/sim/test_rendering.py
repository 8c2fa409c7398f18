"""Offscreen rendering across threads: every GL call holds one process-wide lock (fast tier)."""

from __future__ import annotations

import gc
import threading

import numpy as np
import pytest

import sim
from sim import rendering


def test_rendering_waits_while_another_thread_holds_the_gl_lock() -> None:
    env = sim.make("petri_dish_delid")
    env.reset(seed=0)
    rendered = threading.Event()

    def render() -> None:
        env.cameras.rgb(env.data)
        rendered.set()

    with rendering.GL_LOCK:
        worker = threading.Thread(target=render)
        worker.start()
        assert not rendered.wait(0.5), "a render ran while another thread held the GL lock"
    worker.join(30)
    assert rendered.is_set()
    env.close()


def test_two_threads_rendering_at_once_see_what_each_alone_sees() -> None:
    envs = [sim.make(name) for name in ("petri_dish_delid", "centrifuge_tube_load")]
    alone = []
    for env in envs:
        env.reset(seed=1)
        alone.append(env.cameras.rgb(env.data))
    together: list[list[dict]] = [[], []]

    def render(i: int) -> None:
        for _ in range(20):
            together[i].append(envs[i].cameras.rgb(envs[i].data))

    workers = [threading.Thread(target=render, args=(i,)) for i in range(2)]
    for worker in workers:
        worker.start()
    for worker in workers:
        worker.join(60)
    for i, env in enumerate(envs):
        assert len(together[i]) == 20
        for images in together[i]:
            for view in rendering.VIEWS:
                np.testing.assert_array_equal(images[view], alone[i][view])
        env.close()


def test_a_closed_rig_refuses_to_render_and_its_environment_makes_a_new_one() -> None:
    env = sim.make("petri_dish_delid")
    env.reset(seed=0)
    rig = env.cameras
    env.close()
    rig.close()  # idempotent
    with pytest.raises(RuntimeError, match="closed"):
        rig.rgb(env.data)
    assert env.cameras is not rig
    assert env.render().shape == (env.config.image_size, 2 * env.config.image_size, 3)
    env.close()


def test_a_rig_dropped_without_close_frees_its_renderers() -> None:
    env = sim.make("petri_dish_delid")
    env.reset(seed=0)
    env.cameras.geom_ids(env.data)
    renderers = [env.cameras._rgb, env.cameras._segmentation]
    env._cameras = None  # the rig's last reference
    gc.collect()
    assert all(renderer._mjr_context is None for renderer in renderers)
