"""Status panel: which run is live, its state and the links to the web pages."""

from __future__ import annotations

import viser


class StatusPanel:
    def __init__(self, server: viser.ViserServer, dashboard_url: str) -> None:
        with server.gui.add_folder("Run", order=-10):
            self.text = server.gui.add_markdown("No run yet.")
            server.gui.add_markdown(
                f"[Dashboard]({dashboard_url}) · [Masks]({dashboard_url}annotate.html) · "
                f"[Episodes]({dashboard_url}episodes.html)"
            )

    def update(self, status: dict) -> None:
        rolling = status.get("rolling") or {}
        text = (
            f"**{status.get('run') or 'no run'}** · {status['state']}"
            + (f" · episode {status.get('episode')} step {status.get('episode_step')}" if "episode" in status else "")
            + (f" · success {rolling.get('rolling_success', 0):.0%}" if rolling else "")
            + learner_line(status.get("learner"))
            + critics_line(status.get("learner"), status.get("chunk_value"), status.get("chunk_candidates", 1))
            + grounding_line(status.get("grounding"))
            + pacing_line(status.get("pacing"))
            + (f"\n\n*{status['error']}*" if status.get("error") else "")
        )
        if self.text.content != text:
            self.text.content = text


def learner_line(learner: dict | None) -> str:
    """The learner's process state for the panel: said only when it is not simply learning (a person should
    see at once that the learner died and is being restarted, or failed)."""
    if not learner:
        return ""
    state, restarts = learner.get("state", "running"), int(learner.get("restarts", 0) or 0)
    if state == "running" and restarts == 0:
        return ""
    line = f"\n\nLearner **{state}**" + (f" · restarted {restarts}x" if restarts else "")
    error = str(learner.get("last_error") or "").strip().splitlines()
    return line + (f" · last: *{error[-1][:160]}*" if error and state != "running" else "")


def critics_line(learner: dict | None, chunk_value: float | None = None, candidates: int = 1) -> str:
    """How far the critics are along: their value of the chunk in use (and, when they chose it, among how many
    samples) and of replay's chunks, how they rank held-out windows, and whether the actor follows them yet
    (the stable recipe's gate)."""
    if not learner or "critic/q_mean" not in learner:
        return ""
    chosen = f" (their best of {candidates})" if candidates > 1 else ""
    line = "\n\nCritics: " + ("" if chunk_value is None else f"this chunk Q {chunk_value:.2f}{chosen} · ")
    line += f"replay Q {learner['critic/q_mean']:.2f}"
    if "critic/rank_corr" in learner:
        line += f" · rank corr {learner['critic/rank_corr']:.2f} · AUC {learner.get('critic/rank_auc', 0.0):.2f}"
    if "actor/q_gate_open" in learner:
        line += " · **Q term on**" if learner["actor/q_gate_open"] else " · Q term held off until they rank"
    return line


def grounding_line(grounding: dict | None) -> str:
    """Where the policy looks: the share of each view's attention on the task's objects (its proposal
    regions) over the last chunks, beside what attention spread evenly would give."""
    views = {k: v for k, v in (grounding or {}).items() if isinstance(v, dict)}
    if not views:
        return ""
    parts = [f"{view} {f['share']:.0%} (even {f['chance']:.0%})" for view, f in views.items()]
    return f"\n\nAttention on the task's objects, last {grounding['chunks']} chunks: " + " · ".join(parts)


def pacing_line(pacing: dict | None) -> str:
    """Why the robot may move slower than real time: the sim waits for the learner to keep its share of
    updates per env step. Said only once the waits are a noticeable share of the time."""
    if not pacing or pacing.get("held_share", 0.0) < 0.05:
        return ""
    return (
        f"\n\nThe sim waits for the learner {pacing['held_share']:.0%} of the time "
        f"(at least {pacing['updates_per_env_step']:g} updates per env step)"
    )


def populate_status_panel(server: viser.ViserServer, dashboard_url: str) -> StatusPanel:
    return StatusPanel(server, dashboard_url)
