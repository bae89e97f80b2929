"""The mock firmware's pure models: supervisor, commander, power management, airframe, onboard estimate.

Every number below is the firmware's, stated from its source (crazyflie-firmware 2025.12.1), not
imported from the code under test.
"""

from __future__ import annotations

import math
import struct
from dataclasses import astuple

import numpy as np
import pytest

from firmware_bridge.sim.airframe import Airframe, AirframeSettings
from firmware_bridge.sim.commander import Commander, Source
from firmware_bridge.sim.mock_crazyflie import MockCrazyflie, MockSettings, MotorStopCause
from firmware_bridge.sim.onboard_estimate import OnboardEstimate
from firmware_bridge.sim.power import PowerManager, PowerState
from firmware_bridge.sim.supervisor import Condition, Supervisor, SupervisorState, next_state
from firmware_bridge.wire import PORT_COMMANDER, SETPOINT_FORMAT, WireSetpoint
from flatmpc.errors import ConfigError

DT = 1 / 25  # RATE_SUPERVISOR (stabilizer_types.h:373)
S = SupervisorState


def _booted(sup: Supervisor | None = None) -> Supervisor:
    sup = sup or Supervisor()
    for k in range(3):
        sup.update(k * DT, 0.0, False)
    assert sup.state is S.READY_TO_FLY and sup.armed  # auto-arm (supervisor.c:309-314)
    return sup


def _run(sup: Supervisor, t0: float, t1: float, age0: float | None, motors_until: float) -> float:
    """Step from t0 to t1; the setpoint was last refreshed at ``age0`` (None: always fresh)."""
    t = t0
    while t < t1:
        age = 0.0 if age0 is None else t - age0
        sup.update(t, age, t < motors_until)
        t += DT
    return t


def test_state_machine_follows_the_firmware_tables() -> None:
    # supervisor_state_machine.c:159-205, first match wins
    assert next_state(S.FLYING, Condition.ARMED | Condition.IS_FLYING) is S.FLYING
    warn = Condition.ARMED | Condition.IS_FLYING | Condition.COMMANDER_WDT_WARNING
    assert next_state(S.FLYING, warn) is S.WARNING_LEVEL_OUT
    assert next_state(S.FLYING, warn | Condition.COMMANDER_WDT_TIMEOUT) is S.EXCEPT_FREE_FALL
    assert next_state(S.FLYING, Condition.ARMED) is S.LANDED  # not flying
    assert next_state(S.FLYING, Condition.IS_FLYING) is S.RESET  # disarmed
    # WarningLevelOut has no way to Landed (state_machine.c:238-257)
    assert next_state(S.WARNING_LEVEL_OUT, Condition.ARMED | Condition.COMMANDER_WDT_WARNING) is (
        S.WARNING_LEVEL_OUT
    )
    assert next_state(S.WARNING_LEVEL_OUT, Condition.ARMED) is S.FLYING
    assert next_state(S.EXCEPT_FREE_FALL, Condition.NONE) is S.LOCKED
    assert next_state(S.LOCKED, Condition.ARMED) is S.LOCKED  # reboot required
    assert next_state(S.READY_TO_FLY, Condition.COMMANDER_WDT_TIMEOUT | Condition.ARMED) is S.READY_TO_FLY
    assert next_state(S.LANDED, Condition.ARMED | Condition.COMMANDER_WDT_TIMEOUT) is S.LANDED


def test_silence_while_flying_levels_out_at_500_ms_then_locks_at_2_s() -> None:
    sup = _booted()
    t = _run(sup, 1.0, 2.0, None, motors_until=99.0)
    assert sup.state is S.FLYING and sup.is_flying
    last = t  # the last setpoint; motors keep spinning on the kept thrust
    _run(sup, t, t + 3.0, last, motors_until=99.0)
    entered = dict((s, tt) for tt, s in sup.transitions)
    assert 0.5 < entered[S.WARNING_LEVEL_OUT] - last <= 0.5 + DT + 1e-9
    assert 2.0 < entered[S.EXCEPT_FREE_FALL] - last <= 2.0 + DT + 1e-9
    assert sup.state is S.LOCKED and not sup.motors_allowed and not sup.can_fly
    assert sup.info & 0x40 and not sup.info & 0x08  # supervisor.c:399, 390


def test_stop_then_silence_locks_but_a_fresh_setpoint_after_the_hysteresis_lands() -> None:
    sup = _booted()
    t = _run(sup, 1.0, 2.0, None, motors_until=99.0)
    stop = t  # stop setpoint: motors off, setpoint then ages
    _run(sup, t, t + 2.5, stop, motors_until=stop)
    assert sup.state is S.LOCKED
    sup2 = _booted()
    t = _run(sup2, 1.0, 2.0, None, motors_until=99.0)
    stop = t  # stop + notify: the high-level null setpoints keep it fresh
    _run(sup2, t, t + 2.5, None, motors_until=stop)
    entered = dict((s, tt) for tt, s in sup2.transitions)
    assert sup2.state is S.LANDED and sup2.can_fly
    assert 2.0 - DT <= entered[S.LANDED] - stop <= 2.0 + DT  # IS_FLYING_HYSTERESIS (supervisor.c:55)
    _run(sup2, t + 2.5, t + 6.0, None, motors_until=stop)  # landing timeout 3 s -> reset -> ready
    assert sup2.state is S.READY_TO_FLY


def test_a_shortened_is_flying_hysteresis_lands_that_much_after_the_stop() -> None:
    """The mock's setting for tests that do not look past the landing (0.2 s, not 2 s)."""
    sup = _booted(Supervisor(0.2))
    t = _run(sup, 1.0, 2.0, None, motors_until=99.0)
    stop = t
    _run(sup, t, t + 1.0, None, motors_until=stop)
    entered = dict((s, tt) for tt, s in sup.transitions)
    assert 0.2 - DT <= entered[S.LANDED] - stop <= 0.2 + DT and not sup.is_flying
    with pytest.raises(ConfigError, match="is_flying_hysteresis_s"):
        Supervisor(0.0)


def test_emergency_stop_parameter_locks() -> None:
    sup = _booted()
    sup.emergency_stop = True
    _run(sup, 1.0, 1.2, None, motors_until=0.0)
    assert sup.state is S.LOCKED


def test_commander_priorities_thrust_lock_and_notify() -> None:
    c = Commander()
    c.high_level_step(0.01)  # boot: the stopped planner's null setpoint takes priority 1
    assert c.setpoint.source is Source.HIGH_LEVEL
    assert c.on_radio(0.02, WireSetpoint(0, 0, 0, 30000)) == 0  # locked until a zero thrust
    assert c.on_radio(0.03, WireSetpoint(0, 0, 0, 0)) == 0
    assert c.on_radio(0.04, WireSetpoint(0, 0, 0, 999)) == 0  # rpyt.c:135: < MIN_THRUST 1000
    assert c.on_radio(0.05, WireSetpoint(0, 0, 0, 1000)) == 1000
    assert c.on_radio(0.06, WireSetpoint(0, 0, 0, 65535)) == 60000  # rpyt.c:138: MAX_THRUST
    c.high_level_step(0.07)  # refused: CRTP (2) > HIGHLEVEL (1)
    assert c.setpoint.source is Source.RADIO and c.age(0.5) == pytest.approx(0.44)
    c.on_stop(0.08)
    assert c.setpoint.source is Source.STOP and c.setpoint.thrust == 0
    c.high_level_step(0.09)
    assert c.setpoint.source is Source.STOP  # still refused: the stop's timestamp ages
    c.on_notify_stop()
    c.high_level_step(0.10)
    assert c.setpoint.source is Source.HIGH_LEVEL and c.age(0.10) == 0.0
    assert c.on_radio(0.11, WireSetpoint(0, 0, 0, 20000)) == 20000  # lock stays open (priority 1)


def test_power_management_low_power_after_5_s_then_shutdown() -> None:
    """pm_stm32f4.c:417 (every 100 ms), 425-432 (timestamps above 3.2 / 3.0 V), 321-325 (> 5 s
    under 3.2 V: lowPower), 478-487 (in lowPower, > 5 s under 3.0 V: shutdown)."""
    pm = PowerManager(0.0)
    for k in range(31):  # 0.0 .. 3.0 s at 3.7 V: the last time above 3.2 V is 3.0 s
        pm.update(k * 0.1, 3.7)
    for k in range(31, 81):  # 3.1 .. 8.0 s at 3.1 V (below 3.2, above 3.0): 5.0 s is not > 5 s
        assert pm.update(k * 0.1, 3.1) is PowerState.BATTERY
    assert pm.update(8.1, 3.1) is PowerState.LOW_POWER
    for k in range(82, 131):  # 8.2 .. 13.0 s at 2.9 V: the last time above 3.0 V was 8.1 s
        assert pm.update(k * 0.1, 2.9) is PowerState.LOW_POWER
    assert pm.update(13.2, 2.9) is PowerState.SHUTDOWN
    assert pm.update(14.0, 4.0) is PowerState.SHUTDOWN  # final


@pytest.mark.parametrize(("axis", "drag"), [(1, 0.4), (3, 0.4), (5, 0.5)])
def test_drag_decays_velocity_at_its_rate(axis: int, drag: float) -> None:
    a = Airframe([0, 0, 0, 0, 1.0, 0], AirframeSettings(rotor_tau=0.0, attitude_tau=0.0))
    a.thrust = 9.81
    a.x[axis] = 1.0
    for _ in range(500):  # 1 s at 2 ms, hovering thrust, level
        a.step([9.81, 0.0, 0.0], 0.0, 0.002)
    assert a.x[axis] == pytest.approx(math.exp(-drag), rel=2e-3)


def test_rotor_lag_is_a_first_order_step_response() -> None:
    a = Airframe([0, 0, 0, 0, 1.0, 0], AirframeSettings(rotor_tau=0.1))
    a.thrust = 9.81
    for _ in range(50):  # 0.1 s = one time constant
        a.step([12.81, 0.0, 0.0], 0.0, 0.002)
    assert a.thrust == pytest.approx(9.81 + 3.0 * (1 - math.exp(-1.0)), rel=1e-6)


def test_attitude_lag_and_the_floor_with_touchdown_speed() -> None:
    a = Airframe([0, 0, 0, 0, 0.5, 0], AirframeSettings(rotor_tau=0.0, drag_z=0.0))
    speeds = []
    for _ in range(1000):  # motors off: free fall from 0.5 m
        speed = a.step([0.0, 0.1, 0.0], 0.0, 0.002)
        if speed is not None:
            speeds.append(speed)
    assert len(speeds) == 1 and speeds[0] == pytest.approx(math.sqrt(2 * 9.81 * 0.5), rel=0.01)
    assert a.x[4] == 0.0 and a.x[5] == 0.0 and a.on_floor  # resting, not sinking
    assert a.attitude[0] == pytest.approx(0.1 * (1 - math.exp(-2.0 / 0.03)))


def test_onboard_estimate_reset_snaps_position_but_trusts_a_wrong_yaw() -> None:
    est = OnboardEstimate()
    true_pos, true_yaw = np.array([0.6, 0.2, 0.0]), 1.0
    est.reset(true_pos, true_yaw, (0.0, 0.0, 0.0), 0.0)  # kalman_core.c:133-147: origin, +x
    pos, yaw = est.estimate(true_pos, true_yaw)
    assert np.allclose(pos, 0.0) and yaw == pytest.approx(0.0)
    est.update_position(np.zeros(3), 0.01)  # P0 = 100^2 (xy), 1 (z) vs R = 0.01^2
    pos, _ = est.estimate(true_pos, true_yaw)
    assert np.allclose(pos, true_pos, atol=1e-4)
    for _ in range(3):
        est.update_position(np.zeros(3), 0.01)  # extpos: no yaw information
    assert est.estimate(true_pos, true_yaw)[1] == pytest.approx(0.0)
    est.update_yaw(0.0, 4.5e-3)  # extpose: gain 1e-4 / (1e-4 + 4.5e-3^2)
    k = 1e-4 / (1e-4 + 4.5e-3**2)
    assert est.estimate(true_pos, true_yaw)[1] == pytest.approx(true_yaw * k)


class _VirtualClockMock(MockCrazyflie):
    """The mock firmware stepped by hand on a virtual clock (no thread, no socket traffic)."""

    def __init__(self, settings: MockSettings) -> None:
        self.virtual_t = 0.0
        super().__init__(settings)

    def now(self) -> float:
        return self.virtual_t

    def run_for(self, seconds: float, setpoint: WireSetpoint | None = None, dt: float = 0.002) -> None:
        for _ in range(round(seconds / dt)):
            if setpoint is not None and not self.mute:
                self._dispatch(PORT_COMMANDER, 0, struct.pack(SETPOINT_FORMAT, *astuple(setpoint)))
            self.virtual_t += dt
            with self._lock:
                self._tick(dt)


def test_a_critically_low_battery_powers_the_drone_off_in_flight() -> None:
    """pm_stm32f4.c: lowPower after > 5 s under 3.2 V, then shutdown after > 5 s under 3.0 V."""
    mock = _VirtualClockMock(MockSettings(vbat=3.25, vbat_sag=0.3))
    try:
        hover = WireSetpoint(0.0, 0.0, 0.0, 42000)  # under load: 3.25 - 0.3 * 0.7 = 3.04 V
        mock.run_for(0.1, WireSetpoint(0.0, 0.0, 0.0, 0))
        mock.run_for(1.0, hover)
        assert mock.state().x[4] > 0.1 and mock.state().power is PowerState.BATTERY
        mock.run_for(4.5, hover)
        assert mock.state().power is PowerState.LOW_POWER  # > 5 s under 3.2 V
        assert mock.state().motors_on
        mock.vbat = 3.1  # 2.89 V under load: critical
        mock.run_for(4.9, hover)
        assert mock.state().motors_on and not mock.powered_off
        mock.run_for(0.4, hover)
        assert mock.powered_off and mock.mute and not mock.state().motors_on
        assert mock.motor_stops[-1].cause is MotorStopCause.POWER_OFF and mock.motor_stops[-1].z > 0.1
    finally:
        mock.close()
