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
            + (f"\n\n*{status['error']}*" if status.get("error") else "")
        )
        if self.text.content != text:
            self.text.content = text


def populate_status_panel(server: viser.ViserServer, dashboard_url: str) -> StatusPanel:
    return StatusPanel(server, dashboard_url)
