"""A fake Crazyflie firmware on loopback UDP, behind cflib's unmodified UDP driver.

:class:`MockCrazyflie` serves ``mock.uri`` (``udp://127.0.0.1:PORT``) through
:class:`~firmware_bridge.sim.crtp_server.CrtpServer` (cflib's whole connection sequence, params,
log blocks) and runs, on its own clock, what the firmware does with setpoints, each part modelled
from the crazyflie-firmware sources and citing them:

- the commander (:mod:`firmware_bridge.sim.commander`): priorities, the thrust lock, thrust below
  1000 = 0 and capped at 60000, the stop setpoint, notify-setpoint-stop;
- the supervisor (:mod:`firmware_bridge.sim.supervisor`): level-out 500 ms after the last setpoint
  keeping the thrust, motors off and "locked, reboot required" after 2 s while flying, the
  ``supervisor.info`` bits (log variable, and port 9 from protocol 12);
- the motors: one firmware generation's thrust curve (:class:`firmware_bridge.wire.FirmwareThrust`),
  battery compensated and saturating when the battery cannot supply the voltage;
- power management (:mod:`firmware_bridge.sim.power`): low-power state and shutdown;
- the airframe (:mod:`firmware_bridge.sim.airframe`): drag, rotor and attitude lag, the floor.

One :class:`MockCrazyflie` is one power cycle: it can serve several cflib connections in a row
(the supervisor's lock persists), and :meth:`MockCrazyflie.reboot` power-cycles it. It records what
it received, every motor stop (:class:`MotorStop`) and touchdown, and can be told to go mute (a drone
out of range: nothing in, nothing out) or to send garbage datagrams.
"""

from __future__ import annotations

import logging
import math
import struct
from collections.abc import Callable
from dataclasses import dataclass, field
from enum import Enum

import numpy as np

from firmware_bridge.sim.airframe import Airframe, AirframeSettings
from firmware_bridge.sim.commander import HIGH_LEVEL_RATE_HZ, Commander, Source
from firmware_bridge.sim.crtp_server import (
    LOG_FLOAT,
    LOG_I8,
    LOG_U8,
    LOG_U16,
    PARAM_FLOAT,
    PARAM_READ_ONLY,
    PARAM_U8,
    CrtpServer,
    Param,
)
from firmware_bridge.sim.onboard_estimate import OnboardEstimate
from firmware_bridge.sim.power import PERIOD_S as PM_PERIOD_S
from firmware_bridge.sim.power import PowerManager, PowerState
from firmware_bridge.sim.supervisor import IS_FLYING_HYSTERESIS_S, Condition, Supervisor, SupervisorState
from firmware_bridge.sim.supervisor import RATE_HZ as SUPERVISOR_RATE_HZ
from firmware_bridge.wire import (
    CF_MASS_KG,
    EXTPOS_CHANNEL,
    EXTPOS_FORMAT,
    EXTPOSE_CHANNEL,
    EXTPOSE_FORMAT,
    EXTPOSE_TYPE,
    FIRMWARE_PITCH_SIGN,
    GENERIC_TYPE_STOP,
    LOG_PITCH,
    LOG_ROLL,
    LOG_SUPERVISOR_INFO,
    LOG_VBAT,
    LOG_YAW,
    MAX_THRUST_U16,
    META_COMMAND_CHANNEL,
    META_NOTIFY_SETPOINT_STOP,
    PARAM_EXTPOS_STD,
    PARAM_EXTQUAT_STD,
    PARAM_YAW_MODE,
    PORT_COMMANDER,
    PORT_COMMANDER_GENERIC,
    PORT_LOCALIZATION,
    PORT_SUPERVISOR,
    WATCHDOG_LEVEL_S,
    WATCHDOG_SHUTDOWN_S,
    FirmwareThrust,
    Propellers,
    WireSetpoint,
    YawMode,
)

logger = logging.getLogger(__name__)

BOOT_SUPERVISOR_STEPS = 3
"""Supervisor steps run at power-up, before the radio answers: NotInitialized -> PreFlChecksNotPassed
-> PreFlChecksPassed (auto-armed) -> ReadyToFly (a real firmware boots for about a second first)."""
# supervisor port (cflib crazyflie/supervisor.py; firmware 2026.04 crtp_supervisor.c)
SUPERVISOR_CH_INFO = 0
SUPERVISOR_GET_STATE_BITFIELD = 0x0C


class Watchdog(Enum):
    """The age of the commander's setpoint as the supervisor sees it (``supervisor.c:339-345``)."""

    ACTIVE = "active"
    WARNING = "warning"
    """Older than ``WATCHDOG_LEVEL_S``: a flying drone levels out, thrust kept."""
    TIMEOUT = "timeout"
    """Older than ``WATCHDOG_SHUTDOWN_S``: a flying drone stops its motors and locks."""


class MotorStopCause(Enum):
    """Why the motors went from spinning to stopped."""

    STOP_SETPOINT = "stop_setpoint"
    """A generic stop setpoint (``send_stop_setpoint``)."""
    LOW_THRUST = "low_thrust"
    """A setpoint whose thrust field is below the motor-off threshold (or the thrust lock)."""
    NOTIFY_STOP = "notify_stop"
    """notify-setpoint-stop let the high-level commander's null setpoint in."""
    WATCHDOG = "watchdog"
    """No setpoint for ``WATCHDOG_SHUTDOWN_S`` while flying: the supervisor locked the drone."""
    EMERGENCY_STOP = "emergency_stop"
    """The ``stabilizer.stop`` parameter."""
    SUPERVISOR = "supervisor"
    """Any other supervisor state that does not allow the motors to run."""
    POWER_OFF = "power_off"
    """Power management shut the system down (battery critically low)."""


@dataclass(frozen=True)
class MockSettings:
    """The simulated drone.

    Attributes:
        x0: initial plant state ``[x, vx, y, vy, z, vz]`` (m, m/s), shape (6,).
        firmware: the firmware generation whose thrust curve the motors follow.
        propellers: the propeller setup that curve was built for (the firmware's Kconfig choice).
        fitted_propellers: the propellers actually on the drone (None: the same); a mismatch
            makes the force differ from the curve's (about -4 % at hover for 2.1+ propellers on
            a firmware built for the legacy ones).
        mass_kg: the true vehicle mass, kg (the bridge's thrust map may assume another).
        airframe: drag, rotor and attitude lag of the vehicle.
        rate_hz: physics rate, Hz (the supervisor, high-level commander and power management
            run at their firmware rates on the same clock).
        protocol_version: CRTP protocol version reported (>= 4: TOC v2; 10: firmware 2025.09 to
            2025.12.1; 12: 2026.04, which adds the supervisor port cflib's ``Supervisor`` reads).
        vbat: battery voltage at rest, V (settable: ``mock.vbat``).
        vbat_sag: voltage drop at full thrust, V (the reading sags linearly with thrust).
        garbage_rate_hz: garbage datagrams per second when garbage is on.
        seed: seed of the garbage generator.
        is_flying_hysteresis_s: the supervisor counts the drone as flying this long after the
            motors went idle, s (the firmware's 2 s; tests that do not look past the landing
            shorten it, so that the bridge's close need not wait it out).
    """

    x0: tuple[float, ...] = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
    firmware: FirmwareThrust = FirmwareThrust.V2025_12_1
    propellers: Propellers = Propellers.PLUS
    fitted_propellers: Propellers | None = None
    mass_kg: float = CF_MASS_KG
    airframe: AirframeSettings = field(default_factory=AirframeSettings)
    rate_hz: float = 500.0
    protocol_version: int = 10
    vbat: float = 4.0
    vbat_sag: float = 0.3
    garbage_rate_hz: float = 200.0
    seed: int = 0
    is_flying_hysteresis_s: float = IS_FLYING_HYSTERESIS_S


@dataclass(frozen=True)
class ReceivedSetpoint:
    """One port-3 setpoint: the wire fields, the thrust the commander applied (after the thrust
    lock, the 1000 minimum and the 60000 cap), whether the thrust lock held, and the supervisor
    state it met."""

    t: float
    wire: WireSetpoint
    thrust_applied: int
    locked: bool
    supervisor: SupervisorState


@dataclass(frozen=True)
class DecodedCommand:
    """A setpoint decoded to the paper's input (eq. 3): ``T`` m/s^2 (the true thrust of the
    mock's curve and mass), ``phi``/``theta``/``psi`` rad."""

    t: float
    T: float
    phi: float
    theta: float
    psi: float


@dataclass(frozen=True)
class ReceivedPose:
    """An extpos (``quaternion`` None) or extpose packet: position m, quaternion [qx, qy, qz, qw]."""

    t: float
    position: tuple[float, float, float]
    quaternion: tuple[float, float, float, float] | None


@dataclass(frozen=True)
class MotorStop:
    """The motors stopped: mock time ``t`` s, the true height ``z`` m and vertical speed ``vz`` m/s."""

    t: float
    z: float
    vz: float
    cause: MotorStopCause


@dataclass(frozen=True)
class Touchdown:
    """The vehicle reached the floor at mock time ``t`` s with downward speed ``speed`` m/s (>= 0)."""

    t: float
    speed: float


@dataclass(frozen=True)
class MockState:
    """A snapshot of the simulated drone."""

    t: float
    x: np.ndarray
    attitude: np.ndarray
    watchdog: Watchdog
    supervisor: SupervisorState
    supervisor_info: int
    power: PowerState
    thrust_applied: int
    motors_on: bool
    vbat: float


def _default_params() -> list[Param]:
    """The parameters at power-up (none of them persistent in the firmware)."""
    return [
        Param("stabilizer", "estimator", PARAM_U8, 1),
        Param("stabilizer", "stop", PARAM_U8, 0),
        Param("flightmode", "stabModeYaw", PARAM_U8, int(YawMode.RATE)),
        Param("flightmode", "stabModeRoll", PARAM_U8, 1),
        Param("flightmode", "stabModePitch", PARAM_U8, 1),
        Param("kalman", "resetEstimation", PARAM_U8, 0),
        Param("kalman", "initialX", PARAM_FLOAT, 0.0),  # estimator_kalman.c:581-593
        Param("kalman", "initialY", PARAM_FLOAT, 0.0),
        Param("kalman", "initialZ", PARAM_FLOAT, 0.0),
        Param("kalman", "initialYaw", PARAM_FLOAT, 0.0),
        Param("locSrv", "extPosStdDev", PARAM_FLOAT, 0.01),
        Param("locSrv", "extQuatStdDev", PARAM_FLOAT, 4.5e-3),
        Param("firmware", "protocol", PARAM_U8 | PARAM_READ_ONLY, 0),
    ]


class MockCrazyflie(CrtpServer):
    """Fake firmware; use as a context manager or call :meth:`start` and :meth:`close`."""

    def __init__(self, settings: MockSettings | None = None) -> None:
        self.settings = settings or MockSettings()
        s = self.settings
        super().__init__(s.protocol_version, s.rate_hz, s.garbage_rate_hz, s.seed)
        self.curve = self.settings.firmware.curve(self.settings.propellers)
        """The firmware's thrust curve."""
        fitted = self.settings.fitted_propellers
        self._fitted = None if fitted is None else self.settings.firmware.curve(fitted)
        self.vbat = self.settings.vbat
        """Battery voltage at rest, V (the logged ``pm.vbat`` sags below it with thrust)."""
        self._log_toc = [
            (LOG_VBAT, LOG_FLOAT, self._measured_vbat),
            ("pm.state", LOG_I8, lambda: int(self._pm.state)),
            (LOG_ROLL, LOG_FLOAT, lambda: math.degrees(self._airframe.attitude[0])),
            (LOG_PITCH, LOG_FLOAT, lambda: FIRMWARE_PITCH_SIGN * math.degrees(self._airframe.attitude[1])),
            (LOG_YAW, LOG_FLOAT, lambda: math.degrees(self._airframe.attitude[2])),
            ("stabilizer.thrust", LOG_U16, lambda: self._thrust_applied),
            (LOG_SUPERVISOR_INFO, LOG_U16, lambda: self._supervisor.info),  # supervisor.c:550
            ("sys.canfly", LOG_U8, lambda: int(self._supervisor.can_fly)),  # supervisor.c:507 (deprecated)
            ("sys.isFlying", LOG_U8, lambda: int(self._supervisor.is_flying)),  # supervisor.c:513
            ("stateEstimate.x", LOG_FLOAT, lambda: self._estimate()[0][0]),
            ("stateEstimate.y", LOG_FLOAT, lambda: self._estimate()[0][1]),
            ("stateEstimate.z", LOG_FLOAT, lambda: self._estimate()[0][2]),
            ("stateEstimate.yaw", LOG_FLOAT, lambda: math.degrees(self._estimate()[1])),  # deg
        ]
        self.powered_off = False
        """True once power management shut the system down (then the drone is mute)."""
        self.reboot()

    # --- lifecycle -----------------------------------------------------------------------
    def reboot(self) -> None:
        """Power-cycle: plant back to ``x0``, supervisor (booted to ReadyToFly), commander and
        parameters fresh, records cleared."""
        with self._lock:
            t = self.now()
            self._airframe = Airframe(self.settings.x0, self.settings.airframe)
            self._commander = Commander()
            self._onboard = OnboardEstimate()
            self._supervisor = Supervisor(self.settings.is_flying_hysteresis_s)
            for k in range(BOOT_SUPERVISOR_STEPS):  # booted: NotInitialized -> ... -> ReadyToFly
                self._supervisor.update(t - (BOOT_SUPERVISOR_STEPS - k) / SUPERVISOR_RATE_HZ, 0.0, False)
            self._pm = PowerManager(t)
            self._next_hl = self._next_sup = self._next_pm = t
            self._psi = 0.0
            self._thrust_applied = 0
            self._motors_on = False
            self._takeoff_t: float | None = None
            self._ext_accel = np.zeros(3)
            self._ext_accel_until = t
            self.setpoints: list[ReceivedSetpoint] = []
            self.decoded: list[DecodedCommand] = []
            self.poses: list[ReceivedPose] = []
            self.stop_times: list[float] = []
            """Mock times of the generic stop setpoints received."""
            self.notify_stop_times: list[float] = []
            """Mock times of the notify-setpoint-stop meta commands received."""
            self.motor_stops: list[MotorStop] = []
            self.touchdowns: list[Touchdown] = []
            self.param_writes: list[tuple[str, float]] = []
            self.packets_received = 0
            if self.powered_off:
                self.mute = False  # powered back on
            self.powered_off = False
            self._params = _default_params()
            self._blocks = {}

    def disturb(self, w: np.ndarray) -> None:
        """Add ``w (6,)`` to the plant's state at once (eq. 18's disturbance: a gust, a push)."""
        with self._lock:
            self._airframe.x += np.asarray(w, dtype=float).reshape(6)

    def push(self, accel: np.ndarray, duration_s: float) -> None:
        """Apply an external acceleration ``accel (3,)`` m/s^2 (x, y, z) for ``duration_s`` s."""
        with self._lock:
            self._ext_accel = np.asarray(accel, dtype=float).reshape(3)
            self._ext_accel_until = self.now() + duration_s

    # --- what tests read ----------------------------------------------------------------
    def state(self) -> MockState:
        """A copy of the simulated drone's state."""
        with self._lock:
            return MockState(
                t=self.now(),
                x=self._airframe.x.copy(),
                attitude=self._airframe.attitude.copy(),
                watchdog=self._watchdog(self.now()),
                supervisor=self._supervisor.state,
                supervisor_info=self._supervisor.info,
                power=self._pm.state,
                thrust_applied=self._thrust_applied,
                motors_on=self._motors_on,
                vbat=self._measured_vbat(),
            )

    @property
    def first_setpoint(self) -> ReceivedSetpoint | None:
        """The first port-3 setpoint since the last reboot, or None."""
        with self._lock:
            return self.setpoints[0] if self.setpoints else None

    @property
    def takeoff_t(self) -> float | None:
        """Mock time of the first port-3 setpoint that spun the motors since the last reboot, or None."""
        return self._takeoff_t

    @property
    def supervisor_transitions(self) -> list[tuple[float, SupervisorState]]:
        """Every supervisor state entered since the last reboot, with its mock time."""
        with self._lock:
            return list(self._supervisor.transitions)

    def received(self) -> tuple[list[ReceivedSetpoint], list[DecodedCommand], list[ReceivedPose]]:
        """Copies of the setpoints, decoded commands and poses received so far."""
        with self._lock:
            return list(self.setpoints), list(self.decoded), list(self.poses)

    # --- commander, supervisor and localization ------------------------------------------
    def _handlers(self) -> dict[int, Callable[[int, bytes], None]]:
        return {
            PORT_COMMANDER: self._on_setpoint,
            PORT_COMMANDER_GENERIC: self._on_generic,
            PORT_LOCALIZATION: self._on_localization,
            PORT_SUPERVISOR: self._on_supervisor,
        }

    def _on_param_written(self, complete_name: str, value: float) -> None:
        self.param_writes.append((complete_name, value))
        if complete_name == "kalman.resetEstimation" and value:
            self._reset_estimate()

    def _on_setpoint(self, channel: int, payload: bytes) -> None:
        if channel != 0:
            return
        wire = WireSetpoint.unpack(payload[: struct.calcsize("<fffH")])
        t = self.now()
        thrust = self._commander.on_radio(t, wire)
        locked = self._commander.thrust_locked
        self.setpoints.append(ReceivedSetpoint(t, wire, thrust, locked, self._supervisor.state))
        if (
            self._takeoff_t is None
            and thrust >= self.curve.motor_off_below
            and self._supervisor.motors_allowed
        ):
            self._takeoff_t = t
        phi, theta = wire.attitude()
        if YawMode(int(self._param_by_name(PARAM_YAW_MODE).value)) is YawMode.ANGLE:
            psi = math.radians(wire.yaw)
        else:
            psi = self._psi
        T = self.curve.force_n(thrust, self._measured_vbat(), self._fitted) / self.settings.mass_kg
        self.decoded.append(DecodedCommand(t, T, phi, theta, psi))

    def _on_generic(self, channel: int, payload: bytes) -> None:
        t = self.now()
        if channel == 0 and payload[0] == GENERIC_TYPE_STOP:
            self._commander.on_stop(t)
            self.stop_times.append(t)
        elif channel == META_COMMAND_CHANNEL and payload[0] == META_NOTIFY_SETPOINT_STOP:
            self._commander.on_notify_stop()
            self.notify_stop_times.append(t)

    def _on_supervisor(self, channel: int, payload: bytes) -> None:
        """Port 9 from protocol 12 (firmware 2026.04 ``crtp_supervisor.c:106-128``): the bitfield."""
        if self.protocol_version < 12 or channel != SUPERVISOR_CH_INFO:
            return
        if payload[0] == SUPERVISOR_GET_STATE_BITFIELD:  # reply [0x80 | cmd, u16] (crtp_supervisor.c:205-213)
            info = struct.pack("<H", self._supervisor.info)
            self._send(PORT_SUPERVISOR, SUPERVISOR_CH_INFO, bytes([0x80 | payload[0]]) + info)

    def _on_localization(self, channel: int, payload: bytes) -> None:
        t = self.now()
        if channel == EXTPOS_CHANNEL:
            x, y, z = struct.unpack(EXTPOS_FORMAT, payload[:12])
            self.poses.append(ReceivedPose(t, (x, y, z), None))
            self._estimate_update((x, y, z), None)
        elif channel == EXTPOSE_CHANNEL and payload[0] == EXTPOSE_TYPE:
            _, x, y, z, qx, qy, qz, qw = struct.unpack(EXTPOSE_FORMAT, payload[:29])
            self.poses.append(ReceivedPose(t, (x, y, z), (qx, qy, qz, qw)))
            self._estimate_update((x, y, z), math.atan2(2 * (qw * qz + qx * qy), 1 - 2 * (qy * qy + qz * qz)))

    # --- onboard estimate ---------------------------------------------------------------
    def _estimate(self) -> tuple[np.ndarray, float]:
        return self._onboard.estimate(self._airframe.x[0::2], self._airframe.attitude[2])

    def _reset_estimate(self) -> None:
        """``kalman.resetEstimation`` (``estimator_kalman.c:228-231``) from ``kalman.initial*``."""
        initial = [self._param_by_name(f"kalman.initial{a}").value for a in "XYZ"]
        yaw0 = self._param_by_name("kalman.initialYaw").value
        self._onboard.reset(self._airframe.x[0::2], self._airframe.attitude[2], initial, yaw0)

    def _estimate_update(self, position: tuple[float, float, float], yaw: float | None) -> None:
        """A motion-capture pose: the estimate moves toward it (``locSrv`` noise as its std)."""
        error = np.asarray(position) - self._airframe.x[0::2]
        self._onboard.update_position(error, self._param_by_name(PARAM_EXTPOS_STD).value)
        if yaw is not None:
            yaw_error = yaw - self._airframe.attitude[2]
            self._onboard.update_yaw(yaw_error, self._param_by_name(PARAM_EXTQUAT_STD).value)

    # --- physics ------------------------------------------------------------------------
    def _measured_vbat(self) -> float:
        """``pm.vbat``: the rest voltage sagging linearly with the thrust the motors run on, V."""
        load = self._thrust_applied if self._motors_on else 0
        return self.vbat - self.settings.vbat_sag * load / MAX_THRUST_U16

    def _watchdog(self, t: float) -> Watchdog:
        age = self._commander.age(t)
        if age > WATCHDOG_SHUTDOWN_S:
            return Watchdog.TIMEOUT
        return Watchdog.WARNING if age > WATCHDOG_LEVEL_S else Watchdog.ACTIVE

    def _stop_cause(self) -> MotorStopCause:
        """Why the motors just stopped (checked in the order the firmware overrides the setpoint)."""
        if self.powered_off:
            return MotorStopCause.POWER_OFF
        if not self._supervisor.motors_allowed:
            if self._supervisor.conditions & Condition.EMERGENCY_STOP:
                return MotorStopCause.EMERGENCY_STOP
            if self._supervisor.state in (SupervisorState.EXCEPT_FREE_FALL, SupervisorState.LOCKED):
                return MotorStopCause.WATCHDOG
            return MotorStopCause.SUPERVISOR
        source = self._commander.setpoint.source
        last_radio = self.setpoints[-1].t if self.setpoints else -math.inf
        if source is Source.STOP or (self.stop_times and self.stop_times[-1] >= last_radio):
            return MotorStopCause.STOP_SETPOINT  # (a notify right after the stop lets the null setpoint in)
        if source is Source.HIGH_LEVEL:
            return MotorStopCause.NOTIFY_STOP
        return MotorStopCause.LOW_THRUST

    def _firmware_tasks(self, t: float) -> None:
        """The high-level commander (100 Hz), supervisor (25 Hz) and power management (10 Hz)."""
        while t >= self._next_hl:  # stabilizer.c:333-335
            self._commander.high_level_step(self._next_hl)
            self._next_hl += 1.0 / HIGH_LEVEL_RATE_HZ
        while t >= self._next_sup:  # stabilizer.c:340: supervisorUpdate, RATE_SUPERVISOR
            self._supervisor.emergency_stop = bool(self._param_by_name("stabilizer.stop").value)
            self._supervisor.update(self._next_sup, self._commander.age(self._next_sup), self._motors_on)
            self._next_sup += 1.0 / SUPERVISOR_RATE_HZ
        while t >= self._next_pm:  # pm_stm32f4.c:417
            if self._pm.update(self._next_pm, self._measured_vbat()) is PowerState.SHUTDOWN:
                self.powered_off = self.mute = True  # pm_stm32f4.c:165-168: system off
            self._next_pm += PM_PERIOD_S

    def _tick(self, dt: float) -> None:
        t = self.now()
        self._firmware_tasks(t)
        sp = self._commander.setpoint
        yaw_mode = YawMode(int(self._param_by_name(PARAM_YAW_MODE).value))
        # supervisor.c:466-469 (null setpoint), stabilizer.c:353-357 (motorsStop)
        if self.powered_off or not self._supervisor.motors_allowed:
            thrust, phi, theta = 0, 0.0, 0.0
        elif self._supervisor.levels_out:  # supervisor.c:454-464: level, yaw rate 0, thrust kept
            thrust, phi, theta = sp.thrust, 0.0, 0.0
        else:
            thrust = sp.thrust
            phi, theta = WireSetpoint(sp.roll_deg, sp.pitch_deg, sp.yaw, sp.thrust).attitude()
            if sp.source is Source.RADIO and yaw_mode is YawMode.ANGLE:
                self._psi = math.radians(sp.yaw)
            elif sp.source is Source.RADIO:  # rpyt.c:215: the legacy yaw rate, sign inverted
                self._psi -= math.radians(sp.yaw) * dt
        force = self.curve.force_n(thrust, self._measured_vbat(), self._fitted)
        self._thrust_applied = thrust
        motors_on = force > 0.0
        if self._motors_on and not motors_on:
            x = self._airframe.x
            self.motor_stops.append(MotorStop(t, float(x[4]), float(x[5]), self._stop_cause()))
            logger.debug("mock: motors stopped at %.3f s (%s)", t, self.motor_stops[-1].cause.value)
        self._motors_on = motors_on
        speed = self._airframe.step([force / self.settings.mass_kg, phi, theta], self._psi, dt)
        if t < self._ext_accel_until:
            self._airframe.x[1::2] += self._ext_accel * dt
        if speed is not None:
            self.touchdowns.append(Touchdown(t, speed))
