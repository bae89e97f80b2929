"""Shared fixtures: the paper's configuration and its tube design (synthesized once)."""

from __future__ import annotations

import matplotlib
import pytest

from flatmpc.config import Config, default_config
from flatmpc.synthesis import TubeDesign, synthesize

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
    "test_mock_crazyflie.py",
    "test_radio.py",
    "test_sim_firmware.py",
    "test_sim_flight.py",
}
"""Modules whose tests fly in real time against the mock firmware or the fake QTM (timing-bound)."""


def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    """Mark the real-time tests, so that ``make test`` runs them in a phase of their own."""
    for item in items:
        if item.path.name in REALTIME_MODULES:
            item.add_marker(pytest.mark.realtime)
