"""The mock firmware behind real cflib over a real loopback socket (firmware_bridge.sim.mock_crazyflie)."""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Iterator

import pytest
from cflib.crazyflie import Crazyflie
from cflib.crazyflie.log import LogConfig
from cflib.crazyflie.syncCrazyflie import SyncCrazyflie

from firmware_bridge.radio import init_drivers_once
from firmware_bridge.sim.mock_crazyflie import MockCrazyflie, MockSettings, MotorStopCause
from firmware_bridge.sim.supervisor import SupervisorState
from firmware_bridge.wire import MAX_THRUST_U16, FirmwareThrust, ThrustMap

HOVER = ThrustMap().to_u16(9.81)


@pytest.fixture(params=[10, 3], ids=["toc-v2", "toc-v1"])
def mock(request: pytest.FixtureRequest) -> Iterator[MockCrazyflie]:
    """Protocol 10 (firmware 2025.09, TOC v2) and 3 (cflib falls back to TOC v1, u8 ids)."""
    with MockCrazyflie(MockSettings(protocol_version=request.param)) as m:
        yield m


def _open(mock: MockCrazyflie) -> SyncCrazyflie:
    init_drivers_once()
    s = SyncCrazyflie(mock.uri, cf=Crazyflie())
    opener = threading.Thread(target=s.open_link, daemon=True)
    opener.start()
    opener.join(5.0)
    assert s.is_link_open(), "cflib did not connect to the mock"
    deadline = time.monotonic() + 5.0
    while not s.is_params_updated() and time.monotonic() < deadline:
        time.sleep(0.01)
    return s


@pytest.fixture
def scf(mock: MockCrazyflie) -> Iterator[SyncCrazyflie]:
    s = _open(mock)
    yield s
    s.close_link()


@pytest.fixture
def fw() -> Iterator[tuple[SyncCrazyflie, MockCrazyflie]]:
    """One mock (protocol 10) behind cflib, for the supervisor's timed behaviour."""
    with MockCrazyflie(MockSettings()) as m:
        s = _open(m)
        yield s, m
        s.close_link()


def _stream(
    scf: SyncCrazyflie,
    roll: float,
    pitch: float,
    yaw: float,
    thrust: int,
    seconds: float,
    rate: float = 100.0,
) -> None:
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        scf.cf.commander.send_setpoint(roll, pitch, yaw, thrust)
        time.sleep(1.0 / rate)


def test_connection_sequence_and_param_values(scf: SyncCrazyflie, mock: MockCrazyflie) -> None:
    assert scf.is_params_updated()
    assert scf.cf.platform.get_protocol_version() == mock.settings.protocol_version
    assert scf.cf.param.get_value("flightmode.stabModeYaw") == "0"
    assert float(scf.cf.param.get_value("locSrv.extPosStdDev")) == pytest.approx(0.01)
    assert scf.cf.log.toc.get_element_by_complete_name("pm.vbat") is not None


def test_param_write_is_echoed_and_applied(scf: SyncCrazyflie, mock: MockCrazyflie) -> None:
    got = threading.Event()

    def on_update(name: str, value: str) -> None:
        if value == "2":
            got.set()

    scf.cf.param.add_update_callback(group="stabilizer", name="estimator", cb=on_update)
    scf.cf.param.set_value("stabilizer.estimator", 2)
    assert got.wait(2.0)
    assert mock.param("stabilizer.estimator") == 2


def test_log_block_streams_battery_and_legacy_pitch(scf: SyncCrazyflie, mock: MockCrazyflie) -> None:
    mock.vbat = 3.7
    samples: list[dict[str, float]] = []
    log = LogConfig("t", 20)
    for name in ("pm.vbat", "stabilizer.pitch"):
        log.add_variable(name, "float")
    log.data_received_cb.add_callback(lambda ts, data, conf: samples.append(data))
    scf.cf.log.add_config(log)
    log.start()
    scf.cf.commander.send_setpoint(0, 0, 0, 0)
    _stream(scf, 0.0, 4.0, 0.0, HOVER, 0.4)
    assert len(samples) >= 5
    sag = mock.settings.vbat_sag * HOVER / MAX_THRUST_U16  # the reading sags under load
    assert samples[-1]["pm.vbat"] == pytest.approx(3.7 - sag, abs=1e-6)
    theta = mock.state().attitude[1]
    assert theta > 0  # cflib pitch +4 deg is a right-handed (nose-down, +x) pitch
    assert samples[-1]["stabilizer.pitch"] == pytest.approx(-math.degrees(theta), abs=0.5)


def test_thrust_is_locked_until_a_zero_setpoint(scf: SyncCrazyflie, mock: MockCrazyflie) -> None:
    _stream(scf, 0, 0, 0, HOVER, 0.1)
    assert all(s.thrust_applied == 0 and s.locked for s in mock.received()[0])
    assert mock.state().x[4] == 0.0
    scf.cf.commander.send_setpoint(0, 0, 0, 0)
    _stream(scf, 0, 0, 0, 65000, 0.3)
    last = mock.received()[0][-1]
    assert not last.locked and last.thrust_applied == MAX_THRUST_U16
    assert mock.state().x[4] > 0.0  # it took off
    scf.cf.commander.send_setpoint(0, 0, 0, 500)
    time.sleep(0.05)
    assert mock.received()[0][-1].thrust_applied == 0  # below MIN_THRUST_U16


# crazyflie-firmware 2025.12.1, src/modules/src/supervisor.c:57-58 and :55, stabilizer_types.h:373
WDT_WARNING_S, WDT_TIMEOUT_S, SUPERVISOR_PERIOD_S = 0.5, 2.0, 1 / 25
# supervisor.c:379-403: bit 1 armed, 2 auto-arm, 3 can fly, 4 is flying, 6 locked
ARMED, AUTO_ARM, CAN_FLY, IS_FLYING, LOCKED = 0x02, 0x04, 0x08, 0x10, 0x40


def _entered(mock: MockCrazyflie, state: SupervisorState) -> float:
    return next(t for t, s in mock.supervisor_transitions if s is state)


def _log_info(scf: SyncCrazyflie) -> int:
    samples: list[int] = []
    log = LogConfig("sup", 20)
    log.add_variable("supervisor.info", "uint16_t")
    log.data_received_cb.add_callback(lambda ts, data, conf: samples.append(int(data["supervisor.info"])))
    scf.cf.log.add_config(log)
    log.start()
    deadline = time.monotonic() + 1.0
    while len(samples) < 2 and time.monotonic() < deadline:
        time.sleep(0.01)
    log.stop()
    log.delete()
    assert samples, "no supervisor.info sample"
    return samples[-1]


def test_supervisor_info_at_rest_says_it_can_fly(fw: tuple[SyncCrazyflie, MockCrazyflie]) -> None:
    scf, mock = fw
    assert _log_info(scf) == ARMED | AUTO_ARM | CAN_FLY
    assert mock.state().supervisor is SupervisorState.READY_TO_FLY


def test_supervisor_port_answers_cflib_from_protocol_12() -> None:
    init_drivers_once()
    with MockCrazyflie(MockSettings(protocol_version=12)) as m:
        s = SyncCrazyflie(m.uri, cf=Crazyflie())
        s.open_link()
        try:
            assert s.cf.supervisor.read_bitfield() == ARMED | AUTO_ARM | CAN_FLY
            assert s.cf.supervisor.can_fly and not s.cf.supervisor.is_locked
        finally:
            s.close_link()


def test_watchdog_levels_out_keeping_thrust_then_stops_and_locks(
    fw: tuple[SyncCrazyflie, MockCrazyflie],
) -> None:
    scf, mock = fw
    scf.cf.commander.send_setpoint(0, 0, 0, 0)
    _stream(scf, 5.0, 5.0, 0.0, HOVER, 0.4)
    t_last = mock.received()[0][-1].t
    assert mock.state().attitude[0] > 0.05 and mock.state().supervisor is SupervisorState.FLYING
    assert mock.wait_for(lambda m: m.state().supervisor is SupervisorState.WARNING_LEVEL_OUT, 1.0)
    assert WDT_WARNING_S <= _entered(mock, SupervisorState.WARNING_LEVEL_OUT) - t_last
    assert (
        _entered(mock, SupervisorState.WARNING_LEVEL_OUT) - t_last <= WDT_WARNING_S + 2 * SUPERVISOR_PERIOD_S
    )
    time.sleep(0.3)
    s = mock.state()
    assert abs(s.attitude[0]) < 0.01 and abs(s.attitude[1]) < 0.01  # levelled
    assert s.motors_on and s.thrust_applied == HOVER  # the last thrust kept
    assert s.supervisor_info & IS_FLYING
    assert mock.wait_for(lambda m: m.state().supervisor is SupervisorState.LOCKED, 2.0)
    t_stop = mock.motor_stops[-1].t
    assert WDT_TIMEOUT_S <= t_stop - t_last <= WDT_TIMEOUT_S + 2 * SUPERVISOR_PERIOD_S
    assert mock.motor_stops[-1].cause is MotorStopCause.WATCHDOG
    assert mock.motor_stops[-1].z > 0.0  # it was in the air
    assert _log_info(scf) & LOCKED and not _log_info(scf) & CAN_FLY
    scf.cf.commander.send_setpoint(0, 0, 0, 0)
    _stream(scf, 0, 0, 0, HOVER, 0.2)
    assert not mock.state().motors_on  # locked until reboot
    mock.reboot()
    scf.cf.commander.send_setpoint(0, 0, 0, 0)
    _stream(scf, 0, 0, 0, HOVER, 0.1)
    assert mock.state().motors_on


def test_stop_then_silence_locks_the_drone(fw: tuple[SyncCrazyflie, MockCrazyflie]) -> None:
    """After a stop the supervisor counts the drone as flying for 2 s (supervisor.c:55, 204-208);
    the stop setpoint ages, level-out at 0.5 s, locked at 2 s (supervisor_state_machine.c:159-267)."""
    scf, mock = fw
    scf.cf.commander.send_setpoint(0, 0, 0, 0)
    _stream(scf, 0, 0, 0, HOVER, 0.3)
    scf.cf.commander.send_stop_setpoint()
    assert mock.wait_for(lambda m: bool(m.stop_times) and not m.state().motors_on, 0.5)
    t_stop = mock.stop_times[-1]
    assert mock.motor_stops[-1].cause is MotorStopCause.STOP_SETPOINT
    assert mock.motor_stops[-1].t - t_stop < 0.02
    assert mock.state().supervisor_info & IS_FLYING  # still "flying" right after the stop
    assert mock.wait_for(lambda m: m.state().supervisor is SupervisorState.LOCKED, 2.5)
    assert WDT_TIMEOUT_S <= _entered(mock, SupervisorState.LOCKED) - t_stop <= WDT_TIMEOUT_S + 0.15


def test_stop_then_notify_setpoint_stop_does_not_lock(fw: tuple[SyncCrazyflie, MockCrazyflie]) -> None:
    scf, mock = fw
    scf.cf.commander.send_setpoint(0, 0, 0, 0)
    _stream(scf, 0, 0, 0, HOVER, 0.3)
    scf.cf.commander.send_stop_setpoint()
    scf.cf.commander.send_notify_setpoint_stop()
    assert mock.wait_for(lambda m: bool(m.notify_stop_times), 0.5)
    t_stop = mock.stop_times[-1]
    # not flying once the 2 s hysteresis after the last thrust has passed: Landed, can fly
    assert mock.wait_for(lambda m: m.state().supervisor is SupervisorState.LANDED, 2.5)
    assert _entered(mock, SupervisorState.LANDED) - t_stop >= 2.0 - SUPERVISOR_PERIOD_S
    time.sleep(0.3)
    assert SupervisorState.LOCKED not in [s for _, s in mock.supervisor_transitions]
    assert _log_info(scf) & CAN_FLY
    scf.cf.commander.send_setpoint(0, 0, 0, 0)
    _stream(scf, 0, 0, 0, HOVER, 0.1)
    assert mock.state().motors_on  # flies again


def test_stop_setpoint_cuts_the_motors(scf: SyncCrazyflie, mock: MockCrazyflie) -> None:
    scf.cf.commander.send_setpoint(0, 0, 0, 0)
    _stream(scf, 0, 0, 0, HOVER, 0.1)
    assert mock.state().motors_on
    scf.cf.commander.send_stop_setpoint()
    assert mock.wait_for(lambda m: not m.state().motors_on and bool(m.stop_times), 0.5)
    assert mock.motor_stops[-1].cause is MotorStopCause.STOP_SETPOINT


@pytest.mark.parametrize("mode", [0, 1])
def test_yaw_mode_parameter(scf: SyncCrazyflie, mock: MockCrazyflie, mode: int) -> None:
    scf.cf.param.set_value("flightmode.stabModeYaw", mode)
    assert mock.wait_for(lambda m: m.param("flightmode.stabModeYaw") == mode, 1.0)
    scf.cf.commander.send_setpoint(0, 0, 0, 0)
    _stream(scf, 0, 0, 20.0, HOVER, 0.5)
    psi = mock.state().attitude[2]
    if mode == 1:  # ANGLE: the field is the yaw angle, deg
        assert psi == pytest.approx(math.radians(20.0))
    else:  # RATE: the field is a yaw rate whose sign the firmware inverts
        assert -math.radians(20.0) * 0.7 < psi < -math.radians(20.0) * 0.3


def test_extpos_and_extpose_are_received(scf: SyncCrazyflie, mock: MockCrazyflie) -> None:
    scf.cf.extpos.send_extpos(0.1, 0.2, 0.3)
    scf.cf.extpos.send_extpose(0.4, 0.5, 0.6, 0.0, 0.0, 0.0, 1.0)
    assert mock.wait_for(lambda m: len(m.received()[2]) == 2, 1.0)
    p1, p2 = mock.received()[2]
    assert p1.position == pytest.approx((0.1, 0.2, 0.3)) and p1.quaternion is None
    assert p2.position == pytest.approx((0.4, 0.5, 0.6)) and p2.quaternion == (0, 0, 0, 1)


def test_garbage_does_not_break_cflib(scf: SyncCrazyflie, mock: MockCrazyflie) -> None:
    mock.garbage = True
    scf.cf.commander.send_setpoint(0, 0, 0, 0)
    _stream(scf, 0, 0, 0, HOVER, 1.0)
    mock.garbage = False
    n = len(mock.received()[0])
    _stream(scf, 0, 0, 0, HOVER, 0.2)
    assert len(mock.received()[0]) > n + 5
    assert scf.cf.link is not None


def test_mute_drone_never_answers() -> None:
    init_drivers_once()
    with MockCrazyflie(MockSettings()) as m:
        m.mute = True
        s = SyncCrazyflie(m.uri, cf=Crazyflie())
        failures: list[Exception] = []

        def open_link() -> None:
            try:
                s.open_link()
            except Exception as exc:  # cflib raises a bare Exception when it gives up
                failures.append(exc)

        opener = threading.Thread(target=open_link, daemon=True)
        opener.start()
        opener.join(1.0)
        assert opener.is_alive()  # cflib alone would wait forever
        assert m.packets_received == 0
        s.cf.connection_failed.call(m.uri, "test gives up")
        # cflib's close_link() joins its packet thread for up to 1 s; a loaded machine adds more
        opener.join(10.0)
        assert not opener.is_alive()
        assert "test gives up" in str(failures[0])


@pytest.mark.parametrize(
    "ending", ["stop", "stop-notify-close", "stop-notify-landed-close"], ids=lambda e: str(e)
)
def test_two_connections_are_one_power_cycle(ending: str) -> None:
    """A first session flies, ends, closes; a second cflib connection to the same running mock
    finds it locked or free to fly.

    cflib's ``close_link`` itself sends ``send_setpoint(0, 0, 0, 0)`` (cflib ``crazyflie/__init__.py``
    ``close_link``): a CRTP-priority setpoint that undoes notify-setpoint-stop. Closed while the
    supervisor still counts the drone as flying (2 s after the motors stopped), that setpoint
    ages into the watchdog and locks the drone; closed after the supervisor says "landed"
    (``supervisor.info`` bit 4 clear), it does not.
    """
    init_drivers_once()
    with MockCrazyflie(MockSettings()) as m:
        first = _open(m)
        first.cf.commander.send_setpoint(0, 0, 0, 0)
        _stream(first, 0, 0, 0, int(1.2 * HOVER), 0.4)
        assert m.state().x[4] > 0.0
        first.cf.commander.send_stop_setpoint()
        if ending != "stop":
            first.cf.commander.send_notify_setpoint_stop()
        if ending == "stop-notify-landed-close":
            assert m.wait_for(lambda mock: not mock.state().supervisor_info & IS_FLYING, 2.5)
        time.sleep(0.05)
        first.close_link()
        time.sleep(2.3)  # the operator reconnects a few seconds later
        second = _open(m)
        try:
            info = _log_info(second)
            second.cf.commander.send_setpoint(0, 0, 0, 0)
            _stream(second, 0, 0, 0, HOVER, 0.2)
            if ending == "stop-notify-landed-close":
                assert info & CAN_FLY and not info & LOCKED
                assert m.state().motors_on
            else:
                assert info & LOCKED and not info & CAN_FLY
                assert not m.state().motors_on  # setpoints zeroed until a reboot
                assert all(s.supervisor is SupervisorState.LOCKED for s in m.received()[0][-5:])
        finally:
            second.close_link()


@pytest.mark.parametrize(
    ("firmware", "off_below", "newton_per_unit"),
    [  # motors.c + platform_defaults_cf2.h: THRUST_MIN / THRUST_MAX * 65535, 4 THRUST_MAX / 65535
        (FirmwareThrust.V2025_09, 11651, 4 * 0.1125 / 65535),
        (FirmwareThrust.V2025_12_1, 7000, 4 * 0.12 / 65535),
    ],
)
def test_motors_follow_the_mock_firmware_generation(
    firmware: FirmwareThrust, off_below: int, newton_per_unit: float
) -> None:
    with MockCrazyflie(MockSettings(firmware=firmware)) as m:
        s = _open(m)
        try:
            s.cf.commander.send_setpoint(0, 0, 0, 0)
            _stream(s, 0, 0, 0, off_below - 1, 0.1)
            assert m.received()[0][-1].thrust_applied == off_below - 1  # the commander passes it
            assert not m.state().motors_on  # the motor driver outputs 0 below THRUST_MIN
            _stream(s, 0, 0, 0, 40000, 0.1)
            assert m.state().motors_on
            assert m.received()[1][-1].T == pytest.approx(40000 * newton_per_unit / 0.029, rel=1e-6)
        finally:
            s.close_link()


def test_emergency_stop_parameter_locks_until_a_reboot(fw: tuple[SyncCrazyflie, MockCrazyflie]) -> None:
    """``stabilizer.stop`` (supervisor.c:527, 355-357) -> ExceptFreeFall -> Locked; a power cycle
    brings the non-persistent parameter back to 0."""
    scf, mock = fw
    scf.cf.commander.send_setpoint(0, 0, 0, 0)
    _stream(scf, 0, 0, 0, HOVER, 0.2)
    scf.cf.param.set_value("stabilizer.stop", 1)
    assert mock.wait_for(lambda m: m.state().supervisor is SupervisorState.LOCKED, 1.0)
    _stream(scf, 0, 0, 0, HOVER, 0.1)
    assert not mock.state().motors_on
    assert mock.motor_stops[-1].cause is MotorStopCause.EMERGENCY_STOP
    mock.reboot()
    assert mock.param("stabilizer.stop") == 0
    scf.cf.commander.send_setpoint(0, 0, 0, 0)
    _stream(scf, 0, 0, 0, HOVER, 0.1)
    assert mock.state().motors_on
