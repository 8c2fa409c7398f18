"""RateSchedule on a simulated clock: uneven steps, stalls, and what making up lost time changes (fast tier)."""

from __future__ import annotations

import pytest

from graft_core.runtime.schedule import RateSchedule

HZ = 80.0
PERIOD = 1.0 / HZ


class FakeClock:
    def __init__(self) -> None:
        self.now = 0.0
        self.slept = 0.0

    def __call__(self) -> float:
        return self.now

    def sleep(self, seconds: float) -> None:
        assert seconds > 0
        self.now += seconds
        self.slept += seconds


def run_loop(catch_up_s: float, costs: list[float], steps: int) -> FakeClock:
    """`steps` steps whose compute costs cycle through `costs` (seconds), each followed by the schedule's wait."""
    clock = FakeClock()
    schedule = RateSchedule(HZ, catch_up_s, clock=clock, sleep=clock.sleep)
    for i in range(steps):
        clock.now += costs[i % len(costs)]
        schedule.wait()
    return clock


# A replan samples a chunk for two periods; the next two steps execute it in a tenth of one each.
REPLAN_COSTS = [2 * PERIOD, 0.1 * PERIOD, 0.1 * PERIOD]


def test_without_catch_up_every_replan_loses_its_overrun():
    clock = run_loop(0.0, REPLAN_COSTS, 300)
    # Per cycle of three steps: the replan's 2 periods, then a full period after each short step.
    assert clock.now == pytest.approx(100 * 4 * PERIOD)


def test_with_catch_up_the_loop_keeps_its_rate_when_the_mean_step_fits_the_period():
    clock = run_loop(1.0, REPLAN_COSTS, 300)
    assert clock.now == pytest.approx(300 * PERIOD, abs=2 * PERIOD)


def test_steps_cheaper_than_the_period_run_at_the_rate_either_way():
    for catch_up_s in (0.0, 1.0):
        clock = run_loop(catch_up_s, [0.25 * PERIOD], 80)
        assert clock.now == pytest.approx(80 * PERIOD)


def test_a_stall_longer_than_the_allowance_is_not_raced_through():
    clock = FakeClock()
    catch_up_s = 10 * PERIOD
    schedule = RateSchedule(HZ, catch_up_s, clock=clock, sleep=clock.sleep)
    for _ in range(5):
        clock.now += 0.1 * PERIOD
        schedule.wait()
    clock.now += 5.0  # a pause of five seconds, 400 periods
    schedule.wait()
    back_to_back = 0
    while True:
        slept = clock.slept
        clock.now += 0.1 * PERIOD
        schedule.wait()
        if clock.slept > slept:
            break
        back_to_back += 1
    # Only the allowance's ten periods are made up (each short step also eats a tenth of one).
    assert 9 <= back_to_back <= 12


@pytest.mark.parametrize(("hz", "catch_up_s"), [(0.0, 0.0), (-5.0, 0.0), (10.0, -1.0)])
def test_bad_rates_and_allowances_are_refused(hz, catch_up_s):
    with pytest.raises(ValueError):
        RateSchedule(hz, catch_up_s)
