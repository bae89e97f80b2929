"""The stall watchdog behind the reruns of real-time tests: it must see a stall, not a merely failing test."""

from __future__ import annotations

import sys
import time

import pytest

from .hoststall import HOST_STALL_S, HostStallMonitor


def test_monitor_sees_a_process_that_cannot_run() -> None:
    monitor = HostStallMonitor()
    monitor.start()
    time.sleep(0.05)
    monitor.reset()
    old = sys.getswitchinterval()
    sys.setswitchinterval(1.0)  # the busy loop below keeps the GIL: the watchdog cannot run
    try:
        t0 = time.monotonic()
        while time.monotonic() - t0 < 3 * HOST_STALL_S:
            pass
    finally:
        sys.setswitchinterval(old)
    time.sleep(0.05)
    assert monitor.stalled(), monitor.worst_s
    assert monitor.worst_s >= 2 * HOST_STALL_S


def test_only_real_time_tests_are_rerun(request: pytest.FixtureRequest) -> None:
    assert request.node.get_closest_marker("flaky") is None
