"""Test session set-up: offscreen rendering for the simulation tests, one torch thread, the browser tier's skip notice.

One intra-op thread keeps the tiny test models fast and avoids oversubscribing a two-core machine
when the learner, actor and simulator threads of a test run at the same time.

The browser tier drives Debian's Chromium at /usr/bin/chromium (never a downloaded browser). Where it
is missing, its tests are skipped, and the session says so before the tests run, naming each skipped
test and the one command that enables them, and again in the closing summary.
"""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")

import pytest  # noqa: E402
import torch  # noqa: E402

torch.set_num_threads(1)

CHROMIUM = "/usr/bin/chromium"
CHROMIUM_INSTALL = "apt-get update && apt-get install -y chromium"
BROWSER_SKIP_REASON = f"Debian's chromium is not installed at {CHROMIUM}; enable this test with: {CHROMIUM_INSTALL}"


def chromium_missing() -> bool:
    return not os.access(CHROMIUM, os.X_OK)


def _browser_items(items) -> list:
    return [item for item in items if item.get_closest_marker("browser") is not None]


def pytest_collection_modifyitems(config, items) -> None:
    if chromium_missing():
        for item in _browser_items(items):
            item.add_marker(pytest.mark.skip(reason=BROWSER_SKIP_REASON))


def _notice(items) -> list[str]:
    skipped = _browser_items(items)
    if not skipped or not chromium_missing():
        return []
    lines = [f"chromium not found at {CHROMIUM}: skipping {len(skipped)} browser test(s):"]
    lines += [f"  {item.nodeid}" for item in skipped]
    lines.append(f"to run them, install Debian's chromium (as root): {CHROMIUM_INSTALL}")
    return lines


def pytest_collection_finish(session) -> None:
    """Before the first test runs: which tests the missing browser skips, and how to enable them."""
    reporter = session.config.pluginmanager.get_plugin("terminalreporter")
    lines = _notice(session.items)
    session.config.stash[_NOTICE] = lines
    if reporter is not None and lines:
        reporter.ensure_newline()
        for line in lines:
            reporter.write_line(line, yellow=True)


def pytest_terminal_summary(terminalreporter, exitstatus, config) -> None:
    lines = config.stash.get(_NOTICE, [])
    if lines:
        terminalreporter.section("browser tier skipped", sep="-", yellow=True)
        for line in lines:
            terminalreporter.write_line(line)


_NOTICE = pytest.StashKey[list]()
