"""Intervention panel (one per browser): take over, drive the tool with a gizmo and the gripper buttons, hand back,
mark the episode a success or a failure, reset it, pause the run.

Each browser tab is its own owner (`viser-<client id>`), so the OverrideChannel's one-driver rule
keeps two people from driving at once; the gizmo is per tab and only shown to the driver. The gizmo
sits on the tool at take-over and again at every new episode (`follow`): the server drops the goal
at a reset, and a gizmo left at the previous episode's pose would make the next drag drive there.
"""

from __future__ import annotations

import traceback

import numpy as np
import viser

from console.live.run_manager import RunError, RunManager

GRIPPER_OPEN, GRIPPER_CLOSED = 1.0, -1.0


class InterventionPanel:
    def __init__(self, client: viser.ClientHandle, manager: RunManager) -> None:
        self.client, self.manager = client, manager
        self.owner = f"viser-{client.client_id}"
        gui = client.gui
        with gui.add_folder("Intervention", order=0):
            self.driver = gui.add_markdown("Driver: **policy**")
            self.message = gui.add_markdown("")
            self.take = gui.add_button("Take over", color="red", hint="the policy stops; drag the gizmo at the tool")
            self.back = gui.add_button("Hand back", color="green", disabled=True)
            with gui.add_folder("Gripper"):
                self.open = gui.add_button("Open gripper", disabled=True)
                self.close = gui.add_button("Close gripper", disabled=True)
            with gui.add_folder("Episode"):
                self.success = gui.add_button("Mark success", color="teal")
                self.failure = gui.add_button("Mark failure", color="orange")
                self.reset = gui.add_button("Reset episode")
                self.pause = gui.add_button("Pause run")
        self.gizmo = client.scene.add_transform_controls(
            "/drive_gizmo", scale=0.12, line_width=3.0, depth_test=False, visible=False
        )
        self._episode: int | None = None  # the episode whose start the gizmo was last seated at
        self._wire()

    def seat(self, frame) -> None:
        """Put the gizmo on the tool of `frame`."""
        self.gizmo.position = frame.tcp_pos
        self.gizmo.wxyz = frame.tcp_quat_wxyz

    def follow(self, frame) -> None:
        """Called with each new control-step frame: re-seat the gizmo on the tool when an episode begins."""
        if frame.episode != self._episode:
            self._episode = frame.episode
            self.seat(frame)

    def _act(self, fn, *args) -> None:
        try:
            fn(*args)
            self.message.content = ""
        except RunError as err:
            self.message.content = f"*{err}*"
        except Exception as err:  # shown to the person; the viewer keeps running
            traceback.print_exc()
            self.message.content = f"*{type(err).__name__}: {err}*"
        self.refresh()

    def _wire(self) -> None:
        m, owner = self.manager, self.owner

        @self.take.on_click
        def _(_: viser.GuiEvent) -> None:
            frame = m.frame
            if frame is not None:
                self.seat(frame)
            self._act(m.take_over, owner)

        self.back.on_click(lambda _: self._act(m.hand_back, owner))
        self.open.on_click(lambda _: self._act(m.set_gripper, owner, GRIPPER_OPEN))
        self.close.on_click(lambda _: self._act(m.set_gripper, owner, GRIPPER_CLOSED))
        self.success.on_click(lambda _: self._act(m.mark, owner, True))
        self.failure.on_click(lambda _: self._act(m.mark, owner, False))
        self.reset.on_click(lambda _: self._act(m.reset_episode, owner))

        @self.pause.on_click
        def _(_: viser.GuiEvent) -> None:
            self._act(m.resume if m.state == "paused" else m.pause)

        @self.gizmo.on_update
        def _(_: viser.TransformControlsEvent) -> None:
            if m.driver()["owner"] == owner:
                self._act(m.set_goal, owner, np.asarray(self.gizmo.position), np.asarray(self.gizmo.wxyz))

    def refresh(self) -> None:
        driver = self.manager.driver()["owner"]
        mine = driver == self.owner
        text = "Driver: **you**" if mine else ("Driver: **policy**" if driver is None else f"Driver: **{driver}**")
        # Only changed properties are sent: every assignment re-renders the control in each browser.
        _set(self.driver, "content", text)
        _set(self.take, "disabled", driver is not None)
        _set(self.back, "disabled", not mine)
        _set(self.open, "disabled", not mine)
        _set(self.close, "disabled", not mine)
        _set(self.gizmo, "visible", mine)
        _set(self.pause, "label", "Resume run" if self.manager.state == "paused" else "Pause run")


def _set(handle, name: str, value) -> None:
    if getattr(handle, name) != value:
        setattr(handle, name, value)


def populate_intervention_panel(client: viser.ClientHandle, manager: RunManager) -> InterventionPanel:
    return InterventionPanel(client, manager)
