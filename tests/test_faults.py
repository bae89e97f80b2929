"""Fault drill specifications and the disturbance draws (firmware_bridge.sim.faults)."""

from __future__ import annotations

import time

import numpy as np
import pytest
from cflib.crazyflie import Crazyflie
from cflib.crazyflie.syncCrazyflie import SyncCrazyflie

from firmware_bridge.radio import init_drivers_once
from firmware_bridge.sim.faults import (
    LOW_BATTERY_REST_V,
    Disturbance,
    Fault,
    FaultDrill,
    FaultError,
    FaultKind,
    draw_disturbance,
    parse_disturbance,
    parse_fault,
)
from firmware_bridge.sim.mock_crazyflie import MockCrazyflie, MockSettings
from firmware_bridge.sim.mock_qtm import MockQtmServer
from flatmpc.errors import FlatmpcError


@pytest.mark.parametrize(
    ("text", "fault"),
    [
        ("mocap-loss@6", Fault(FaultKind.MOCAP_LOSS, 6.0, None)),
        ("stall@6:3", Fault(FaultKind.STALL, 6.0, 3.0)),
        ("radio-loss@2.5:0.4", Fault(FaultKind.RADIO_LOSS, 2.5, 0.4)),
        ("low-battery@0", Fault(FaultKind.LOW_BATTERY, 0.0, None)),
        ("sigint@4", Fault(FaultKind.SIGINT, 4.0, None)),
        ("fence@3", Fault(FaultKind.FENCE, 3.0, None)),
    ],
)
def test_parse_fault(text: str, fault: Fault) -> None:
    assert parse_fault(text) == fault
    assert parse_fault(str(fault)) == fault  # round trip


@pytest.mark.parametrize(
    ("text", "says"),
    [
        ("mocap-loss", "KIND@SECONDS"),
        ("wind@3", "unknown kind 'wind'"),
        ("stall@6", "needs a duration"),
        ("stall@x:3", "must be numbers"),
        ("sigint@-1", ">= 0"),
        ("radio-loss@1:0", "> 0"),
        ("mocap-loss@nan", ">= 0"),
    ],
)
def test_bad_fault_text_is_one_line_user_error(text: str, says: str) -> None:
    with pytest.raises(FaultError) as info:
        parse_fault(text)
    assert isinstance(info.value, FlatmpcError) and isinstance(info.value, ValueError)
    assert says in str(info.value) and "\n" not in str(info.value)


def test_disturbance_draws_stay_in_the_box_and_vertex_hits_corners() -> None:
    w_max = np.array([0.02, 0.01, 0.02, 0.01, 0.03, 0.0])
    rng = np.random.default_rng(0)
    uniform = np.array([draw_disturbance(Disturbance.UNIFORM, w_max, rng) for _ in range(2000)])
    assert np.all(np.abs(uniform) <= w_max)
    assert np.all(uniform.std(axis=0) == pytest.approx(w_max / np.sqrt(3), rel=0.1))  # U(-a, a)
    vertex = np.array([draw_disturbance(Disturbance.VERTEX, w_max, rng) for _ in range(200)])
    assert np.allclose(np.abs(vertex), w_max)
    assert {1.0, -1.0} <= set(np.sign(vertex[:, 0]))
    assert not draw_disturbance(Disturbance.NONE, w_max, rng).any()
    assert parse_disturbance("vertex") is Disturbance.VERTEX
    with pytest.raises(FaultError, match="unknown"):
        parse_disturbance("gusty")


def test_drill_plays_each_fault_at_its_time_after_take_off() -> None:
    """The drill's clock starts at the first setpoint that spins the motors; faults start and end
    on it; whatever is still under way ends with the drill."""
    init_drivers_once()
    faults = [parse_fault(f) for f in ("mocap-loss@0.3:0.3", "low-battery@0.4", "radio-loss@0.9")]
    with MockCrazyflie(MockSettings()) as mock:
        qtm = MockQtmServer({"cf": lambda: (np.zeros(3), np.zeros(3))})
        scf = SyncCrazyflie(mock.uri, cf=Crazyflie())
        scf.open_link()
        try:
            drill = FaultDrill(
                mock, qtm, "cf", faults, disturbance=Disturbance.VERTEX, w_max=[0.01] * 6, ts=0.1
            )
            with drill:
                scf.cf.commander.send_setpoint(0, 0, 0, 0)
                time.sleep(0.2)  # nothing before the take-off
                assert mock.takeoff_t is None and qtm.is_visible("cf")
                end = time.monotonic() + 1.2
                while time.monotonic() < end:
                    scf.cf.commander.send_setpoint(0, 0, 0, 30000)
                    t = mock.now() - (mock.takeoff_t or mock.now())
                    if 0.35 < t < 0.55:
                        assert not qtm.is_visible("cf")
                    if 0.65 < t < 0.85:
                        assert qtm.is_visible("cf") and mock.vbat == LOW_BATTERY_REST_V
                    time.sleep(0.01)
                assert mock.mute
                assert mock.takeoff_t is not None
            # one w every ts from the take-off, at the corners of W
            times = np.array([t for t, _ in drill.disturbances]) - mock.takeoff_t
            assert 11 <= len(times) <= 13 and times[0] < 0.01
            assert np.allclose(np.diff(times), 0.1, atol=0.02)
            assert all(np.allclose(np.abs(w), 0.01) for _, w in drill.disturbances)
            assert not mock.mute and mock.vbat == mock.settings.vbat  # ended with the drill
        finally:
            mock.mute = False
            scf.close_link()
