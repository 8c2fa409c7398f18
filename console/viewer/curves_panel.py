"""Curves panel: rolling success, intervention rate and episode length against wall-clock; learner figures."""

from __future__ import annotations

import numpy as np
import viser
from viser import uplot

HISTORY = 2000  # points kept per curve


def _series(label: str, colour: str, scale: str = "y") -> uplot.Series:
    return uplot.Series(label=label, stroke=colour, width=2, scale=scale)


class CurvesPanel:
    def __init__(self, server: viser.ViserServer) -> None:
        empty = (np.zeros(1), np.zeros(1))
        with server.gui.add_folder("Curves", order=20):
            self.figures = server.gui.add_markdown("Learner: *not started*")
            self.outcomes = server.gui.add_uplot(
                (np.zeros(1), np.zeros(1), np.zeros(1), np.zeros(1)),
                (
                    uplot.Series(label="wall s"),
                    _series("autonomous success", "#2a9d8f"),
                    _series("intervention rate", "#e76f51"),
                    uplot.Series(label="prior (frozen)", stroke="#8d99ae", width=1, dash=(6, 4)),
                ),
                title="Success without intervention / intervention rate (last 10 episodes); the prior's frozen rate",
                scales={"x": uplot.Scale(time=False), "y": uplot.Scale(range=(0, 1))},
                aspect=1.6,
            )
            self.lengths = server.gui.add_uplot(
                empty,
                (uplot.Series(label="wall s"), _series("episode length", "#264653")),
                title="Episode length (steps)",
                scales={"x": uplot.Scale(time=False)},
                aspect=2.0,
            )
            self.learner = server.gui.add_uplot(
                (np.zeros(1), np.zeros(1), np.zeros(1)),
                (
                    uplot.Series(label="wall s"),
                    _series("learner steps/s", "#6a4c93"),
                    _series("cache hit rate", "#f4a261", "rate"),
                ),
                title="Learner throughput",
                scales={"x": uplot.Scale(time=False), "rate": uplot.Scale(range=(0, 1))},
                aspect=2.0,
            )
            self.losses = server.gui.add_uplot(
                (np.zeros(1), np.zeros(1), np.zeros(1)),
                (uplot.Series(label="wall s"), _series("critic loss", "#d62828"), _series("actor loss", "#003049")),
                title="Losses",
                scales={"x": uplot.Scale(time=False)},
                aspect=2.0,
            )
        self._learner_rows: list[tuple[float, float, float, float, float]] = []

    def update(self, status: dict, history: list[dict]) -> None:
        rows = history[-HISTORY:]
        if rows:
            t = np.array([r["wall_s"] for r in rows], np.float64)
            prior = status.get("prior_success")
            self.outcomes.data = (
                t,
                np.array([r["rolling_success"] for r in rows]),  # autonomous successes: no intervention
                np.array([r["intervention_rate"] for r in rows]),
                np.full(t.shape, np.nan if prior is None else float(prior)),
            )
            self.lengths.data = (t, np.array([r["length"] for r in rows], np.float64))
        learner = status.get("learner") or {}
        if "wall_s" in status and learner.get("iteration", 0) > 0:
            critic = _pick(learner, "critic", "loss")
            actor = _pick(learner, "actor", "loss")
            hit = _pick(learner, "hit_rate")
            self._learner_rows = (
                self._learner_rows + [(status["wall_s"], learner.get("steps_per_s", 0.0), hit, critic, actor)]
            )[-HISTORY:]
            arr = np.array(self._learner_rows, np.float64).T
            self.learner.data = (arr[0], arr[1], arr[2])
            self.losses.data = (arr[0], arr[3], arr[4])
        control = status.get("control") or {}
        self.figures.content = (
            f"Policy version **{status.get('policy_version', 0)}** · learner iteration "
            f"**{int(learner.get('iteration', 0))}** · {learner.get('steps_per_s', 0.0):.2f} steps/s · "
            f"control {control.get('rate_hz', 0.0):.1f} Hz (p99 {control.get('p99_ms', 0.0):.0f} ms)"
        )


def _pick(metrics: dict, *words: str) -> float:
    """The first metric whose name contains every word (learner metric names vary by method)."""
    for key, value in metrics.items():
        if all(w in key for w in words) and isinstance(value, (int, float)):
            return float(value)
    return 0.0


def populate_curves_panel(server: viser.ViserServer) -> CurvesPanel:
    return CurvesPanel(server)
