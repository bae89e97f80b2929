"""Wire encoding: thrust map, the pitch sign chain, firmware limits (firmware_bridge.wire)."""

from __future__ import annotations

import math
import struct

import numpy as np
import pytest
from cflib.crazyflie.commander import Commander
from hypothesis import given
from hypothesis import strategies as st

from firmware_bridge import wire
from firmware_bridge.wire import (
    MAX_THRUST_U16,
    MIN_THRUST_U16,
    SETPOINT_FORMAT,
    ZERO_SETPOINT,
    FirmwareThrust,
    Propellers,
    SignMap,
    ThrustMap,
    WireSetpoint,
    YawMode,
    applied_thrust,
    encode,
    hover_problem,
    log_attitude,
    thrust_limit_problem,
)
from flatmpc.command import Command

G = 9.81


class _Capture:
    """Stands in for cflib's Crazyflie: records the packets cflib's own Commander builds."""

    def __init__(self) -> None:
        self.packets: list[tuple[int, int, bytes]] = []

    def send_packet(self, pk: object) -> None:
        self.packets.append((pk.port, pk.channel, bytes(pk.data)))  # type: ignore[attr-defined]


def _on_the_wire(command: Command, thrust_map: ThrustMap) -> tuple[int, int, bytes]:
    sp = encode(command, thrust_map)
    cf = _Capture()
    Commander(cf).send_setpoint(sp.roll_deg, sp.pitch_deg, sp.yaw, sp.thrust)
    return cf.packets[-1]


def _rot_x(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])


def _rot_y(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])


# Hand-computed from the firmware sources (not from the code under test):
# 2025.02 motors.c:196: thrust grams = cmd / 65536 * 60 (total);
# 2025.09 platform_defaults_cf2.h:63-64, 79-80: THRUST_MAX 0.1125 N, THRUST_MIN 0.02 N per motor;
# 2025.12.1 platform_defaults_cf2.h:68-69, 84-85: THRUST_MAX 0.12 N, THRUST_MIN 0.012817578393224994 N;
# motors.c (2025.09: 167-171, 2025.12.1: 165-169): force = cmd / 65535 * THRUST_MAX, 0 below THRUST_MIN.
@pytest.mark.parametrize(
    ("firmware", "props", "n_per_unit", "off_below"),
    [
        (FirmwareThrust.V2025_02, Propellers.LEGACY, 60e-3 * G / 65536, 1000),
        (
            FirmwareThrust.V2025_09,
            Propellers.LEGACY,
            4 * 0.1125 / 65535,
            11651,
        ),  # 0.02/0.1125*65535 = 11650.7
        (FirmwareThrust.V2025_09, Propellers.PLUS, 4 * 0.1125 / 65535, 11651),
        (FirmwareThrust.V2025_09, Propellers.UPGRADE, 4 * 0.1625 / 65535, 12099),  # 0.03/0.1625*65535
        (FirmwareThrust.V2025_12_1, Propellers.PLUS, 7.3243e-6, 7000),
        (FirmwareThrust.V2025_12_1, Propellers.LEGACY, 4 * 0.12 / 65535, 7000),
        (FirmwareThrust.V2025_12_1, Propellers.UPGRADE, 4 * 0.18 / 65535, 7000),
    ],
)
def test_thrust_generations_match_the_firmware_constants(
    firmware: FirmwareThrust, props: Propellers, n_per_unit: float, off_below: int
) -> None:
    curve = firmware.curve(props)
    assert curve.newton_per_unit == pytest.approx(n_per_unit, rel=1e-4)
    assert curve.motor_off_below == off_below
    tm = ThrustMap.for_firmware(firmware, mass_kg=0.032, propellers=props)
    assert tm.to_accel(40000) == pytest.approx(40000 * n_per_unit / 0.032, rel=1e-4)
    # the firmware outputs 0 below the threshold, the linear force at and above it (full battery)
    assert curve.force_n(off_below - 1, 4.2) == 0.0
    assert curve.force_n(40000, 4.2) == pytest.approx(40000 * n_per_unit, rel=1e-4)


def test_default_map_is_the_newest_generation() -> None:
    assert ThrustMap().newton_per_unit == pytest.approx(4 * 0.12 / 65535)
    assert ThrustMap().motor_off_below == 7000
    assert FirmwareThrust("2025.09") is FirmwareThrust.V2025_09


def test_compensated_force_saturates_when_the_battery_cannot_supply_it() -> None:
    # 2.1+ fit (platform_defaults_cf2.h:64-67, 2025.12.1) at 2.9 V, per motor:
    c = (-0.02476537915958403, 0.06523793527519485, -0.026792504967750107, 0.006776789303971145)
    at_low = c[0] + c[1] * 2.9 + c[2] * 2.9**2 + c[3] * 2.9**3  # 0.1044 N < 60000 / 65535 * 0.12
    curve = FirmwareThrust.V2025_12_1.curve(Propellers.PLUS)
    assert curve.force_n(60000, 2.9) == pytest.approx(4 * at_low)
    assert curve.force_n(60000, 4.0) == pytest.approx(4 * 60000 / 65535 * 0.12)
    assert curve.force_n(60000, 1.9) == 0.0  # motors.c: below 2 V the compensation outputs 0


def test_thrust_limit_and_hover_checks() -> None:
    # README example: --mass 0.032 --hover-thrust 41800 -> limit 60000/41800*9.81 = 14.08 < 14.22
    tm = ThrustMap.from_hover(41800, mass_kg=0.032)
    assert tm.T_limit == pytest.approx(60000 / 41800 * G)
    problem = thrust_limit_problem(tm, 14.2245)
    assert problem is not None and "14.08" in problem and "14.22" in problem
    assert thrust_limit_problem(ThrustMap(mass_kg=0.029), 14.2245) is None  # 0.12 N: 15.15 m/s^2
    assert hover_problem(ThrustMap(mass_kg=0.029)) is None  # hover 38843
    too_heavy = hover_problem(ThrustMap.for_firmware(FirmwareThrust.V2025_09, mass_kg=0.06))
    assert too_heavy is not None and "above" in too_heavy  # hover 85700 > cap
    assert hover_problem(ThrustMap(mass_kg=10.0)) is not None
    too_light = hover_problem(ThrustMap(mass_kg=0.005))  # hover 6697: motors off below 7000
    assert too_light is not None and "below" in too_light
    assert ThrustMap().T_off == pytest.approx(7000 * 4 * 0.12 / 65535 / 0.029)


@given(st.floats(min_value=0.5, max_value=14.0), st.floats(min_value=0.025, max_value=0.040))
def test_thrust_round_trip_within_one_unit(T: float, mass: float) -> None:
    tm = ThrustMap(mass_kg=mass)
    u = tm.to_u16(T)
    if u < MAX_THRUST_U16:
        assert abs(tm.to_accel(u) - T) <= 0.5 * tm.newton_per_unit / mass + 1e-12


def test_hover_thrust_is_weight_over_force_per_unit() -> None:
    tm = ThrustMap(mass_kg=0.030)
    assert tm.to_u16(G) == round(0.030 * G / (4 * 0.12 / 65535))


def test_calibration_from_hover_thrust_hovers_at_that_field() -> None:
    tm = ThrustMap.from_hover(42000, mass_kg=0.033)
    assert tm.to_u16(G) == 42000
    assert tm.newton_per_unit == pytest.approx(0.033 * G / 42000)
    with pytest.raises(ValueError):
        ThrustMap.from_hover(0, mass_kg=0.03)


def test_thrust_is_clamped_to_firmware_limits() -> None:
    tm = ThrustMap()
    assert tm.to_u16(1e6) == MAX_THRUST_U16
    assert tm.to_u16(-1.0) == 0
    assert tm.to_u16(float("nan")) == 0
    assert tm.T_limit == pytest.approx(MAX_THRUST_U16 * tm.newton_per_unit / tm.mass_kg)


def test_firmware_thrust_rule() -> None:
    assert applied_thrust(MIN_THRUST_U16 - 1, locked=False) == 0
    assert applied_thrust(MIN_THRUST_U16, locked=False) == MIN_THRUST_U16
    assert applied_thrust(65535, locked=False) == MAX_THRUST_U16
    assert applied_thrust(30000, locked=True) == 0


@pytest.mark.parametrize(
    "bad", [{"mass_kg": 0.0}, {"mass_kg": -1.0}, {"newton_per_unit": 0.0}, {"mass_kg": float("nan")}]
)
def test_thrust_map_rejects_bad_settings(bad: dict[str, float]) -> None:
    with pytest.raises(ValueError):
        ThrustMap(**bad)


def test_sign_map_rejects_non_unit_signs() -> None:
    with pytest.raises(ValueError):
        SignMap(pitch=0.5)


def test_cflib_negates_pitch_on_the_wire() -> None:
    port, channel, payload = _on_the_wire(Command(T=G, phi=0.1, theta=0.05), ThrustMap())
    roll, pitch, yaw, thrust = struct.unpack(SETPOINT_FORMAT, payload)
    assert (port, channel) == (3, 0)
    assert roll == pytest.approx(math.degrees(0.1), rel=1e-6)
    assert pitch == pytest.approx(-math.degrees(0.05), rel=1e-6)
    assert yaw == 0.0
    assert thrust == ThrustMap().to_u16(G)


@given(
    st.floats(min_value=-0.17, max_value=0.17),
    st.floats(min_value=-0.17, max_value=0.17),
    st.floats(min_value=5.0, max_value=14.0),
)
def test_firmware_flies_the_paper_acceleration(phi: float, theta: float, T: float) -> None:
    """Wire -> firmware (legacy pitch inverted) -> thrust direction == eq. 2 at yaw 0."""
    _, _, payload = _on_the_wire(Command(T=T, phi=phi, theta=theta), ThrustMap())
    roll_w, pitch_w, _, _ = struct.unpack(SETPOINT_FORMAT, payload)
    # firmware: setpoint.attitude.pitch = wire pitch, in the legacy frame where pitch is inverted
    roll_rh, pitch_rh = math.radians(roll_w), -math.radians(pitch_w)
    direction = _rot_y(pitch_rh) @ _rot_x(roll_rh) @ np.array([0.0, 0.0, 1.0])
    paper = np.array([math.cos(phi) * math.sin(theta), -math.sin(phi), math.cos(phi) * math.cos(theta)])
    np.testing.assert_allclose(direction, paper, atol=1e-6)
    # the mock's inverse agrees
    np.testing.assert_allclose(WireSetpoint.unpack(payload).attitude(), (phi, theta), atol=1e-6)


def test_positive_cflib_pitch_accelerates_forward_positive_roll_to_the_right() -> None:
    _, _, payload = _on_the_wire(Command(T=G, phi=0.0, theta=0.1), ThrustMap())
    _, theta = WireSetpoint.unpack(payload).attitude()
    assert G * math.sin(theta) > 0  # +x
    _, _, payload = _on_the_wire(Command(T=G, phi=0.1, theta=0.0), ThrustMap())
    phi, _ = WireSetpoint.unpack(payload).attitude()
    assert -G * math.sin(phi) < 0  # -y


def test_log_attitude_undoes_the_legacy_pitch() -> None:
    # kalman_core: pitch = asin(-2 (q1 q3 - q0 q2)); logged pitch = -pitch (legacy)
    theta = 0.2
    q0, q2 = math.cos(theta / 2), math.sin(theta / 2)
    pitch_rh = math.asin(-2 * (0.0 - q0 * q2))
    logged = -math.degrees(pitch_rh)
    phi, th, psi = log_attitude(3.0, logged, -10.0)
    assert th == pytest.approx(theta)
    assert phi == pytest.approx(math.radians(3.0))
    assert psi == pytest.approx(math.radians(-10.0))


def test_wire_setpoint_rejects_short_payload() -> None:
    with pytest.raises(struct.error):
        WireSetpoint.unpack(b"\x00" * 5)


def _real_root(coeffs: tuple[float, ...], target: float) -> float:
    """The positive real V with c0 + c1 V + c2 V^2 + c3 V^3 = target (numpy, not the code under test)."""
    c0, c1, c2, c3 = coeffs
    roots = np.roots([c3, c2, c1, c0 - target])
    return float(min(r.real for r in roots if abs(r.imag) < 1e-9 and r.real > 0))


LEGACY_FIT = (-0.014830744918356092, 0.04724465241828281, -0.01847364358025878, 0.005960923942142)
PLUS_FIT = (-0.02476537915958403, 0.06523793527519485, -0.026792504967750107, 0.006776789303971145)


def test_firmware_cubic_inversion_and_the_propeller_mismatch() -> None:
    """2025.09 (platform_defaults_cf2.h:58-64, 74-80): a firmware built for legacy propellers asks
    the voltage of the legacy fit; 2.1+ propellers at that voltage give the 2.1+ fit's force."""
    legacy = FirmwareThrust.V2025_09.curve(Propellers.LEGACY)
    plus = FirmwareThrust.V2025_09.curve(Propellers.PLUS)
    cmd = 40000
    per_motor = cmd / 65535 * 0.1125
    volts = _real_root(LEGACY_FIT, per_motor)
    assert legacy.motor_voltage(cmd) == pytest.approx(volts, rel=1e-6)
    assert legacy.force_n(cmd, 4.2) == pytest.approx(4 * per_motor, rel=1e-6)
    c0, c1, c2, c3 = PLUS_FIT
    mismatch = 4 * (c0 + c1 * volts + c2 * volts**2 + c3 * volts**3)
    assert legacy.force_n(cmd, 4.2, fitted=plus) == pytest.approx(mismatch, rel=1e-6)
    assert 0.93 < mismatch / (4 * per_motor) < 0.97  # about 4 % short at this field


# --- the wire against the firmware's and cflib's own numbers, stated here from their sources ----
# crazyflie-firmware 2025.12.1, src/modules/interface/crtp.h:43-51 (CRTPPort); the supervisor port
# 0x09 from cflib 0.1.34 cflib/crtp/crtpstack.py:50 (firmware crtp.h at 2026.08, line 50).
FIRMWARE_PORTS = {
    "PORT_PARAM": 0x02,  # CRTP_PORT_PARAM
    "PORT_COMMANDER": 0x03,  # CRTP_PORT_SETPOINT
    "PORT_MEM": 0x04,  # CRTP_PORT_MEM
    "PORT_LOGGING": 0x05,  # CRTP_PORT_LOG
    "PORT_LOCALIZATION": 0x06,  # CRTP_PORT_LOCALIZATION
    "PORT_COMMANDER_GENERIC": 0x07,  # CRTP_PORT_SETPOINT_GENERIC
    "PORT_SUPERVISOR": 0x09,  # CRTP_PORT_SUPERVISOR
    "PORT_PLATFORM": 0x0D,  # CRTP_PORT_PLATFORM
    "PORT_LINKCTRL": 0x0F,  # CRTP_PORT_LINK
}


@pytest.mark.parametrize(("name", "port"), sorted(FIRMWARE_PORTS.items()))
def test_crtp_ports_are_the_firmwares(name: str, port: int) -> None:
    assert getattr(wire, name) == port


def test_channels_types_and_limits_are_the_firmwares() -> None:
    # crtp_commander.c:53-54 (SET_SETPOINT_CHANNEL 0, META_COMMAND_CHANNEL 1), :83 (metaNotifySetpointsStop 0)
    assert (wire.META_COMMAND_CHANNEL, wire.META_NOTIFY_SETPOINT_STOP) == (1, 0)
    # crtp_commander_generic.c:66 (stopType 0)
    assert wire.GENERIC_TYPE_STOP == 0
    # crtp_localization_service.c:65-66 (EXT_POSITION 0, GENERIC_TYPE 1);
    # crtp_localization_service.h:66 (EXT_POSE 8)
    assert (wire.EXTPOS_CHANNEL, wire.EXTPOSE_CHANNEL, wire.EXTPOSE_TYPE) == (0, 1, 8)
    # crtp_commander_rpyt.c:38-39 (MIN_THRUST 1000, MAX_THRUST 60000)
    assert (MIN_THRUST_U16, MAX_THRUST_U16) == (1000, 60000)
    # supervisor.c:57-58: COMMANDER_WDT_TIMEOUT_STABILIZE M2T(500), _SHUTDOWN M2T(2000)
    assert (wire.WATCHDOG_LEVEL_S, wire.WATCHDOG_SHUTDOWN_S) == (0.5, 2.0)
    # crtp_commander_rpyt.c:44-50: packed struct CommanderCrtpLegacyValues
    # {float roll, pitch, yaw; uint16_t thrust}
    assert struct.calcsize(SETPOINT_FORMAT) == 4 + 4 + 4 + 2 and SETPOINT_FORMAT.startswith("<")


def test_yaw_modes_are_the_firmwares() -> None:
    # crtp_commander_rpyt.c:57-58: typedef enum { RATE = 0, ANGLE = 1 } RPYType; :274 param stabModeYaw
    assert (int(YawMode.RATE), int(YawMode.ANGLE)) == (0, 1)
    assert wire.PARAM_YAW_MODE == "flightmode.stabModeYaw"


def _packed(roll: float, pitch: float, yaw: float, thrust: int) -> bytes:
    """Port 3 channel 0 by hand: cflib commander.py:96 ``struct.pack('<fffH', roll, -pitch, yaw, thrust)``."""
    return struct.pack("<fffH", roll, -pitch, yaw, thrust)


@pytest.mark.parametrize(
    ("signs", "roll_deg", "pitch_deg"),
    [
        (SignMap(), 5.0, -2.5),
        (SignMap(roll=-1.0), -5.0, -2.5),
        (SignMap(pitch=-1.0), 5.0, 2.5),
        (SignMap(roll=-1.0, pitch=-1.0), -5.0, 2.5),
    ],
)
def test_encoded_setpoint_bytes_with_every_sign(signs: SignMap, roll_deg: float, pitch_deg: float) -> None:
    # 30000 units at 2^-16 N each, 0.5 kg: T = 30000 * 2^-16 / 0.5 m/s^2
    tm = ThrustMap(mass_kg=0.5, newton_per_unit=2.0**-16, motor_off_below=1000)
    command = Command(T=30000 * 2.0**-16 / 0.5, phi=math.radians(5.0), theta=math.radians(-2.5))
    sp = encode(command, tm, signs)
    assert (sp.roll_deg, sp.pitch_deg, sp.yaw, sp.thrust) == pytest.approx((roll_deg, pitch_deg, 0.0, 30000))
    assert isinstance(sp.thrust, int)
    cf = _Capture()
    Commander(cf).send_setpoint(sp.roll_deg, sp.pitch_deg, sp.yaw, sp.thrust)
    port, channel, payload = cf.packets[-1]
    assert (port, channel) == (0x03, 0)
    assert payload == _packed(roll_deg, pitch_deg, 0.0, 30000)


def test_encode_defaults_to_the_unit_signs() -> None:
    tm = ThrustMap()
    command = Command(T=G, phi=0.125, theta=-0.25)
    assert encode(command, tm) == encode(command, tm, SignMap(1.0, 1.0))
    assert encode(command, tm).roll_deg == pytest.approx(math.degrees(0.125))
    assert encode(command, tm).pitch_deg == pytest.approx(math.degrees(-0.25))


def test_the_zero_setpoint_is_all_zero_on_the_wire() -> None:
    """The unlock (crtp_commander_rpyt.c:128-129: a zero thrust clears thrustLocked) must also be level."""
    z = ZERO_SETPOINT
    assert (z.roll_deg, z.pitch_deg, z.yaw, z.thrust) == (0.0, 0.0, 0.0, 0)
    cf = _Capture()
    Commander(cf).send_setpoint(z.roll_deg, z.pitch_deg, z.yaw, z.thrust)
    assert cf.packets[-1] == (0x03, 0, _packed(0.0, 0.0, 0.0, 0))
    assert struct.unpack("<fffH", cf.packets[-1][2]) == (0.0, 0.0, 0.0, 0)  # -0.0 == 0.0 for the firmware


def test_wire_setpoint_unpacks_hand_packed_bytes() -> None:
    payload = struct.pack("<fffH", 1.5, -2.25, 0.0, 45678)
    w = WireSetpoint.unpack(payload)
    assert (w.roll_deg, w.pitch_deg, w.yaw, w.thrust) == (1.5, -2.25, 0.0, 45678)
    phi, theta = w.attitude()
    assert phi == math.radians(1.5) and theta == math.radians(2.25)  # legacy pitch inverted
    with pytest.raises(struct.error):
        WireSetpoint.unpack(payload + b"\x00")


@pytest.mark.parametrize("sign", [0.0, 0.5, 2.0, -0.5, float("nan")])
def test_sign_map_accepts_only_plus_or_minus_one(sign: float) -> None:
    with pytest.raises(ValueError, match="roll"):
        SignMap(roll=sign)
    with pytest.raises(ValueError, match="pitch"):
        SignMap(pitch=sign)


def test_sign_map_accepts_minus_one_on_each_axis() -> None:
    assert SignMap(roll=-1.0, pitch=-1.0) == SignMap(-1.0, -1.0)
    assert (SignMap().roll, SignMap().pitch) == (1.0, 1.0)


@pytest.mark.parametrize(
    "bad",
    [
        {"newton_per_unit": -7.3e-6},
        {"newton_per_unit": float("inf")},
        {"newton_per_unit": float("nan")},
        {"mass_kg": float("inf")},
        {"motor_off_below": MIN_THRUST_U16 - 1},
        {"motor_off_below": MAX_THRUST_U16},
    ],
)
def test_thrust_map_rejects_settings_past_their_edges(bad: dict[str, float]) -> None:
    with pytest.raises(ValueError, match="ThrustMap"):
        ThrustMap(**bad)  # type: ignore[arg-type]


@pytest.mark.parametrize(
    "edge", [{"motor_off_below": MIN_THRUST_U16}, {"motor_off_below": MAX_THRUST_U16 - 1}]
)
def test_thrust_map_accepts_its_edges(edge: dict[str, int]) -> None:
    ThrustMap(**edge)  # type: ignore[arg-type]


def test_to_u16_at_its_edges() -> None:
    tm = ThrustMap(mass_kg=1.0, newton_per_unit=1.0, motor_off_below=1000)  # field = T
    assert tm.to_u16(0.0) == 0
    assert tm.to_u16(-0.0) == 0
    assert tm.to_u16(float("inf")) == 0
    assert tm.to_u16(0.4) == 0 and tm.to_u16(0.6) == 1  # rounded, not truncated
    assert tm.to_u16(123.5) == 124 and tm.to_u16(1234.4) == 1234
    assert tm.to_u16(60000.0) == 60000 and tm.to_u16(60000.6) == 60000
    assert tm.to_accel(500) == 500.0
    assert tm.T_limit == 60000.0 and tm.T_off == 1000.0


def test_from_hover_at_its_edges() -> None:
    tm = ThrustMap.from_hover(60000, mass_kg=0.5, g=2.0)
    assert tm.newton_per_unit == 0.5 * 2.0 / 60000 and tm.mass_kg == 0.5
    assert tm.motor_off_below == 7000  # the newest generation's, stated: 0.012817578393224994 / 0.12 * 65535
    assert ThrustMap.from_hover(30000, 0.03, motor_off_below=1234).motor_off_below == 1234
    assert ThrustMap.from_hover(30000, 0.03).newton_per_unit == pytest.approx(0.03 * 9.81 / 30000)
    for bad in (60001, -1):
        with pytest.raises(ValueError, match="hover thrust"):
            ThrustMap.from_hover(bad, mass_kg=0.03)


def test_for_firmware_defaults_to_the_bare_mass_and_2_1_plus_propellers() -> None:
    tm = ThrustMap.for_firmware(FirmwareThrust.V2025_09)
    assert tm.mass_kg == 0.029  # firmware CF_MASS
    assert tm.newton_per_unit == pytest.approx(4 * 0.1125 / 65535) and tm.motor_off_below == 11651
    assert FirmwareThrust.V2025_09.curve().vmotor_to_thrust == PLUS_FIT
    assert FirmwareThrust.V2025_12_1.curve().vmotor_to_thrust == PLUS_FIT
    assert FirmwareThrust.V2025_12_1.curve(Propellers.LEGACY).vmotor_to_thrust == LEGACY_FIT


@pytest.mark.parametrize(("T_max", "ok"), [(60000.0, True), (59999.5, True), (60000.5, False)])
def test_thrust_limit_at_its_edge(T_max: float, ok: bool) -> None:
    tm = ThrustMap(mass_kg=1.0, newton_per_unit=1.0, motor_off_below=1000)  # T_limit = 60000
    problem = thrust_limit_problem(tm, T_max)
    assert (problem is None) is ok
    if not ok:
        assert problem == (
            "thrust limit 60000.00 m/s^2 (field capped at 60000) is below the design's "
            "T_max = 60000.50 m/s^2: commands would be clipped"
        )


@pytest.mark.parametrize(
    ("hover", "where"),
    [(8999.0, "below"), (9000.0, None), (30000.0, None), (54000.0, None), (54001.0, "above")],
)
def test_hover_window_at_its_edges(hover: float, where: str | None) -> None:
    # window: motor_off_below + 0.1 * 60000 = 9000 .. 0.9 * 60000 = 54000 (g = 1, k = 2^-20)
    tm = ThrustMap(mass_kg=hover * 2.0**-20, newton_per_unit=2.0**-20, motor_off_below=3000)
    problem = hover_problem(tm, g=1.0)
    if where is None:
        assert problem is None
    else:
        assert problem is not None and where in problem
    assert hover_problem(ThrustMap(mass_kg=0.029), margin=0.0) is None


def test_hover_problem_messages() -> None:
    high = ThrustMap(mass_kg=56000 * 2.0**-20, newton_per_unit=2.0**-20, motor_off_below=3000)
    assert hover_problem(high, g=1.0) == "hover thrust 56000 is above 54000 (90% of the cap 60000)"
    low = ThrustMap(mass_kg=5000 * 2.0**-20, newton_per_unit=2.0**-20, motor_off_below=3000)
    assert hover_problem(low, g=1.0) == (
        "hover thrust 5000 is below 9000 (motors off below 3000, plus 10% of the cap)"
    )
    # margin 0.25: 3000 + 15000 = 18000 .. 45000
    assert hover_problem(low, g=1.0, margin=0.25) == (
        "hover thrust 5000 is below 18000 (motors off below 3000, plus 25% of the cap)"
    )
    assert hover_problem(ThrustMap(mass_kg=0.029), g=9.81) is None  # default g: hover 38843
    assert hover_problem(ThrustMap(mass_kg=0.045)) is not None  # hover 60270 at g = 9.81


def test_applied_thrust_at_the_cap() -> None:
    assert applied_thrust(MAX_THRUST_U16, locked=False) == MAX_THRUST_U16
    assert applied_thrust(MAX_THRUST_U16 + 1, locked=False) == MAX_THRUST_U16
    assert applied_thrust(MIN_THRUST_U16 + 1, locked=False) == MIN_THRUST_U16 + 1
    assert applied_thrust(MIN_THRUST_U16, locked=True) == 0


def test_log_attitude_keeps_roll_and_yaw_signs() -> None:
    assert log_attitude(-30.0, 45.0, 90.0) == (math.radians(-30.0), -math.radians(45.0), math.radians(90.0))


def test_motor_off_threshold_is_never_under_the_commanders_minimum() -> None:
    # a curve whose THRUST_MIN is tiny: the rpyt commander's MIN_THRUST 1000 still applies
    tiny = wire.ThrustCurve(0.12, 1e-6, PLUS_FIT, "test")
    assert tiny.motor_off_below == 1000
    # ceil, not round: 0.02 / 0.1125 * 65535 = 11650.67 -> 11651; an exact quotient is not bumped
    exact = wire.ThrustCurve(0.125, 0.125 * 12000 / 65535, PLUS_FIT, "test")
    assert exact.motor_off_below == 12000
    assert FirmwareThrust.V2025_02.curve().motor_off_below == 1000


@pytest.mark.parametrize("cmd", [7000, 30000, 60000])
def test_motor_voltage_inverts_the_cubic_fit(cmd: int) -> None:
    curve = FirmwareThrust.V2025_12_1.curve(Propellers.PLUS)
    volts = _real_root(PLUS_FIT, cmd / 65535 * 0.12)
    assert curve.motor_voltage(cmd) == pytest.approx(volts, rel=1e-9)
    c0, c1, c2, c3 = PLUS_FIT
    assert curve.thrust_at(volts) == pytest.approx(c0 + c1 * volts + c2 * volts**2 + c3 * volts**3, rel=1e-12)
    assert curve.motor_voltage(6999) == 0.0  # 6999 / 65535 * 0.12 N < THRUST_MIN 0.012817578393224994 N


def test_force_at_the_motor_and_battery_edges() -> None:
    curve = FirmwareThrust.V2025_12_1.curve(Propellers.PLUS)
    assert curve.force_n(7000, 4.2) == pytest.approx(4 * 7000 / 65535 * 0.12, rel=1e-9)
    assert curve.force_n(6999, 4.2) == 0.0
    assert curve.force_n(30000, 2.0) > 0.0  # motors.c: compensation outputs 0 only under 2 V
    assert curve.force_n(30000, 2.0 - 1e-9) == 0.0
    # at the supply voltage the fit's force: never negative
    upgrade = FirmwareThrust.V2025_12_1.curve(Propellers.UPGRADE)
    assert upgrade.force_n(60000, 2.0) == pytest.approx(4 * upgrade.thrust_at(2.0))


def test_legacy_force_is_grams_and_saturates_at_the_supply() -> None:
    """2025.02 motors.c:196-201: grams = cmd / 65536 * 60; volts = -0.0006239 g^2 + 0.088 g."""
    legacy = FirmwareThrust.V2025_02.curve()
    grams = 40000 / 65536 * 60
    assert legacy.force_n(40000, 4.2) == pytest.approx(grams * 1e-3 * 9.81, rel=1e-12)
    assert legacy.force_n(999, 4.2) == 0.0 and legacy.force_n(1000, 4.2) > 0.0
    # 60000 asks -0.0006239 * 54.93^2 + 0.088 * 54.93 = 2.95 V: at 2.5 V the grams that 2.5 V gives
    roots = np.roots([-0.0006239, 0.088, -2.5])
    at_supply = float(min(r.real for r in roots if r.real > 0))
    assert legacy.force_n(60000, 2.5) == pytest.approx(at_supply * 1e-3 * 9.81, rel=1e-9)
    assert legacy.force_n(60000, 3.0) == pytest.approx(60000 / 65536 * 60 * 1e-3 * 9.81, rel=1e-12)
    assert legacy.newton_per_unit == 60 * 1e-3 * 9.81 / 65536


def test_the_legacy_curve_and_small_hover_fields() -> None:
    legacy = FirmwareThrust.V2025_02.curve()
    assert (legacy.thrust_max_n, legacy.thrust_min_n, legacy.vmotor_to_thrust) == (0.0, 0.0, ())
    assert legacy.source == "crazyflie-firmware 2025.02 src/drivers/src/motors.c:196"
    assert ThrustMap.from_hover(1, mass_kg=1e-6).newton_per_unit == pytest.approx(1e-6 * 9.81)
    with pytest.raises(ValueError, match="hover thrust"):
        ThrustMap.from_hover(0, mass_kg=0.03)


def test_hover_problem_defaults_to_earth_gravity_and_a_tenth_margin() -> None:
    # hover 50000 at g = 9.81 (inside 0.9 * 60000 = 54000); at a g 10 % larger (55000) it is over
    tm = ThrustMap(mass_kg=50000 * 2.0**-20 / 9.81, newton_per_unit=2.0**-20, motor_off_below=1000)
    assert hover_problem(tm) is None and hover_problem(tm, g=9.81 * 1.1) is not None
    # hover 55000: over 54000 with the default margin, inside with margin 0.05 (57000)
    over = ThrustMap(mass_kg=55000 * 2.0**-20, newton_per_unit=2.0**-20, motor_off_below=1000)
    assert hover_problem(over, g=1.0) is not None and hover_problem(over, g=1.0, margin=0.05) is None


# The firmware's own numbers, copied here from its sources (bitcraze/crazyflie-firmware
# src/platform/interface/platform_defaults_cf2.h): THRUST_MAX, THRUST_MIN (N per motor) and
# VMOTOR2THRUST0..3 of each propeller setup. Up to 2025.12 (``CONFIG_THRUST_BAT_COMPENSATION_TYPE``
# 0 legacy, 1 2.1+, 2 upgrade kit): 0.1125 / 0.02 (legacy and 2.1+), 0.1625 / 0.03 (upgrade kit).
# From 2025.12.1 (``CONFIG_CRAZYFLIE_21_PLUS`` / ``_THRUST_UPGRADE_KIT`` / ``_LEGACY_PROPELLERS``):
# 0.12 / 0.012817578393224994 (2.1+ and legacy), 0.18 / 0.01922636758983749 (upgrade kit).
FW_LEGACY = (-0.014830744918356092, 0.04724465241828281, -0.01847364358025878, 0.005960923942142)
FW_PLUS = (-0.02476537915958403, 0.06523793527519485, -0.026792504967750107, 0.006776789303971145)
FW_UPGRADE_09 = (-0.03978221591250353, 0.10979738851226176, -0.05545304285403245, 0.016215002062640885)
FW_UPGRADE_121 = (0.006728127583707208, 0.01011557616217668, 0.010263198062061085, 0.0028358638322392503)


@pytest.mark.parametrize(
    ("firmware", "props", "thrust_max", "thrust_min", "fit"),
    [
        (FirmwareThrust.V2025_09, Propellers.LEGACY, 0.1125, 0.02, FW_LEGACY),
        (FirmwareThrust.V2025_09, Propellers.PLUS, 0.1125, 0.02, FW_PLUS),
        (FirmwareThrust.V2025_09, Propellers.UPGRADE, 0.1625, 0.03, FW_UPGRADE_09),
        (FirmwareThrust.V2025_12_1, Propellers.LEGACY, 0.12, 0.012817578393224994, FW_LEGACY),
        (FirmwareThrust.V2025_12_1, Propellers.PLUS, 0.12, 0.012817578393224994, FW_PLUS),
        (FirmwareThrust.V2025_12_1, Propellers.UPGRADE, 0.18, 0.01922636758983749, FW_UPGRADE_121),
    ],
)
def test_each_curve_is_the_firmwares_and_says_where_it_is(
    firmware: FirmwareThrust, props: Propellers, thrust_max: float, thrust_min: float, fit: tuple
) -> None:
    curve = firmware.curve(props)
    assert (curve.thrust_max_n, curve.thrust_min_n, curve.vmotor_to_thrust) == (thrust_max, thrust_min, fit)
    # the source: the tag and file the constants were read from, then their line numbers
    prefix = f"crazyflie-firmware {firmware.value} src/platform/interface/platform_defaults_cf2.h:"
    assert curve.source.startswith(prefix) and curve.source[len(prefix)].isdigit()
