"""Shared fixtures: the paper's configuration and its tube design (synthesized once)."""

from __future__ import annotations

from collections.abc import Iterator

import matplotlib
import pytest

from flatmpc.config import Config, default_config
from flatmpc.synthesis import TubeDesign, synthesize

from .hoststall import HOST_STALL_S, HostStallMonitor

matplotlib.use("Agg")


@pytest.fixture(scope="session")
def config() -> Config:
    return default_config()


@pytest.fixture(scope="session")
def design(config: Config) -> TubeDesign:
    return synthesize(config)


REALTIME_MODULES = {
    "test_cli_fly.py",
    "test_faults.py",
    "test_flight.py",
    "test_latency.py",
    "test_mocap.py",
    "test_mock_camera.py",
    "test_mock_crazyflie.py",
    "test_radio.py",
    "test_sim_firmware.py",
    "test_sim_flight.py",
}
"""Modules whose tests fly in real time against the mock firmware or the fake QTM (timing-bound)."""


HOST_STALL_RERUNS = 2
"""How often a real-time test that failed while the host stalled is run again."""

_host = HostStallMonitor()


def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    """Mark the real-time tests, so that ``make test`` runs them in a phase of their own.

    A real-time test that fails during an attempt in which the process itself stalled for
    :data:`HOST_STALL_S` or more is run again, up to :data:`HOST_STALL_RERUNS` times
    (pytest-rerunfailures, with the stall as its condition); every other failure fails at once.
    """
    for item in items:
        if item.path.name in REALTIME_MODULES:
            item.add_marker(pytest.mark.realtime)
            item.add_marker(pytest.mark.flaky(reruns=HOST_STALL_RERUNS, condition=_host.stalled))


@pytest.hookimpl(tryfirst=True)
def pytest_runtest_setup(item: pytest.Item) -> None:
    """Each attempt of a real-time test starts with a fresh stall record."""
    if item.get_closest_marker("realtime") is not None:
        _host.start()
        _host.reset()


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_makereport(item: pytest.Item) -> Iterator[None]:
    """Say in a failed real-time test's report how long the host stalled during it."""
    outcome = yield
    report = outcome.get_result()
    if report.failed and item.get_closest_marker("realtime") is not None:
        worst = _host.worst_s
        verdict = "rerun" if worst >= HOST_STALL_S else "not a host stall"
        report.sections.append(("host stall", f"longest stall {worst * 1000:.0f} ms ({verdict})"))
