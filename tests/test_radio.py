"""CrazyflieLink over real cflib and a real socket to the mock firmware (firmware_bridge.radio)."""

from __future__ import annotations

import math
import socket
import time
from collections.abc import Iterator

import numpy as np
import pytest

from firmware_bridge.radio import CrazyflieLink, DescentPlan, RadioConfig, RadioError
from firmware_bridge.sim.mock_crazyflie import MockCrazyflie, MockSettings, Watchdog
from firmware_bridge.wire import ThrustMap
from flatmpc.command import Command

from .quick_mock import QUICK_MOCK


@pytest.fixture
def mock() -> Iterator[MockCrazyflie]:
    with MockCrazyflie(QUICK_MOCK) as m:
        yield m


@pytest.fixture
def link(mock: MockCrazyflie) -> Iterator[CrazyflieLink]:
    with CrazyflieLink(mock.uri, RadioConfig(connect_timeout_s=5.0)) as lk:
        yield lk


def test_zero_thrust_unlock_comes_first_after_the_params(link: CrazyflieLink, mock: MockCrazyflie) -> None:
    link.set_command(Command(T=9.81, phi=0.0, theta=0.0))
    assert mock.wait_for(lambda m: any(s.wire.thrust > 0 for s in m.received()[0]), 1.0)
    setpoints = mock.received()[0]
    assert setpoints[0] == mock.first_setpoint and setpoints[0].wire.thrust == 0
    first_nonzero = next(i for i, s in enumerate(setpoints) if s.wire.thrust > 0)
    assert all(s.wire.thrust == 0 for s in setpoints[:first_nonzero])
    assert setpoints[first_nonzero].thrust_applied > 0  # the unlock worked
    assert mock.param("stabilizer.estimator") == 2
    assert mock.param("flightmode.stabModeYaw") == 1
    assert not any(name == "kalman.resetEstimation" for name, _ in mock.param_writes)  # the flight's job


def test_estimator_reset_pulses_the_parameter(link: CrazyflieLink, mock: MockCrazyflie) -> None:
    link.reset_estimator(0.3)
    resets = [value for name, value in mock.param_writes if name == "kalman.resetEstimation"]
    assert resets == [1, 0]
    if link.has_param("kalman.initialYaw"):
        assert mock.param("kalman.initialYaw") == pytest.approx(0.3)


def test_the_stream_watchdog_flies_the_descent_plan_without_fresh_commands(
    link: CrazyflieLink, mock: MockCrazyflie
) -> None:
    down = link.encode(Command(T=8.8, phi=0.0, theta=0.0))
    hold = link.encode(Command(T=9.6, phi=0.0, theta=0.0))
    plan = DescentPlan(((0.2, down), (0.5, hold)))
    link.set_watchdog(0.1, lambda: plan)
    link.set_command(Command(T=10.5, phi=0.05, theta=0.0))
    t_fresh = link.last_sent_at
    assert link.plan_done.wait(2.0)
    assert link.plan_reason == "watchdog" and link.plan_started_at is not None
    assert 0.1 <= link.plan_started_at - t_fresh < 0.13  # the stale command held for 0.1 s only
    assert link.motors_stopped_at is not None
    assert 0.5 <= link.motors_stopped_at - link.plan_started_at < 0.55  # the plan's full time
    thrusts = [s.wire.thrust for s in mock.received()[0]]
    assert down.thrust in thrusts and hold.thrust in thrusts
    assert mock.wait_for(lambda m: bool(m.stop_times) and not m.state().motors_on, 1.0)
    # a command after the watchdog took over is not sent (the plan keeps the drone)
    with pytest.raises(RadioError, match="not streaming"):
        link.set_command(Command(T=12.0, phi=0.0, theta=0.0))


def test_no_watchdog_descent_while_fresh_commands_come(link: CrazyflieLink, mock: MockCrazyflie) -> None:
    plan = DescentPlan(((0.2, link.encode(Command(T=8.8, phi=0.0, theta=0.0))),))
    link.set_watchdog(0.1, lambda: plan)
    for _ in range(10):
        link.set_command(Command(T=9.81, phi=0.0, theta=0.0))
        time.sleep(0.05)
    assert not link.descending_open_loop


@pytest.mark.parametrize(("T", "phi", "theta"), [(9.81, 0.1, -0.05), (12.0, -0.08, 0.12), (7.5, 0.0, 0.17)])
def test_wire_decoded_by_the_mock_matches_the_command(
    link: CrazyflieLink, mock: MockCrazyflie, T: float, phi: float, theta: float
) -> None:
    link.set_command(Command(T=T, phi=phi, theta=theta))
    assert mock.wait_for(lambda m: bool(m.received()[1]) and m.received()[1][-1].T > 0, 1.0)
    wire = mock.received()[0][-1].wire
    decoded = mock.received()[1][-1]
    # cflib's convention: degrees, pitch negated on the wire, yaw held at the angle 0
    assert wire.roll_deg == pytest.approx(math.degrees(phi), abs=1e-4)
    assert wire.pitch_deg == pytest.approx(-math.degrees(theta), abs=1e-4)
    assert wire.yaw == 0.0
    tm = ThrustMap()
    assert abs(decoded.T - T) <= tm.newton_per_unit / tm.mass_kg
    assert decoded.phi == pytest.approx(phi, abs=1e-6)
    assert decoded.theta == pytest.approx(theta, abs=1e-6)
    assert decoded.psi == 0.0


def test_the_plant_accelerates_as_eq2_says(link: CrazyflieLink, mock: MockCrazyflie) -> None:
    """theta > 0 pushes toward +x and phi > 0 toward -y (eq. 2 at yaw 0)."""
    link.set_command(Command(T=11.0, phi=0.1, theta=0.1))
    time.sleep(0.8)  # the mock's rotor lag and drag slow the climb
    x = mock.state().x
    assert x[4] > 0.05  # airborne
    assert x[1] > 0.05 and x[3] < -0.05


def test_stream_holds_the_command_at_the_rate(link: CrazyflieLink, mock: MockCrazyflie) -> None:
    link.set_command(Command(T=9.81, phi=0.02, theta=0.0))
    time.sleep(0.05)
    n0 = len(mock.received()[0])
    time.sleep(1.0)
    held = mock.received()[0][n0:]
    assert 80 <= len(held) <= 120
    assert all(s.wire.roll_deg == pytest.approx(math.degrees(0.02), abs=1e-4) for s in held)
    gaps = np.diff([s.t for s in held])
    assert gaps.max() < 0.25  # far inside the 500 ms watchdog even on a loaded machine
    stats = link.stats()
    assert 90.0 <= stats.rate_hz <= 110.0
    assert mock.state().watchdog is Watchdog.ACTIVE


def test_exit_always_sends_the_stop_setpoint(mock: MockCrazyflie) -> None:
    class BoomError(Exception):
        pass

    with pytest.raises(BoomError), CrazyflieLink(mock.uri) as lk:
        lk.set_command(Command(T=10.0, phi=0.0, theta=0.0))
        time.sleep(0.1)
        assert mock.state().motors_on
        raise BoomError
    assert mock.wait_for(lambda m: bool(m.stop_times) and not m.state().motors_on, 1.0)
    with pytest.raises(RadioError, match="not streaming"):
        lk.set_command(Command(T=10.0, phi=0.0, theta=0.0))


def test_pose_is_forwarded_as_extpose(link: CrazyflieLink, mock: MockCrazyflie) -> None:
    link.send_pose([0.1, -0.2, 0.5], [0.0, 0.0, 0.0, 1.0])
    link.send_pose([float("nan")] * 3, None)  # a lost body is not forwarded
    assert mock.wait_for(lambda m: len(m.received()[2]) >= 1, 1.0)
    time.sleep(0.05)
    poses = mock.received()[2]
    assert len(poses) == 1
    assert poses[0].position == pytest.approx((0.1, -0.2, 0.5))
    assert poses[0].quaternion == (0.0, 0.0, 0.0, 1.0)


def test_telemetry_gives_battery_and_paper_attitude(link: CrazyflieLink, mock: MockCrazyflie) -> None:
    mock.vbat = 3.9
    link.set_command(Command(T=9.81, phi=0.05, theta=0.1))
    time.sleep(0.5)
    tel = link.telemetry
    sag = mock.settings.vbat_sag * mock.state().thrust_applied / 60000
    assert tel is not None and tel.vbat == pytest.approx(3.9 - sag, abs=1e-6)
    np.testing.assert_allclose(tel.attitude[:2], mock.state().attitude[:2], atol=0.01)
    assert tel.attitude[1] > 0  # the legacy log pitch was turned back


def test_mute_drone_times_out_with_a_clear_message(mock: MockCrazyflie) -> None:
    mock.mute = True
    t0 = time.monotonic()
    with pytest.raises(RadioError, match=r"no answer from the Crazyflie at udp://127\.0\.0\.1"):
        CrazyflieLink(mock.uri, RadioConfig(connect_timeout_s=1.0)).connect()
    assert time.monotonic() - t0 < 3.0


def test_absent_drone_fails_with_a_clear_message() -> None:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    uri = f"udp://127.0.0.1:{port}"
    t0 = time.monotonic()
    with pytest.raises(RadioError, match=uri.replace(".", r"\.")):
        CrazyflieLink(uri, RadioConfig(connect_timeout_s=2.0)).connect()
    assert time.monotonic() - t0 < 4.0


def test_radio_uri_without_a_drone_is_a_one_line_radio_error() -> None:
    """No Crazyradio here (or, on a desk with one, no drone on that address)."""
    with pytest.raises(RadioError) as info:
        CrazyflieLink("radio://0/80/2M/E7E7E7E7E7", RadioConfig(connect_timeout_s=3.0)).connect()
    message = str(info.value)
    assert "the Crazyflie at radio://0/80/2M/E7E7E7E7E7" in message
    assert "Traceback" not in message and "\n" not in message


def test_unknown_uri_scheme_is_a_radio_error() -> None:
    with pytest.raises(RadioError, match="No driver found"):
        CrazyflieLink("nope://x", RadioConfig(connect_timeout_s=1.0)).connect()


def test_garbage_from_the_drone_does_not_crash_the_link(link: CrazyflieLink, mock: MockCrazyflie) -> None:
    mock.garbage = True
    for _ in range(10):
        link.set_command(Command(T=9.81, phi=0.0, theta=0.0))
        time.sleep(0.1)
    mock.garbage = False
    n = len(mock.received()[0])
    time.sleep(0.3)
    assert len(mock.received()[0]) > n + 15  # still streaming
    assert link.streaming
    tel = link.telemetry
    assert tel is None or np.isfinite(tel.vbat)


def test_arming_request_is_optional_and_harmless() -> None:
    # protocol 12 (firmware 2026.04): cflib sends the request on the supervisor port
    with (
        MockCrazyflie(MockSettings(protocol_version=12)) as mock,
        CrazyflieLink(mock.uri, RadioConfig(arm=True)) as lk,
    ):
        lk.set_command(Command(T=9.81, phi=0.0, theta=0.0))
        assert mock.wait_for(lambda m: m.state().motors_on, 1.0)


def test_config_rejects_a_rate_too_slow_for_the_watchdog() -> None:
    with pytest.raises(ValueError, match="watchdog"):
        RadioConfig(rate_hz=5.0)
    with pytest.raises(ValueError):
        RadioConfig(log_period_ms=5)
