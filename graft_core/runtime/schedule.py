"""A control loop's clock: hold a loop to a rate, making up a bounded amount of lost time.

The actor's steps are uneven: a step that replans samples a whole chunk and takes several periods,
the steps that execute the rest of the chunk take a fraction of one. Waiting a full period after
every step (and restarting the schedule from a late step) loses each replan's overrun for good, so
the loop runs well below its rate. With `catch_up_s` the steps after a late one run back to back
until the loop is on schedule again, but only up to that much lost time: of a longer stall (a pause,
a stop-the-world moment) the loop makes up `catch_up_s` and forgets the rest, instead of racing through it.
A real robot cannot make up time, so the console keeps 0 (every step at least a period after the last).
"""

from __future__ import annotations

import time
from collections.abc import Callable


class RateSchedule:
    def __init__(
        self,
        hz: float,
        catch_up_s: float = 0.0,
        clock: Callable[[], float] = time.monotonic,
        sleep: Callable[[float], None] = time.sleep,
    ) -> None:
        if hz <= 0:
            raise ValueError(f"a loop rate must be above 0 Hz, got {hz}")
        if catch_up_s < 0:
            raise ValueError(f"catch_up_s must be 0 or more, got {catch_up_s}")
        self.period, self.catch_up_s = 1.0 / hz, float(catch_up_s)
        self._clock, self._sleep = clock, sleep
        self._next = clock()  # the schedule starts now: the runtime makes one per episode

    def wait(self) -> None:
        """Call after each step: sleeps until the next step is due (not at all when the loop is behind)."""
        now = self._clock()
        # Lost time beyond the allowance is forgotten, so the loop never owes more than catch_up_s.
        self._next = max(self._next + self.period, now - self.catch_up_s)
        delay = self._next - now
        if delay > 0:
            self._sleep(delay)
