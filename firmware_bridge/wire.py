"""What a :class:`~flatmpc.command.Command` becomes on the Crazyflie's radio link (pure, no I/O).

The paper's input ``u = [T, phi, theta]`` (eq. 3) is a normalized thrust in m/s^2 and the roll and
pitch of eq. 2: with ``R = Rz(psi) Ry(theta) Rx(phi)``, ``h_psi(u) = T R e_z - g e_z``. At yaw 0,
``a_x = T cos(phi) sin(theta)``, ``a_y = -T sin(phi)``, ``a_z = T cos(phi) cos(theta) - g``: the
standard right-handed roll and pitch in a z-up frame. The Crazyflie takes
``send_setpoint(roll_deg, pitch_deg, yaw, thrust_u16)`` (cflib ``Commander``).

Every fact of the wire is a named constant here, with its source. Read from cflib 0.1.34
(``crazyflie/commander.py``, ``crazyflie/localization.py``, ``crtp/crtpstack.py``) and the
crazyflie-firmware sources of tags 2025.02 to 2025.12.1 (``crtp_commander_rpyt.c``, ``commander.h``,
``crtp_commander.c``, ``supervisor.c``, ``kalman_core.c``, ``motors.c``, ``platform_defaults_cf2.h``).
Nothing here was checked on a real drone: the signs and thrust constants are settings whose
defaults are these values; calibrate them (e.g. from the logged hover thrust) before flying.

Sign chain for pitch (the only axis with a twist), all in degrees:
  1. paper ``theta`` > 0 accelerates toward +x (eq. 2);
  2. cflib ``send_setpoint`` packs ``-pitch`` on the wire (``CFLIB_PITCH_WIRE_SIGN``);
  3. the firmware's attitude setpoint takes the wire value as is, and its attitude state uses the
     "legacy CF2 body coordinate system, where pitch is inverted" (``FIRMWARE_PITCH_SIGN``), so
     the right-handed pitch it flies is ``-wire = +cflib argument``.
Hence the default ``SignMap(roll=+1, pitch=+1)``: paper angles go to cflib's arguments unchanged.
The logged ``stabilizer.pitch`` is also the legacy (inverted) pitch.

Yaw: the paper holds the desired yaw angle at zero (Section IV). We set
``flightmode.stabModeYaw = 1`` (ANGLE), which makes the setpoint's yaw field an absolute angle in
degrees, and send 0. With the default RATE mode the field is a yaw rate (sign inverted by the
firmware) and a zero rate lets the heading drift. With ``send_extpose`` the Kalman estimator's yaw
is the motion-capture yaw, so yaw 0 is the mocap frame's x axis.
"""

from __future__ import annotations

import math
import struct
from dataclasses import dataclass
from enum import IntEnum, IntFlag, StrEnum

from flatmpc.command import Command
from flatmpc.errors import ConfigError

# --- CRTP ports and channels (cflib crtp/crtpstack.py CRTPPort) ------------------------------
PORT_PARAM = 0x02
PORT_COMMANDER = 0x03
PORT_MEM = 0x04
PORT_LOGGING = 0x05
PORT_LOCALIZATION = 0x06
PORT_COMMANDER_GENERIC = 0x07
PORT_SUPERVISOR = 0x09
PORT_PLATFORM = 0x0D
PORT_LINKCTRL = 0x0F

# --- Commander (cflib commander.py send_setpoint / send_stop_setpoint) -----------------------
SETPOINT_FORMAT = "<fffH"
"""Port 3 ch 0 payload: roll deg, pitch deg (negated by cflib), yaw deg or deg/s, thrust u16."""
CFLIB_PITCH_WIRE_SIGN = -1.0
"""cflib ``send_setpoint`` packs ``-pitch``: wire pitch = this * cflib pitch argument."""
GENERIC_TYPE_STOP = 0
"""``send_stop_setpoint``: port 7 ch 0, payload ``[0]``: motors off."""
META_COMMAND_CHANNEL = 1
META_NOTIFY_SETPOINT_STOP = 0
"""``send_notify_setpoint_stop``: port 7 ch 1, ``<BI`` (type 0, remain-valid ms, unused by the
firmware): relaxes the commander's priority (firmware ``crtp_commander.c:97-103``)."""

# --- Localization (cflib localization.py) ---------------------------------------------------
EXTPOS_CHANNEL = 0
EXTPOS_FORMAT = "<fff"
"""``send_extpos``: port 6 ch 0, x y z in m."""
EXTPOSE_CHANNEL = 1
EXTPOSE_TYPE = 8
EXTPOSE_FORMAT = "<Bfffffff"
"""``send_extpose``: port 6 ch 1, type 8, x y z (m), qx qy qz qw."""

# --- Firmware (crtp_commander_rpyt.c, commander.h, kalman_core.c) ---------------------------
MIN_THRUST_U16 = 1000
"""A thrust field below this is applied as 0 (``MIN_THRUST``, ``crtp_commander_rpyt.c:38, 135``)."""
MAX_THRUST_U16 = 60000
"""The thrust field is capped at this (``MAX_THRUST``, ``crtp_commander_rpyt.c:39, 138``)."""
FIRMWARE_PITCH_SIGN = -1.0
"""The firmware's attitude pitch (setpoint and ``stabilizer.pitch`` log) = this * right-handed."""
WATCHDOG_LEVEL_S = 0.5
"""``COMMANDER_WDT_TIMEOUT_STABILIZE`` (``supervisor.c:57``): no setpoint for this long while
flying -> roll = pitch = 0, yaw rate 0, thrust kept."""
WATCHDOG_SHUTDOWN_S = 2.0
"""``COMMANDER_WDT_TIMEOUT_SHUTDOWN`` (``supervisor.c:58``): no setpoint for this long while
flying (including 2 s after the motors stopped) -> motors off, "locked, reboot required"."""

# --- Parameters and log variables -----------------------------------------------------------
PARAM_ESTIMATOR = "stabilizer.estimator"
ESTIMATOR_KALMAN = 2
PARAM_YAW_MODE = "flightmode.stabModeYaw"
PARAM_EXTPOS_STD = "locSrv.extPosStdDev"
PARAM_EXTQUAT_STD = "locSrv.extQuatStdDev"
LOG_VBAT = "pm.vbat"
LOG_SUPERVISOR_INFO = "supervisor.info"
"""u16 bitfield of the supervisor's state (``supervisor.c:550``; bits: :class:`SupervisorInfo`)."""
LOG_ROLL = "stabilizer.roll"
LOG_PITCH = "stabilizer.pitch"
LOG_YAW = "stabilizer.yaw"


class YawMode(IntEnum):
    """Values of ``flightmode.stabModeYaw`` (firmware ``RPYType``)."""

    RATE = 0
    """Yaw field is a rate, deg/s, sign inverted by the firmware (firmware default)."""
    ANGLE = 1
    """Yaw field is an absolute yaw angle, deg."""


class SupervisorInfo(IntFlag):
    """Bits of ``supervisor.info`` (firmware ``supervisor.c:379-403``, documented at 538-548;
    cflib ``crazyflie/supervisor.py`` ``BIT_*``). Bits 8-10 (high-level commander) from 2025.09."""

    CAN_BE_ARMED = 1 << 0
    IS_ARMED = 1 << 1
    AUTO_ARM = 1 << 2
    CAN_FLY = 1 << 3
    IS_FLYING = 1 << 4
    IS_TUMBLED = 1 << 5
    IS_LOCKED = 1 << 6
    IS_CRASHED = 1 << 7
    HL_CONTROL_ACTIVE = 1 << 8
    HL_TRAJ_FINISHED = 1 << 9
    HL_CONTROL_DISABLED = 1 << 10


class Propellers(StrEnum):
    """The propeller setup the firmware's thrust curve was built for (its Kconfig choice)."""

    LEGACY = "legacy"
    """CF2.1 stock propellers (``CONFIG_CRAZYFLIE_LEGACY_PROPELLERS``; ``THRUST_BAT_COMPENSATION_TYPE 0``)."""
    PLUS = "2.1+"
    """Crazyflie 2.1+ propellers (``CONFIG_CRAZYFLIE_21_PLUS``; ``THRUST_BAT_COMPENSATION_TYPE 1``)."""
    UPGRADE = "thrust-upgrade"
    """The thrust upgrade kit (``CONFIG_CRAZYFLIE_THRUST_UPGRADE_KIT``; compensation type 2)."""


@dataclass(frozen=True)
class ThrustCurve:
    """How one firmware generation turns the u16 thrust field into force (battery compensated).

    From 2025.09 the firmware rescales the field to a force per motor, ``cmd / 65535 * THRUST_MAX``
    N, and returns motor ratio 0 below ``THRUST_MIN`` (``motors.c`` ``motorsCompensateBatteryVoltage``);
    the voltage it then applies comes from the inverse of the cubic fit ``f(V) = c0 + c1 V + c2 V^2
    + c3 V^3`` (N per motor, ``VMOTOR2THRUST0..3``), capped at the supply voltage. Up to 2025.02 the
    field is ``cmd / 65536 * 60`` grams of total thrust with no minimum.

    Attributes:
        thrust_max_n: force per motor at full command (65535), N; 0 for the 2025.02 grams rule.
        thrust_min_n: force per motor below which the motors are off, N.
        vmotor_to_thrust: ``(c0, c1, c2, c3)`` of the per-motor thrust fit, N (empty: 2025.02).
        source: where the constants are (tag, file, line).
    """

    thrust_max_n: float
    thrust_min_n: float
    vmotor_to_thrust: tuple[float, ...]
    source: str

    @property
    def newton_per_unit(self) -> float:
        """Total force (4 motors) per thrust unit, N."""
        if self.thrust_max_n == 0.0:
            return LEGACY_GRAMS_AT_FULL * 1e-3 * STANDARD_GRAVITY / 65536.0
        return 4.0 * self.thrust_max_n / 65535.0

    @property
    def motor_off_below(self) -> int:
        """Smallest thrust field that spins the motors (below it the firmware outputs 0)."""
        if self.thrust_max_n == 0.0:
            return MIN_THRUST_U16
        return max(MIN_THRUST_U16, math.ceil(self.thrust_min_n / self.thrust_max_n * 65535.0 - 1e-6))

    def motor_voltage(self, cmd: float) -> float:
        """The motor voltage the firmware asks for the field ``cmd`` (per motor), V; 0 below
        ``THRUST_MIN``: the closed-form inverse of the cubic fit (``motors.c`` 2025.12.1:165-183)."""
        thrust = cmd / 65535.0 * self.thrust_max_n
        if thrust < self.thrust_min_n:
            return 0.0
        c0, c1, c2, c3 = self.vmotor_to_thrust
        p = -c2 / (3 * c3)
        q = p**3 + (c2 * c1 - 3 * c3 * (c0 - thrust)) / (6 * c3 * c3)
        r = c1 / (3 * c3)
        qrp = math.sqrt(q * q + (r - p * p) ** 3)
        return math.cbrt(q + qrp) + math.cbrt(q - qrp) + p

    def thrust_at(self, volts: float) -> float:
        """Force of one motor at ``volts`` V by this curve's fit, N."""
        c0, c1, c2, c3 = self.vmotor_to_thrust
        return c0 + c1 * volts + c2 * volts**2 + c3 * volts**3

    def force_n(self, cmd: float, supply_v: float, fitted: ThrustCurve | None = None) -> float:
        """Total force, N, for the thrust field ``cmd`` at battery voltage ``supply_v`` V.

        The firmware turns ``cmd`` into a motor voltage through this curve's fit, capped at the
        supply (motor ratio 1); the motors then produce what the ``fitted`` propellers' fit gives
        at that voltage (default: the propellers the curve was built for, so the force is linear
        in ``cmd`` until the battery cannot supply the voltage).
        """
        if cmd < self.motor_off_below or supply_v < BAT_COMPENSATION_MIN_V:
            return 0.0
        if not self.vmotor_to_thrust:  # 2025.02: volts = -0.0006239 t^2 + 0.088 t (t grams, total)
            grams = cmd / 65536.0 * LEGACY_GRAMS_AT_FULL
            volts = -0.0006239 * grams**2 + 0.088 * grams
            if volts > supply_v:  # ratio capped at 1: solve the quadratic at the supply voltage
                disc = 0.088**2 - 4 * 0.0006239 * supply_v
                grams = (0.088 - math.sqrt(disc)) / (2 * 0.0006239) if disc >= 0 else 0.088 / (2 * 0.0006239)
            return grams * 1e-3 * STANDARD_GRAVITY
        volts = min(self.motor_voltage(cmd), supply_v)
        return 4.0 * max(0.0, (fitted or self).thrust_at(volts))


STANDARD_GRAVITY = 9.81
"""g used to turn the 2025.02 grams into newtons, m/s^2."""
LEGACY_GRAMS_AT_FULL = 60.0
"""2025.02 ``motors.c:196``: ``thrust = (iThrust / 65536.0f) * 60`` grams (total)."""
BAT_COMPENSATION_MIN_V = 2.0
"""``motors.c`` (2025.09: line 162, 2025.12.1: line 160): below 2 V the compensation outputs 0."""

# VMOTOR2THRUST0..3 (per motor, N), platform_defaults_cf2.h
_FIT_LEGACY = (-0.014830744918356092, 0.04724465241828281, -0.01847364358025878, 0.005960923942142)
_FIT_PLUS = (-0.02476537915958403, 0.06523793527519485, -0.026792504967750107, 0.006776789303971145)
_FIT_UPGRADE_2025_09 = (-0.03978221591250353, 0.10979738851226176, -0.05545304285403245, 0.016215002062640885)
_FIT_UPGRADE_2025_12_1 = (
    0.006728127583707208,
    0.01011557616217668,
    0.010263198062061085,
    0.0028358638322392503,
)
_SRC_09 = "crazyflie-firmware 2025.09 src/platform/interface/platform_defaults_cf2.h"
_SRC_121 = "crazyflie-firmware 2025.12.1 src/platform/interface/platform_defaults_cf2.h"


class FirmwareThrust(StrEnum):
    """The three firmware generations of the thrust field (value: the first tag of each).

    - ``V2025_02`` (up to 2025.02): the field is ``cmd / 65536 * 60`` grams of total thrust
      (``8.98e-6`` N per unit), no minimum besides ``MIN_THRUST_U16``; one curve (CF2.1 stock).
    - ``V2025_09`` (2025.09 to 2025.12): 0.1125 N per motor at 65535 (``6.87e-6`` N per unit),
      motors off below ``THRUST_MIN`` = 0.02 N, i.e. a field of about 11651; thrust upgrade kit
      0.1625 N / 0.03 N. Default propellers: legacy in 2025.09 (``src/modules/src/Kconfig:226-229``,
      ``THRUST_BAT_COMPENSATION_TYPE`` default 0), 2.1+ in 2025.12 (top-level ``Kconfig:99``).
    - ``V2025_12_1`` (2025.12.1 on, commit b6127943): 0.12 N per motor (``7.324e-6`` N per unit),
      motors off below about 7000; upgrade kit 0.18 N; default 2.1+ propellers.

    Read from the firmware sources of tags 2025.02, 2025.09, 2025.12 and 2025.12.1 (``motors.c``,
    ``platform_defaults_cf2.h``, ``Kconfig``); not checked on a real drone: calibrate with
    :meth:`ThrustMap.from_hover`.
    """

    V2025_02 = "2025.02"
    V2025_09 = "2025.09"
    V2025_12_1 = "2025.12.1"

    def curve(self, propellers: Propellers = Propellers.PLUS) -> ThrustCurve:
        """The generation's thrust curve for ``propellers`` (the firmware's Kconfig choice)."""
        if self is FirmwareThrust.V2025_02:  # one curve, CF2.1 stock (src/modules/src/Kconfig:208-215)
            return ThrustCurve(0.0, 0.0, (), "crazyflie-firmware 2025.02 src/drivers/src/motors.c:196")
        if self is FirmwareThrust.V2025_09:
            if propellers is Propellers.UPGRADE:  # 2025.09 platform_defaults_cf2.h:66-73
                return ThrustCurve(0.1625, 0.03, _FIT_UPGRADE_2025_09, f"{_SRC_09}:71-72")
            fit = _FIT_PLUS if propellers is Propellers.PLUS else _FIT_LEGACY  # lines 58-64, 74-80
            return ThrustCurve(0.1125, 0.02, fit, f"{_SRC_09}:63-64,79-80 (2025.12: 64-65,80-81)")
        if propellers is Propellers.UPGRADE:  # 2025.12.1 platform_defaults_cf2.h:71-78
            return ThrustCurve(0.18, 0.01922636758983749, _FIT_UPGRADE_2025_12_1, f"{_SRC_121}:76-77")
        fit = _FIT_PLUS if propellers is Propellers.PLUS else _FIT_LEGACY  # lines 63-70, 79-86
        return ThrustCurve(0.12, 0.012817578393224994, fit, f"{_SRC_121}:68-69,84-85")


CF_MASS_KG = 0.029
"""Firmware ``CF_MASS`` (27 g bare, about 30-34 g with markers: weigh the drone)."""
HOVER_MARGIN = 0.1
"""Pre-flight: the hover field must lie at least this fraction of the cap inside the motors' range."""


@dataclass(frozen=True)
class ThrustMap:
    """Normalized thrust ``T`` (m/s^2, eq. 3) <-> the u16 thrust field, ``F = m T = k cmd``.

    Attributes:
        mass_kg: vehicle mass with markers and battery, kg.
        newton_per_unit: total force per thrust unit ``k``, N (see :class:`FirmwareThrust`).
        motor_off_below: smallest field that spins the motors; below it the firmware outputs 0.
    """

    mass_kg: float = CF_MASS_KG
    newton_per_unit: float = FirmwareThrust.V2025_12_1.curve().newton_per_unit
    motor_off_below: int = FirmwareThrust.V2025_12_1.curve().motor_off_below

    def __post_init__(self) -> None:
        if not (self.mass_kg > 0 and math.isfinite(self.mass_kg)):
            raise ConfigError(f"ThrustMap.mass_kg must be a positive number, got {self.mass_kg}")
        if not (self.newton_per_unit > 0 and math.isfinite(self.newton_per_unit)):
            raise ConfigError(
                f"ThrustMap.newton_per_unit must be a positive number, got {self.newton_per_unit}"
            )
        if not MIN_THRUST_U16 <= self.motor_off_below < MAX_THRUST_U16:
            raise ConfigError(
                f"ThrustMap.motor_off_below must be in [{MIN_THRUST_U16}, {MAX_THRUST_U16}), "
                f"got {self.motor_off_below}"
            )

    @classmethod
    def for_firmware(
        cls,
        firmware: FirmwareThrust,
        mass_kg: float = CF_MASS_KG,
        propellers: Propellers = Propellers.PLUS,
    ) -> ThrustMap:
        """The default map of one firmware generation and propeller setup."""
        curve = firmware.curve(propellers)
        return cls(mass_kg, curve.newton_per_unit, curve.motor_off_below)

    @classmethod
    def from_hover(
        cls, hover_thrust: float, mass_kg: float, g: float = 9.81, motor_off_below: int | None = None
    ) -> ThrustMap:
        """Calibrate ``k`` from the thrust field that hovers (e.g. the logged mean while hovering).

        ``motor_off_below`` defaults to the newest generation's (7000).
        """
        if not 0 < hover_thrust <= MAX_THRUST_U16:
            raise ConfigError(f"hover thrust must be in (0, {MAX_THRUST_U16}], got {hover_thrust}")
        if motor_off_below is None:
            motor_off_below = FirmwareThrust.V2025_12_1.curve().motor_off_below
        return cls(mass_kg, mass_kg * g / hover_thrust, motor_off_below)

    def to_u16(self, T: float) -> int:
        """Thrust field for ``T`` m/s^2, clamped to ``[0, MAX_THRUST_U16]``.

        A result below ``motor_off_below`` is sent as is: the firmware outputs 0 (motors off),
        which is what a commanded ``T`` that small means anyway.
        """
        if not math.isfinite(T) or T <= 0.0:
            return 0
        return min(MAX_THRUST_U16, round(self.mass_kg * T / self.newton_per_unit))

    def to_accel(self, thrust_u16: int) -> float:
        """Normalized thrust, m/s^2, that the thrust field ``thrust_u16`` produces (linear map)."""
        return thrust_u16 * self.newton_per_unit / self.mass_kg

    @property
    def T_limit(self) -> float:
        """Largest normalized thrust the firmware will apply (at ``MAX_THRUST_U16``), m/s^2."""
        return self.to_accel(MAX_THRUST_U16)

    @property
    def T_off(self) -> float:
        """Normalized thrust below which the motors stop (at ``motor_off_below``), m/s^2."""
        return self.to_accel(self.motor_off_below)


def thrust_limit_problem(thrust_map: ThrustMap, T_max: float) -> str | None:
    """Why the firmware's cap (``MAX_THRUST_U16``) would clip the design's ``T_max`` m/s^2, or None."""
    if thrust_map.T_limit >= T_max:
        return None
    return (
        f"thrust limit {thrust_map.T_limit:.2f} m/s^2 (field capped at {MAX_THRUST_U16}) is below "
        f"the design's T_max = {T_max:.2f} m/s^2: commands would be clipped"
    )


def hover_problem(thrust_map: ThrustMap, g: float = 9.81, margin: float = HOVER_MARGIN) -> str | None:
    """Why the hover field is out of range (motors off below it, capped above it), or None.

    In range: ``motor_off_below + margin * cap <= hover <= (1 - margin) * cap``.
    """
    hover = thrust_map.mass_kg * g / thrust_map.newton_per_unit
    low = thrust_map.motor_off_below + margin * MAX_THRUST_U16
    high = (1.0 - margin) * MAX_THRUST_U16
    if hover > high:
        return f"hover thrust {hover:.0f} is above {high:.0f} ({1 - margin:.0%} of the cap {MAX_THRUST_U16})"
    if hover < low:
        return (
            f"hover thrust {hover:.0f} is below {low:.0f} (motors off below {thrust_map.motor_off_below}, "
            f"plus {margin:.0%} of the cap)"
        )
    return None


@dataclass(frozen=True)
class SignMap:
    """Paper angle -> cflib ``send_setpoint`` argument: ``arg_deg = sign * degrees(angle)``.

    The defaults follow the module's sign chain; flip one only after a bench test shows it.
    """

    roll: float = 1.0
    pitch: float = 1.0

    def __post_init__(self) -> None:
        for name in ("roll", "pitch"):
            if getattr(self, name) not in (1.0, -1.0):
                raise ConfigError(f"SignMap.{name} must be +1 or -1, got {getattr(self, name)}")


@dataclass(frozen=True)
class Setpoint:
    """The four arguments of cflib ``Commander.send_setpoint``.

    Attributes:
        roll_deg: roll angle, deg.
        pitch_deg: pitch angle, deg, as cflib takes it (cflib negates it on the wire).
        yaw: yaw angle (deg, ``YawMode.ANGLE``) or yaw rate (deg/s, ``YawMode.RATE``).
        thrust: thrust field, 0..``MAX_THRUST_U16``.
    """

    roll_deg: float
    pitch_deg: float
    yaw: float
    thrust: int


ZERO_SETPOINT = Setpoint(0.0, 0.0, 0.0, 0)
"""Unlocks the thrust (the firmware ignores thrust until a zero-thrust setpoint) and idles."""


def encode(command: Command, thrust_map: ThrustMap, signs: SignMap = SignMap()) -> Setpoint:
    """The setpoint for ``command``, yaw held at 0 (an angle in ANGLE mode, a rate in RATE mode)."""
    return Setpoint(
        roll_deg=signs.roll * math.degrees(command.phi),
        pitch_deg=signs.pitch * math.degrees(command.theta),
        yaw=0.0,
        thrust=thrust_map.to_u16(command.T),
    )


@dataclass(frozen=True)
class WireSetpoint:
    """A port-3 setpoint as the firmware reads it (``CommanderCrtpLegacyValues``)."""

    roll_deg: float
    pitch_deg: float
    yaw: float
    thrust: int

    @classmethod
    def unpack(cls, payload: bytes) -> WireSetpoint:
        """Decode the ``SETPOINT_FORMAT`` payload; raises ``struct.error`` if it is malformed."""
        roll, pitch, yaw, thrust = struct.unpack(SETPOINT_FORMAT, payload)
        return cls(roll, pitch, yaw, thrust)

    def attitude(self) -> tuple[float, float]:
        """The right-handed ``(phi, theta)`` (rad, eq. 2) the firmware flies for this setpoint."""
        return math.radians(self.roll_deg), FIRMWARE_PITCH_SIGN * math.radians(self.pitch_deg)


def applied_thrust(raw: int, locked: bool) -> int:
    """The thrust the firmware applies for a raw field: 0 if locked or below the minimum, capped."""
    if locked or raw < MIN_THRUST_U16:
        return 0
    return min(raw, MAX_THRUST_U16)


def log_attitude(roll_deg: float, pitch_deg: float, yaw_deg: float) -> tuple[float, float, float]:
    """``stabilizer.roll/pitch/yaw`` (deg, legacy pitch) -> paper ``(phi, theta, psi)``, rad."""
    return (
        math.radians(roll_deg),
        FIRMWARE_PITCH_SIGN * math.radians(pitch_deg),
        math.radians(yaw_deg),
    )
