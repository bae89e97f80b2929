"""The stream statistics a flight reports are those of its flight (from the first setpoint with
thrust), not of the zero setpoints streamed on the ground during the pre-flight checks."""

from __future__ import annotations

import time

from firmware_bridge.radio import CrazyflieLink, RadioConfig
from firmware_bridge.wire import ZERO_SETPOINT, Setpoint

from .test_radio_unit import TM, FakeCrazyflie

GROUND_PAUSE_S = 0.15  # a pause of the ground stream (the pre-flight's garbage collection, say)
FLIGHT_PERIOD_S = 0.01


def _link() -> CrazyflieLink:
    link = CrazyflieLink("fake://0", RadioConfig(thrust_map=TM))
    link._cf = FakeCrazyflie()  # type: ignore[assignment]
    return link


def _ground_stream_with_a_pause(link: CrazyflieLink) -> None:
    link._send(ZERO_SETPOINT)
    time.sleep(GROUND_PAUSE_S)
    link._send(ZERO_SETPOINT)


def test_the_gaps_and_rate_are_the_flights_and_every_setpoint_is_counted() -> None:
    link = _link()
    _ground_stream_with_a_pause(link)
    t0 = time.monotonic()
    for _ in range(10):
        link._send(Setpoint(0.0, 0.0, 0.0, 9000))
        time.sleep(FLIGHT_PERIOD_S)
    flown = time.monotonic() - t0
    stats = link.stats()
    assert stats.sent == 12
    assert stats.max_gap_ms < 1e3 * GROUND_PAUSE_S * 0.7  # the ground pause is not in it
    assert stats.rate_hz >= 9 / flown  # 9 intervals in at most the time the loop took


def test_a_stream_that_never_had_thrust_reports_all_of_it() -> None:
    link = _link()
    _ground_stream_with_a_pause(link)
    stats = link.stats()
    assert stats.sent == 2 and stats.max_gap_ms >= 1e3 * GROUND_PAUSE_S
