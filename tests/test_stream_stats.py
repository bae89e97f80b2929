"""The stream statistics a flight reports are those of its flight (from the first setpoint with
thrust), not of the zero setpoints streamed on the ground during the pre-flight checks."""

from __future__ import annotations

import math
import time
import warnings

import pytest

from firmware_bridge import radio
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


class _Clock:
    """A ``time`` module whose ``monotonic()`` reads the value the test set."""

    def __init__(self) -> None:
        self.now = 0.0

    def monotonic(self) -> float:
        return self.now


def test_the_flights_intervals_by_hand(monkeypatch: pytest.MonkeyPatch) -> None:
    """Ground setpoints at 0 and 0.5 s, then thrust at 1.00, 1.01, 1.03, 1.06 s: intervals 10, 20, 30 ms."""
    clock = _Clock()
    monkeypatch.setattr(radio, "time", clock)
    link = _link()
    for t, thrust in ((0.0, 0), (0.5, 0), (1.0, 9000), (1.01, 9000), (1.03, 0), (1.06, 9000)):
        clock.now = t
        link._send(Setpoint(0.0, 0.0, 0.0, thrust))  # a zero after the first thrust still counts
    link._latencies = [0.001, 0.004, 0.002, 0.003]  # s: median 2.5 ms; p99 at rank 2.97 of 0..3
    stats = link.stats()
    assert stats.sent == 6
    assert stats.rate_hz == pytest.approx(3 / 0.06)
    assert stats.period_ms_mean == pytest.approx(20.0)
    assert stats.jitter_ms == pytest.approx(math.sqrt((10.0**2 + 0.0 + 10.0**2) / 3))  # population std
    assert stats.max_gap_ms == pytest.approx(30.0)
    assert stats.latency_ms_median == pytest.approx(2.5)
    assert stats.latency_ms_p99 == pytest.approx(3.0 + 0.97 * (4.0 - 3.0))  # linear between ranks 2, 3


def test_a_single_setpoint_has_no_interval_and_no_latency_yet(monkeypatch: pytest.MonkeyPatch) -> None:
    clock = _Clock()
    monkeypatch.setattr(radio, "time", clock)
    link = _link()
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no numpy warning about empty samples
        empty = link.stats()
    assert (empty.sent, empty.rate_hz, empty.max_gap_ms) == (0, 0.0, 0.0)
    assert empty.period_ms_mean == 0.0 and empty.jitter_ms == 0.0
    assert math.isnan(empty.latency_ms_median) and math.isnan(empty.latency_ms_p99)
    clock.now = 3.0
    link._send(Setpoint(0.0, 0.0, 0.0, 9000))
    one = link.stats()
    assert (one.sent, one.rate_hz, one.period_ms_mean, one.jitter_ms, one.max_gap_ms) == (1, 0, 0, 0, 0)
    same = _link()
    for _ in range(2):
        same._send(Setpoint(0.0, 0.0, 0.0, 9000))  # at the same instant: no duration, no rate
    assert same.stats().rate_hz == 0.0 and same.stats().sent == 2
    clock.now = 3.5
    link._send(Setpoint(0.0, 0.0, 0.0, 9000))  # two setpoints: one interval of 0.5 s
    assert link.stats().rate_hz == pytest.approx(2.0) and link.stats().max_gap_ms == pytest.approx(500.0)
    link._latencies = [0.007]
    assert link.stats().latency_ms_median == pytest.approx(7.0)
    assert link.stats().latency_ms_p99 == pytest.approx(7.0)
