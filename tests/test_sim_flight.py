"""Simulated flights with fault drills, and a second flight on a locked drone (firmware_bridge.sim.flight).

The real flight stack against the mock firmware (cflib over loopback UDP) and the fake QTM
(qtm-rt over TCP); the mock's own record of when and how the motors stopped is the judge. Two
good flights in one power cycle: ``test_flight.py`` (``fly_hardware`` on the mocks).
"""

from __future__ import annotations

import csv
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from firmware_bridge.flight import FlightConfig, FlightError
from firmware_bridge.flightlog import read_flight_log
from firmware_bridge.sim import SimulatedRig, fly_in_simulation, parse_fault
from firmware_bridge.sim.mock_crazyflie import MockSettings
from firmware_bridge.wire import FirmwareThrust
from flatmpc.config import Config
from flatmpc.controller import TubeController
from flatmpc.reference import circle
from flatmpc.synthesis import synthesize

from .quick_mock import QUICK_MOCK

pytestmark = pytest.mark.slow

FAST = FlightConfig(takeoff_s=1.5, settle_s=0.3)
TOUCHDOWN_Z_M, TOUCHDOWN_VZ_MPS = 0.08, 0.5
"""The issue's bound on the mock's true state when the motors stop after a landing."""


@pytest.fixture(scope="module")
def controller_factory(config: Config) -> Any:
    reference = circle(config, laps=0.25, ramp=2.0)
    design = synthesize(config, V_ref=reference.vref_box())

    def make() -> TubeController:
        return TubeController(design, reference, backend="clarabel")

    return make


def test_fault_drill_on_a_moving_reference_lands_softly(controller_factory: Any, tmp_path: Path) -> None:
    """The drill of ``flatmpc fly --fault`` while the drone flies the circle (every LAND cause from
    a hover: ``test_flight.py``; each drill through the CLI: ``test_cli_fly.py``)."""
    event = "mocap_lost"
    faults = [parse_fault("mocap-loss@4")]
    result = fly_in_simulation(controller_factory(), tmp_path, FAST, faults=faults, settings=QUICK_MOCK)
    assert result.motor_stop is not None
    assert result.motor_stop["z_m"] < TOUCHDOWN_Z_M  # type: ignore[operator]
    assert abs(result.motor_stop["vz_mps"]) < TOUCHDOWN_VZ_MPS  # type: ignore[arg-type]
    assert result.motor_stop["cause"] == "stop_setpoint"
    landed = [e for e in result.safety_events if e["event"] == event]
    assert landed and landed[0]["action"] == "LAND"
    assert landed[0]["t_s"] >= 4.0  # fault times count from the take-off start
    assert result.motor_stop["t_s"] > landed[0]["t_s"]  # type: ignore[operator]
    with open(result.log_path, newline="") as f:
        assert event in {row["safety_event"] for row in csv.DictReader(f)}


def test_radio_loss_ends_in_the_firmware_watchdog(controller_factory: Any, tmp_path: Path) -> None:
    """Out of range the bridge can do nothing: the firmware levels out, then cuts the motors 2 s
    after the last setpoint (supervisor.c:57-58) and locks."""
    result = fly_in_simulation(controller_factory(), tmp_path, FAST, faults=[parse_fault("radio-loss@4")])
    assert result.motor_stop is not None and result.motor_stop["cause"] == "watchdog"
    assert 4.0 + 2.0 <= result.motor_stop["t_s"] < 4.0 + 2.0 + 0.1  # type: ignore[operator]
    assert result.motor_stop["z_m"] > 0.3  # type: ignore[operator]  # from the air


def test_second_flight_is_refused_when_the_first_left_the_drone_locked(
    controller_factory: Any, tmp_path: Path
) -> None:
    ctl = controller_factory()
    with SimulatedRig.below_start(ctl, MockSettings()) as rig:
        first = fly_in_simulation(ctl, tmp_path / "1", FAST, rig=rig, faults=[parse_fault("radio-loss@3:3")])
        assert first.motor_stop is not None and first.motor_stop["cause"] == "watchdog"
        second_from = rig.mock.now()
        with pytest.raises(FlightError, match="locked"):
            fly_in_simulation(controller_factory(), tmp_path / "2", FAST, rig=rig)
        # the refused flight sent no thrust (the first flight's own last packets may carry some)
        assert not any(s.thrust_applied > 0 for s in rig.mock.received()[0] if s.t >= second_from)
        assert not rig.mock.state().motors_on


def test_a_wrong_thrust_generation_shows_up_as_a_height_offset(
    controller_factory: Any, tmp_path: Path
) -> None:
    """The mock flies firmware 2025.09 (0.1125 N per motor, platform_defaults_cf2.h:64), the bridge
    assumes 2025.12.1 (0.12 N): 1 - 0.1125 / 0.12 = 6.25 % less thrust than commanded, about
    0.6 m/s^2 at hover, which the MPC (no integral action) leaves as a steady height offset."""
    settings = replace(QUICK_MOCK, firmware=FirmwareThrust.V2025_09)
    result = fly_in_simulation(controller_factory(), tmp_path, FAST, settings=settings)
    log = read_flight_log(result.log_path)
    track = log["phase"] == "track"
    error = log["pose_z"][track] - log["ref_z"][track]
    assert np.nanmean(error) < -0.15  # measured: -0.38 m (matched generations: -0.01 m)


def test_vertex_disturbance_reaches_the_plant_and_the_flight_still_tracks(
    controller_factory: Any, tmp_path: Path
) -> None:
    """w at the corners of W (eq. 29, w_max = 0.02) every ts: the RMS grows from the undisturbed
    0.03 m (measured) but the flight completes."""
    result = fly_in_simulation(
        controller_factory(), tmp_path, FAST, disturbance="vertex", seed=1, settings=QUICK_MOCK
    )
    assert result.outcome == "done"
    assert 0.045 < result.rms_norm_m < 0.2  # measured: 0.071 m (0.15 on a machine loaded 3x)
