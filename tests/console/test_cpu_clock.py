"""A bench cell's sitting clock: wall time, and the host's CPU steal read from /proc/stat's cpu line."""

from __future__ import annotations

import pytest

from console.bench.cpu_clock import SittingClock, read_cpu_counters


def _stat(path, user, idle, steal):
    # user nice system idle iowait irq softirq steal guest guest_nice, then a per-core line
    path.write_text(f"cpu  {user} 0 10 {idle} 0 0 0 {steal} 0 0\ncpu0 1 0 0 1 0 0 0 0 0 0\n")


def test_counters_sum_the_first_eight_fields_and_name_steal(tmp_path):
    stat = tmp_path / "stat"
    _stat(stat, user=100, idle=50, steal=40)
    assert read_cpu_counters(stat) == (200, 40)


def test_no_or_malformed_stat_file_gives_none(tmp_path):
    assert read_cpu_counters(tmp_path / "missing") is None
    bad = tmp_path / "bad"
    bad.write_text("intr 1 2 3\n")
    assert read_cpu_counters(bad) is None


def test_the_clock_reports_the_share_stolen_since_it_started(tmp_path):
    stat = tmp_path / "stat"
    _stat(stat, user=100, idle=50, steal=40)
    clock = SittingClock(stat)
    _stat(stat, user=160, idle=70, steal=100)  # +60 user, +20 idle, +60 steal: 60 of 140 jiffies stolen
    summary = clock.summary()
    assert summary["cpu_steal_share"] == pytest.approx(60 / 140)
    assert summary["wall_s"] >= 0


def test_without_a_stat_file_the_share_is_none(tmp_path):
    summary = SittingClock(tmp_path / "missing").summary()
    assert summary["cpu_steal_share"] is None and summary["wall_s"] >= 0
