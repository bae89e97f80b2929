"""The setpoint stream and its watchdog (firmware_bridge.radio), without a drone.

cflib's own ``Commander`` packs the packets into a capture in place of cflib's ``Crazyflie``; the
link's stream thread runs in real time (tens of ms per test). Expected bytes are packed here by
hand from cflib 0.1.34 ``crazyflie/commander.py`` (``send_setpoint`` line 96: ``<fffH`` with
``-pitch``; ``send_stop_setpoint`` line 117: ``<B`` type 0 on port 7 channel 0;
``send_notify_setpoint_stop`` lines 104-108: ``<BI`` type 0 on port 7 channel 1).
"""

from __future__ import annotations

import logging
import math
import struct
import threading
import time
from typing import Any

import pytest
from cflib.crazyflie.commander import Commander

from firmware_bridge.radio import CrazyflieLink, DescentPlan, RadioError
from firmware_bridge.wire import Setpoint, ThrustMap
from flatmpc.command import Command

STOP = (0x07, 0, struct.pack("<B", 0))
NOTIFY_STOP = (0x07, 1, struct.pack("<BI", 0, 0))
TM = ThrustMap(mass_kg=1.0, newton_per_unit=1e-3, motor_off_below=1000)  # field = 1000 T
PERIOD = 0.01  # the default 100 Hz


def _setpoint_packet(roll: float, pitch: float, yaw: float, thrust: int) -> tuple[int, int, bytes]:
    return (0x03, 0, struct.pack("<fffH", roll, -pitch, yaw, thrust))


class FakeCrazyflie:
    """cflib's Crazyflie as the commander uses it: ``send_packet`` and ``link``."""

    def __init__(self) -> None:
        self.link = self
        self.commander = Commander(self)
        self.packets: list[tuple[float, int, int, bytes]] = []
        self.fail: str | None = None

    def send_packet(self, pk: Any) -> None:
        if self.fail is not None:
            raise OSError(self.fail)
        self.packets.append((time.monotonic(), pk.port, pk.channel, bytes(pk.data)))

    def after(self, t: float) -> list[tuple[int, int, bytes]]:
        return [(port, ch, data) for when, port, ch, data in list(self.packets) if when >= t]


@pytest.fixture
def streaming() -> Any:
    from firmware_bridge.radio import RadioConfig

    link = CrazyflieLink("fake://0", RadioConfig(thrust_map=TM))
    cf = FakeCrazyflie()
    link._cf = cf  # type: ignore[assignment]
    link._start_stream()
    yield link, cf
    link.stop_motors()


def _plan(*segments: tuple[float, int]) -> DescentPlan:
    return DescentPlan(tuple((until, Setpoint(0.0, 0.0, 0.0, thrust)) for until, thrust in segments))


def _wait(event: threading.Event, timeout: float = 3.0) -> None:
    assert event.wait(timeout), "the stream did not finish its plan"


def test_descent_plan_segments_are_half_open() -> None:
    plan = _plan((0.25, 9000), (0.5, 8000))
    assert plan.at(0.0).thrust == 9000  # type: ignore[union-attr]
    assert plan.at(0.25).thrust == 8000  # type: ignore[union-attr]
    assert plan.at(0.5) is None and plan.at(2.0) is None


def test_the_stream_holds_the_latest_command(streaming: Any) -> None:
    link, cf = streaming
    sp = link.set_command(Command(T=9.5, phi=0.0, theta=0.0))
    assert sp == Setpoint(0.0, 0.0, 0.0, 9500)
    t0 = link.last_sent_at
    time.sleep(0.1)
    held = cf.after(t0)
    assert len(held) >= 2 and set(held) == {_setpoint_packet(0.0, 0.0, 0.0, 9500)}
    assert link.streaming and not link.descending_open_loop and link.plan_reason is None


def test_the_stream_waits_for_each_period(streaming: Any) -> None:
    """Held for 0.2 s at 100 Hz: about 20 setpoints, never a burst (a loaded machine sends fewer)."""
    link, cf = streaming
    link.set_command(Command(T=9.5, phi=0.0, theta=0.0))
    t0 = link.last_sent_at
    time.sleep(0.2)
    held = cf.after(t0)
    assert 1 <= len(held) <= 1 + 0.25 / PERIOD


def test_the_watchdog_flies_the_plan_then_stops(streaming: Any) -> None:
    link, cf = streaming
    calls: list[float] = []

    def fallback() -> DescentPlan:
        calls.append(time.monotonic())
        return _plan((0.3, 9000), (0.6, 8000))  # long enough for a late stream tick

    link.set_watchdog(0.1, fallback)
    link.set_command(Command(T=9.5, phi=0.0, theta=0.0))
    t_cmd = link.last_sent_at
    _wait(link.plan_done)
    start = link.plan_started_at
    assert link.plan_reason == "watchdog" and len(calls) == 1
    assert t_cmd + 0.1 < start <= t_cmd + 0.1 + 3 * PERIOD + 0.5  # generous: a loaded machine
    assert link.descending_open_loop and not link.streaming
    sent = cf.after(start)
    down, hold = _setpoint_packet(0.0, 0.0, 0.0, 9000), _setpoint_packet(0.0, 0.0, 0.0, 8000)
    assert sent[0] == down and hold in sent
    cut = sent.index(STOP)
    assert set(sent[:cut]) == {down, hold}
    assert sent[:cut].index(hold) == sum(p == down for p in sent[:cut])  # down first, then hold
    assert sent[cut:] == [STOP, STOP, STOP, NOTIFY_STOP]
    assert link.motors_stopped_at is not None and link.motors_stopped_at >= start + 0.6
    with pytest.raises(RadioError, match="not streaming"):
        link.set_command(Command(T=9.5, phi=0.0, theta=0.0))


def test_fresh_commands_keep_the_watchdog_off(streaming: Any) -> None:
    link, _ = streaming
    link.set_watchdog(0.5, lambda: _plan((0.05, 9000)))
    for _ in range(8):
        link.set_command(Command(T=9.5, phi=0.0, theta=0.0))
        time.sleep(0.02)
    assert not link.descending_open_loop and link.plan_started_at is None and link.streaming


def test_no_watchdog_while_the_held_thrust_is_zero(streaming: Any) -> None:
    link, cf = streaming
    link.set_watchdog(0.03, lambda: _plan((0.05, 9000)))
    assert link.set_command(Command(T=0.0, phi=0.0, theta=0.0)) == Setpoint(0.0, 0.0, 0.0, 0)
    time.sleep(0.15)
    assert not link.descending_open_loop and link.streaming
    assert _setpoint_packet(0.0, 0.0, 0.0, 9000) not in cf.after(0.0)


def test_no_watchdog_until_it_is_armed(streaming: Any) -> None:
    link, _ = streaming
    link.set_command(Command(T=9.5, phi=0.0, theta=0.0))
    time.sleep(0.15)
    assert not link.descending_open_loop and link.streaming


def test_a_requested_descent_keeps_its_plan_and_refuses_commands(streaming: Any) -> None:
    link, cf = streaming
    link.set_command(Command(T=9.5, phi=0.0, theta=0.0))
    first = _plan((0.3, 7000))
    t_req = time.monotonic()
    link.descend_open_loop(first)
    link.descend_open_loop(_plan((5.0, 12000)))  # a second request does not replace it
    assert link.descending_open_loop and link.plan_reason == "requested"
    assert link.set_command(Command(T=12.0, phi=0.0, theta=0.0)) is None
    _wait(link.plan_done)
    assert t_req <= link.plan_started_at <= t_req + 0.5
    sent = cf.after(link.plan_started_at)
    cut = sent.index(STOP)
    assert cut >= 2 and set(sent[:cut]) == {_setpoint_packet(0.0, 0.0, 0.0, 7000)}
    assert sent[cut:] == [STOP, STOP, STOP, NOTIFY_STOP]
    assert 0.3 <= link.motors_stopped_at - link.plan_started_at <= 0.3 + 0.5


def test_a_failed_send_stops_the_stream_with_the_reason(streaming: Any) -> None:
    link, cf = streaming
    link.set_command(Command(T=9.5, phi=0.0, theta=0.0))
    cf.fail = "radio unplugged"
    deadline = time.monotonic() + 2.0
    while link.streaming and time.monotonic() < deadline:
        time.sleep(0.005)
    assert not link.streaming and link.error == "send failed: radio unplugged"
    with pytest.raises(RadioError, match="not streaming: send failed: radio unplugged"):
        link.set_command(Command(T=9.5, phi=0.0, theta=0.0))


def test_stop_motors_sends_the_stop_once(streaming: Any) -> None:
    link, cf = streaming
    link.set_command(Command(T=9.5, phi=0.0, theta=0.0))
    link.stop_motors()
    link.stop_motors()
    tail = [(p, ch, d) for _, p, ch, d in cf.packets if p == 0x07]
    assert tail == [STOP, STOP, STOP, NOTIFY_STOP]
    n = len(cf.packets)
    time.sleep(0.05)
    assert len(cf.packets) == n  # the stream is over


# --- the stream's bookkeeping, its thread, its logs ------------------------------------------------
def test_each_send_schedules_the_next_one_period_later_and_notes_a_thrust(streaming: Any) -> None:
    link, _ = streaming
    link._send(Setpoint(0.0, 0.0, 0.0, 0))
    sent = link._send_times[-1]  # a monotonic time of hours: (t + 0.01) - t rounds by ~ulp(t)
    assert link._next_due - sent == pytest.approx(PERIOD, abs=4 * math.ulp(sent))
    assert link._flew is False  # a zero thrust is not flying
    link._send(Setpoint(0.0, 0.0, 0.0, 1))
    assert link._flew is True
    link._send(Setpoint(0.0, 0.0, 0.0, 0))
    assert link._flew is True  # once flown, flown


def test_the_stream_runs_on_a_named_daemon_thread(streaming: Any) -> None:
    link, _ = streaming
    assert link._thread.name == "setpoint-stream" and link._thread.daemon is True


def test_the_latency_of_a_command_is_its_own_send(streaming: Any) -> None:
    link, _ = streaming
    for _ in range(3):
        link.set_command(Command(T=9.5, phi=0.0, theta=0.0))
        time.sleep(0.03)  # the stream sends in between
    assert len(link._latencies) == 3 and all(0.0 <= lat < 0.02 for lat in link._latencies)


def test_the_watchdog_counts_from_its_arming_and_logs_the_wait(
    streaming: Any, caplog: pytest.LogCaptureFixture
) -> None:
    link, _ = streaming
    link.set_command(Command(T=9.5, phi=0.0, theta=0.0))
    time.sleep(0.05)
    with caplog.at_level(logging.ERROR, logger="firmware_bridge.radio"):
        link.set_watchdog(0.1, lambda: _plan((0.05, 9000)))  # no command after arming
        armed = link._fresh_at
        _wait(link.plan_done)
    assert link.plan_reason == "watchdog" and link.plan_started_at > armed + 0.1
    said = [r.getMessage() for r in caplog.records if "fresh" in r.getMessage()]
    assert said == [f"no fresh command for {(link.plan_started_at - armed) * 1e3:.0f} ms: open-loop descent"]


def test_the_watchdog_log_gives_the_commands_age_in_ms(
    streaming: Any, caplog: pytest.LogCaptureFixture
) -> None:
    """A command 5 s old (backdated, not waited for) is logged as 5000-odd ms: 1 s is 1000 ms."""
    link, _ = streaming
    link.set_command(Command(T=9.5, phi=0.0, theta=0.0))
    with caplog.at_level(logging.ERROR, logger="firmware_bridge.radio"):
        link.set_watchdog(1.0, lambda: _plan((0.02, 9000)))
        with link._lock:
            link._fresh_at -= 5.0
            fresh_at = link._fresh_at
        _wait(link.plan_done)
    said = [r.getMessage() for r in caplog.records if "fresh" in r.getMessage()]
    age_ms = (link.plan_started_at - fresh_at) * 1000.0
    assert 5000.0 <= age_ms < 5500.0
    assert said == [f"no fresh command for {age_ms:.0f} ms: open-loop descent"]


def test_the_watchdog_watches_the_smallest_thrust_too(streaming: Any) -> None:
    """A field of 1 (sent as is; the firmware outputs 0 under ``motor_off_below``) is a held thrust."""
    link, _ = streaming
    link.set_watchdog(0.05, lambda: _plan((0.05, 9000)))
    assert link.set_command(Command(T=0.001, phi=0.0, theta=0.0)) == Setpoint(0.0, 0.0, 0.0, 1)
    _wait(link.plan_done)
    assert link.plan_reason == "watchdog"


def test_a_failed_send_is_logged_and_stops_streaming(
    streaming: Any, caplog: pytest.LogCaptureFixture
) -> None:
    link, cf = streaming
    with caplog.at_level(logging.ERROR, logger="firmware_bridge.radio"):
        cf.fail = "radio unplugged"
        deadline = time.monotonic() + 2.0
        while link.streaming and time.monotonic() < deadline:
            time.sleep(0.005)
    assert link.streaming is False
    assert "setpoint stream stopped: radio unplugged" in [r.getMessage() for r in caplog.records]


def test_a_stopped_link_refuses_commands_in_one_line(streaming: Any) -> None:
    link, _ = streaming
    link.stop_motors()
    assert link.streaming is False and not link._thread.is_alive()  # the stream thread is joined
    with pytest.raises(RadioError) as info:
        link.set_command(Command(T=9.5, phi=0.0, theta=0.0))
    assert str(info.value) == "the link to fake://0 is not streaming"


def test_a_link_never_opened_stops_quietly() -> None:
    link = CrazyflieLink("fake://2")
    link.stop_motors()
    assert link.motors_stopped_at is not None and link.streaming is False


def test_a_stop_that_cannot_be_sent_is_logged(streaming: Any, caplog: pytest.LogCaptureFixture) -> None:
    link, cf = streaming
    cf.fail = "radio unplugged"
    with caplog.at_level(logging.ERROR, logger="firmware_bridge.radio"):
        link.stop_motors()
    assert "stop setpoint not sent: radio unplugged" in [r.getMessage() for r in caplog.records]
