"""Wall time and the hypervisor's CPU steal over one sitting of work (a bench cell from start or resume).

On a shared virtual machine the host can take a large share of the cores away ("steal", the eighth field
of /proc/stat's cpu line); a cell's wall time means little without it. Off Linux the share is None.
"""

from __future__ import annotations

import time
from pathlib import Path

PROC_STAT = Path("/proc/stat")


def read_cpu_counters(path: Path = PROC_STAT) -> tuple[int, int] | None:
    """(all jiffies, steal jiffies) summed over the machine's cores, or None where there is no such file."""
    try:
        first = path.read_text().splitlines()[0].split()
    except (OSError, IndexError):
        return None
    if not first or first[0] != "cpu" or len(first) < 9:
        return None
    fields = [int(v) for v in first[1:9]]  # user nice system idle iowait irq softirq steal (guest is in user)
    return sum(fields), fields[7]


class SittingClock:
    """Started when a sitting begins; `summary()` gives its wall seconds and the share of CPU time stolen."""

    def __init__(self, stat_path: Path = PROC_STAT) -> None:
        self._stat_path = stat_path
        self._start = time.monotonic()
        self._counters = read_cpu_counters(stat_path)

    def summary(self) -> dict:
        now = read_cpu_counters(self._stat_path)
        steal = None
        if self._counters is not None and now is not None and now[0] > self._counters[0]:
            steal = (now[1] - self._counters[1]) / (now[0] - self._counters[0])
        return {"wall_s": time.monotonic() - self._start, "cpu_steal_share": steal}
