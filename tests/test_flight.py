"""End-to-end flights: sequencer + real cflib + real qtm-rt over loopback (firmware_bridge.flight).

Each flight: the mock firmware (eq. 18 plant, attitude time constant 30 ms) and the fake QTM
stream at 100 Hz; a shortened Ref. 2 (circle, a quarter lap between 2 s transitions).
"""

from __future__ import annotations

import os
import signal
import threading
import time
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from firmware_bridge.flight import (
    Flight,
    FlightConfig,
    FlightError,
    FlightStatus,
    check_hardware,
    fly_hardware,
)
from firmware_bridge.flightlog import read_flight_log
from firmware_bridge.radio import PoseForwarding, RadioConfig
from firmware_bridge.safety import SafetyConfig
from firmware_bridge.sim import fly_in_simulation
from firmware_bridge.sim.mock_crazyflie import MockCrazyflie, MockSettings, MotorStopCause
from firmware_bridge.sim.mock_qtm import MockQtmServer
from firmware_bridge.wire import WATCHDOG_LEVEL_S
from flatmpc.command import Command
from flatmpc.config import Config
from flatmpc.controller import TubeController
from flatmpc.reference import Reference, circle
from flatmpc.status import SolveStatus
from flatmpc.synthesis import synthesize

from .quick_mock import QUICK_MOCK

pytestmark = pytest.mark.slow

RMS_BOUND_M = 0.06
"""Stated bound on the 3-D tracking RMS of the shortened Ref. 2 on the mock, whose airframe has drag and
rotor lag that the paper's model does not (measured alone: 2.9-3.3 cm; 5.05 cm in a loaded CI run)."""
FAST = FlightConfig(
    takeoff_s=1.5, settle_s=0.3, watchdog_after_ts=3.0, safety=SafetyConfig(mocap_timeout_s=0.5)
)
"""Short flights; a mocap gap under 0.5 s or a sequencer late by a step (a CI machine starved by
parallel jobs) is not what the tests using this examine (the mocap timeout and the stream's
watchdog have tests of their own, with the defaults)."""


@pytest.fixture(scope="module")
def controller_factory(config: Config) -> Any:
    reference = circle(config, laps=0.25, ramp=2.0)
    design = synthesize(config, V_ref=reference.vref_box())

    def make() -> TubeController:
        return TubeController(design, reference, backend="clarabel")

    return make


def test_shortened_ref2_flies_within_the_bound(controller_factory: Any, tmp_path: Path) -> None:
    mocks: list[MockCrazyflie] = []
    result = fly_in_simulation(
        controller_factory(),
        tmp_path,
        FAST,
        settings=QUICK_MOCK,
        on_ready=lambda flight, mock, qtm: mocks.append(mock),
    )
    assert result.outcome == "done" and result.safety_events == []
    assert result.rms_norm_m < RMS_BOUND_M
    assert 90.0 <= result.setpoint_rate_hz <= 110.0
    # no gap the firmware would notice: its stabilize watchdog levels the drone after 0.5 s
    # (WATCHDOG_LEVEL_S); 0.8 of it leaves room for a host stall (251 ms was seen under load)
    assert result.setpoint_max_gap_ms < 0.8 * 1e3 * WATCHDOG_LEVEL_S
    mock = mocks[0]
    assert mock.stop_times  # motors off at the end
    log = read_flight_log(result.log_path)
    assert log.complete and not log.truncated and log.rows == result.steps
    assert {"takeoff", "track", "land"} <= set(log["phase"])
    assert np.nanmax(log["vbat"]) <= mock.settings.vbat
    assert np.nanmin(log["vbat"]) < mock.settings.vbat  # sags under load
    track = log["phase"] == "track"
    err = np.hypot(log["pose_x"][track] - log["ref_x"][track], log["pose_y"][track] - log["ref_y"][track])
    assert np.all(err < 0.1)


G = 9.81
MAX_DESCENT_BOUND = 0.75
"""Stated bound on the true descent speed of any landing, m/s: 1.5 x ``max_descent_mps`` (the
open-loop one holds 0.3 m/s). A free fall from 0.5 m reaches 3.1 m/s."""
TOUCHDOWN_BOUND = 0.5
"""Stated bound on the true vertical speed at touchdown, m/s."""
TOUCHDOWN_Z_M = 0.08
"""The issue's bound on the mock's true height when the motors stop after a landing, m."""


def hover(config: Config, z: float, seconds: float = 3.0) -> Reference:
    """Hold ``(0.6, 0, z)`` for ``seconds`` s."""
    n = round(seconds / config.model.ts)
    x = np.zeros((n + 1, 6))
    x[:, 0], x[:, 4] = 0.6, z
    return Reference(f"hover-{z}", config.model.ts, config.model.ts * np.arange(n + 1), x, np.zeros((n, 3)))


class Profile:
    """The mock's true height and vertical speed, sampled every 5 ms on the mock's clock."""

    def __init__(self, mock: MockCrazyflie) -> None:
        self.mock = mock
        self.samples: list[tuple[float, float, float, bool]] = []
        self._running = True
        threading.Thread(target=self._run, daemon=True).start()

    def _run(self) -> None:
        while self._running:
            s = self.mock.state()
            self.samples.append((s.t, float(s.x[4]), float(s.x[5]), s.motors_on))
            time.sleep(0.005)

    def array(self) -> np.ndarray:
        self._running = False
        return np.array([(t, z, vz, on) for t, z, vz, on in self.samples])


def _inject(kind: str, flight: Flight, mock: MockCrazyflie, qtm: Any) -> None:
    """The fault drills of the lab, at the moment this is called."""
    if kind == "mocap_lost":
        qtm.set_visible("cf", False)
    elif kind == "low_battery":
        mock.vbat = 3.35  # about 3.15 V under hover load: under 3.2 V, above the 3.0 V shutdown
    elif kind == "operator_land":
        os.kill(os.getpid(), signal.SIGINT)
    elif kind in ("control_stall", "solver_failures"):
        step = flight.controller.step

        def faulty(x: Any, psi: float, k: int) -> Command:
            if kind == "control_stall":
                time.sleep(3.0)
                return step(x, psi, k)
            return replace(step(x, psi, k), status=SolveStatus.INFEASIBLE)

        flight.controller.step = faulty  # type: ignore[method-assign]


LAND_CAUSES = ["mocap_lost", "low_battery", "solver_failures", "operator_land", "control_stall"]


@pytest.mark.parametrize("height", [0.5, 1.5])
@pytest.mark.parametrize("cause", LAND_CAUSES)
def test_every_land_cause_is_a_controlled_descent_then_the_stop(
    config: Config, controller_factory: Any, tmp_path: Path, cause: str, height: float
) -> None:
    if cause == "operator_land" and threading.current_thread() is not threading.main_thread():
        pytest.skip("signal handlers can only be installed from the main thread")
    controller = TubeController(controller_factory().design, hover(config, height), backend="clarabel")
    cfg = replace(FAST, takeoff_s=1.0 + height)
    seen: dict[str, Any] = {}

    def on_ready(flight: Flight, mock: MockCrazyflie, qtm: Any) -> None:
        seen.update(flight=flight, mock=mock, profile=Profile(mock))

        def fire() -> None:
            seen["fault_mock_t"], seen["fault_t"] = mock.now(), time.monotonic()
            _inject(cause, flight, mock, qtm)

        # preflight takes ~0.5 s; the fault comes about 1 s into the hover
        threading.Timer(0.5 + cfg.takeoff_s + cfg.settle_s + 1.0, fire).start()

    result = fly_in_simulation(controller, tmp_path, cfg, settings=QUICK_MOCK, on_ready=on_ready)
    mock, flight = seen["mock"], seen["flight"]
    p = seen["profile"].array()
    t, z, vz = p[:, 0], p[:, 1], p[:, 2]
    assert result.outcome == "landed"
    assert result.safety_events[0]["event"] == cause and result.safety_events[0]["action"] == "LAND"
    # it was flying at the height when the fault came
    at_fault = np.searchsorted(t, seen["fault_mock_t"])
    assert abs(z[at_fault] - height) < 0.1
    # the height profile: a descent at a bounded rate, never a drop
    after = t >= seen["fault_mock_t"]
    assert -vz[after].min() < MAX_DESCENT_BOUND
    stop = mock.stop_times[0]
    assert stop - seen["fault_mock_t"] > height / MAX_DESCENT_BOUND
    # touchdown (first sample on the floor after the fault) is slow, and before the stop
    floor = np.flatnonzero(after & (z <= 1e-3))
    assert floor.size, "never reached the floor"
    touchdown = floor[0]
    assert -vz[touchdown - 1] < TOUCHDOWN_BOUND
    assert t[touchdown] <= stop
    state_at_stop = np.searchsorted(t, stop)
    assert z[min(state_at_stop, len(z) - 1)] < 0.01
    if cause == "control_stall":  # the descent starts within 3 ts of the stall
        log = read_flight_log(result.log_path)
        land = np.flatnonzero(log["phase"] == "land")
        assert log["t"][land[0]] - (seen["fault_t"] - flight._t0) < 3 * controller.design.ts
    # the event is in the CSV and the sidecar
    log = read_flight_log(result.log_path)
    assert cause in set(log["safety_event"])
    assert log.meta["summary"]["safety_events"][0]["event"] == cause and log.complete


def test_ctrl_c_during_a_stall_lands_then_a_second_one_stops_within_100_ms(
    config: Config, controller_factory: Any, tmp_path: Path
) -> None:
    if threading.current_thread() is not threading.main_thread():
        pytest.skip("signal handlers can only be installed from the main thread")
    controller = TubeController(controller_factory().design, hover(config, 0.5), backend="clarabel")
    cfg = FAST
    seen: dict[str, Any] = {}

    def on_ready(flight: Flight, mock: MockCrazyflie, qtm: Any) -> None:
        seen.update(flight=flight, mock=mock, profile=Profile(mock))
        t_fault = 0.5 + cfg.takeoff_s + cfg.settle_s + 1.0

        def stall() -> None:
            _inject("control_stall", flight, mock, qtm)

        def interrupt(name: str) -> None:
            seen[name] = (time.monotonic(), mock.now())
            os.kill(os.getpid(), signal.SIGINT)

        threading.Timer(t_fault, stall).start()
        threading.Timer(t_fault + 0.05, interrupt, ("first",)).start()
        threading.Timer(t_fault + 0.6, interrupt, ("second",)).start()

    result = fly_in_simulation(controller, tmp_path, cfg, settings=QUICK_MOCK, on_ready=on_ready)
    flight, mock = seen["flight"], seen["mock"]
    events = {e["event"]: e for e in result.safety_events}
    assert events["operator_land"]["t_s"] + flight._t0 - seen["first"][0] < 0.1
    assert mock.stop_times[0] - seen["second"][1] < 0.1
    assert result.outcome == "stopped" and "operator_stop" in events
    p = seen["profile"].array()
    fence = SafetyConfig()
    assert np.all(p[:, 1] <= fence.fence_max[2]) and np.all(p[:, 1] >= fence.fence_min[2])


def test_the_stream_watchdog_descends_when_the_main_thread_is_blocked(
    config: Config, controller_factory: Any, tmp_path: Path
) -> None:
    """A stall the worker thread cannot catch: the whole sequencer blocks for 3 s."""
    controller = TubeController(controller_factory().design, hover(config, 0.5), backend="clarabel")
    cfg = replace(FAST, watchdog_after_ts=FlightConfig().watchdog_after_ts)
    seen: dict[str, Any] = {}

    def on_ready(flight: Flight, mock: MockCrazyflie, qtm: Any) -> None:
        seen.update(flight=flight, mock=mock, profile=Profile(mock))
        observe = flight._observe

        def blocked() -> Any:
            if "t" not in seen and time.monotonic() > seen["block_at"]:
                seen["t"], seen["mock_t"] = time.monotonic(), mock.now()
                time.sleep(3.0)
            return observe()

        seen["block_at"] = time.monotonic() + 0.5 + cfg.takeoff_s + cfg.settle_s + 1.0
        flight._observe = blocked  # type: ignore[method-assign]

    fly_in_simulation(controller, tmp_path, cfg, settings=QUICK_MOCK, on_ready=on_ready)
    mock, link = seen["mock"], seen["flight"].link
    assert link.plan_reason == "watchdog"
    ts = controller.design.ts
    assert link.plan_started_at - seen["t"] < 3 * ts
    p = seen["profile"].array()
    after = p[:, 0] >= seen["mock_t"]
    assert -p[after, 2].min() < MAX_DESCENT_BOUND
    floor = np.flatnonzero(after & (p[:, 1] <= 1e-3))
    assert floor.size and -p[floor[0] - 1, 2] < TOUCHDOWN_BOUND and p[floor[0], 0] <= mock.stop_times[0]


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_a_second_signal_stops_the_motors_within_100_ms(
    controller_factory: Any, tmp_path: Path, sig: signal.Signals
) -> None:
    if threading.current_thread() is not threading.main_thread():
        pytest.skip("signal handlers can only be installed from the main thread")
    sent: dict[str, float] = {}
    mocks: list[MockCrazyflie] = []

    def on_ready(flight: Flight, mock: MockCrazyflie, qtm: Any) -> None:
        mocks.append(mock)

        def interrupt() -> None:
            sent["mock_t"] = mock.now()
            os.kill(os.getpid(), sig)

        threading.Timer(2.8, interrupt).start()
        threading.Timer(3.0, interrupt).start()

    result = fly_in_simulation(controller_factory(), tmp_path, FAST, settings=QUICK_MOCK, on_ready=on_ready)
    assert result.outcome == "stopped"
    assert [e["event"] for e in result.safety_events] == ["operator_land", "operator_stop"]
    assert sig.name in result.safety_events[1]["reason"]
    mock = mocks[0]
    assert mock.stop_times[0] - sent["mock_t"] < 0.1
    # an aborted flight leaves a complete, parseable log with the STOP in it
    log = read_flight_log(result.log_path)
    assert log.rows == result.steps and not log.truncated
    assert log.meta["summary"]["outcome"] == "stopped"
    assert "STOP" in set(log["safety_action"]) and "operator_stop" in set(log["safety_event"])


def test_a_large_geofence_breach_stops_the_motors(controller_factory: Any, tmp_path: Path) -> None:
    pushed: dict[str, float] = {}
    mocks: list[MockCrazyflie] = []

    def on_ready(flight: Flight, mock: MockCrazyflie, qtm: Any) -> None:
        mocks.append(mock)

        def push() -> None:  # 1.2 m sideways at once: from x = 0.6 m to 0.3 m past the 1.5 m fence
            pushed["mock_t"] = mock.now()
            mock.disturb(np.array([1.2, 0.0, 0.0, 0.0, 0.0, 0.0]))

        threading.Timer(2.8, push).start()

    result = fly_in_simulation(controller_factory(), tmp_path, FAST, settings=QUICK_MOCK, on_ready=on_ready)
    event = result.safety_events[0]
    assert event["event"] == "flyaway" and event["action"] == "STOP"
    assert result.outcome == "stopped"
    # the estimator's gate first rejects the jump (10 frames), then 3 frames outside, a poll
    assert mocks[0].stop_times[0] - pushed["mock_t"] < 0.25
    assert "flyaway" in set(read_flight_log(result.log_path)["safety_event"])


def test_mute_drone_in_flight_is_a_radio_error(controller_factory: Any, tmp_path: Path) -> None:
    muted: dict[str, float] = {}
    flights: list[Flight] = []

    def on_ready(flight: Flight, mock: MockCrazyflie, qtm: Any) -> None:
        flights.append(flight)

        def mute() -> None:
            muted["t"] = time.monotonic()
            mock.mute = True

        threading.Timer(2.8, mute).start()

    result = fly_in_simulation(controller_factory(), tmp_path, FAST, settings=QUICK_MOCK, on_ready=on_ready)
    # a loaded machine may add a LAND of its own first (a late mocap frame); the STOP is the radio's
    event = next(e for e in result.safety_events if e["action"] == "STOP")
    assert event["event"] == "radio_error" and "no telemetry" in event["reason"]
    detected = flights[0]._t0 + event["t_s"]
    stale = FAST.telemetry_stale_s
    # measured from the last log sample (every 100 ms), so within a log period of the bound
    assert stale - 0.12 <= detected - muted["t"] < stale + 0.15
    assert result.outcome == "stopped"


def test_garbage_from_radio_and_qtm_does_not_crash_the_flight(
    controller_factory: Any, tmp_path: Path
) -> None:
    from firmware_bridge.sim.mock_qtm import ServerMode

    def on_ready(flight: Flight, mock: MockCrazyflie, qtm: Any) -> None:
        mock.garbage = True

        def qtm_garbage() -> None:
            qtm.mode = ServerMode.GARBAGE_FRAMES
            time.sleep(0.05)
            qtm.mode = ServerMode.STREAM

        threading.Timer(2.5, qtm_garbage).start()

    result = fly_in_simulation(controller_factory(), tmp_path, FAST, settings=QUICK_MOCK, on_ready=on_ready)
    assert result.outcome == "done"
    assert result.rms_norm_m < RMS_BOUND_M


def test_low_battery_fails_the_preflight_and_never_spins_the_motors(
    controller_factory: Any, tmp_path: Path
) -> None:
    mocks: list[MockCrazyflie] = []

    def on_ready(flight: Flight, mock: MockCrazyflie, qtm: Any) -> None:
        mock.vbat = 3.5
        mocks.append(mock)
        time.sleep(0.3)  # a log period

    with pytest.raises(FlightError, match="battery"):
        fly_in_simulation(controller_factory(), tmp_path, FAST, settings=QUICK_MOCK, on_ready=on_ready)
    assert all(s.wire.thrust == 0 for s in mocks[0].received()[0])


def test_hardware_path_flies_twice_in_one_power_cycle(
    config: Config, controller_factory: Any, tmp_path: Path
) -> None:
    """``fly_hardware`` only needs a URI and a QTM address: point it at the mocks, fly twice.

    Each flight ends with the stop and notify-setpoint-stop, so the running mock's supervisor
    does not lock and the second flight's pre-flight passes, it tracks and touches down too.
    """
    controller = TubeController(controller_factory().design, hover(config, 0.5, 2.0), backend="clarabel")
    start = controller.reference.x_ref[0]
    with MockCrazyflie(MockSettings(x0=(start[0], 0.0, start[2], 0.0, 0.0, 0.0))) as mock:

        def body() -> tuple[np.ndarray, np.ndarray]:
            state = mock.state()
            return state.x[0::2].copy(), state.attitude.copy()

        with MockQtmServer({"cf": body}) as qtm:
            checks = check_hardware(
                controller, mock.uri, "127.0.0.1", "cf", tmp_path / "dry", FAST, qtm_port=qtm.port
            )
            assert all(c.ok for c in checks) and not mock.state().motors_on
            first = fly_hardware(controller, mock.uri, "127.0.0.1", "cf", tmp_path, FAST, qtm_port=qtm.port)
            time.sleep(2.5)  # longer than the supervisor's 2 s: a lock would have happened by now
            second = fly_hardware(controller, mock.uri, "127.0.0.1", "cf", tmp_path, FAST, qtm_port=qtm.port)
            results = [first, second]
    for result in results:
        assert result.outcome == "done" and result.rms_norm_m < RMS_BOUND_M
    # the mock's own record: each flight's motors stopped by the stop setpoint, on the floor
    assert [s.cause for s in mock.motor_stops] == [MotorStopCause.STOP_SETPOINT] * 2
    assert all(s.z < TOUCHDOWN_Z_M and abs(s.vz) < TOUCHDOWN_BOUND for s in mock.motor_stops)
    assert results[0].log_path != results[1].log_path
    meta = read_flight_log(results[1].log_path).meta
    assert meta["uris"]["radio"] == mock.uri and meta["simulated"] is False
    assert meta["design_hash"] == controller.design.content_hash


def test_the_status_line_shows_phase_time_error_rate_battery_and_event() -> None:
    line = FlightStatus("land", 12.34, 0.0123, 99.6, 3.81, "operator_land: LAND").line()
    assert line.split()[0] == "land" and "12.3 s" in line and "1.2 cm" in line
    assert "100 Hz" in line and "3.81 V" in line and line.endswith("operator_land: LAND")
    assert len(line) <= 80  # one terminal line
    blank = FlightStatus("takeoff", 1.0, float("nan"), 0.0, float("nan"), "").line()
    assert "nan" not in blank


def test_take_off_is_refused_while_the_drones_estimate_disagrees_with_mocap(
    controller_factory: Any, tmp_path: Path
) -> None:
    """Poses not forwarded: the drone's Kalman estimate stays at its reset state (the origin), the
    mocap sees it at x = 0.6 m; the pre-flight waits ``estimator_timeout_s`` and refuses."""
    controller = controller_factory()
    start = controller.reference.x_ref[0]
    with MockCrazyflie(MockSettings(x0=(start[0], 0.0, start[2], 0.0, 0.0, 0.0))) as mock:

        def body() -> tuple[np.ndarray, np.ndarray]:
            state = mock.state()
            return state.x[0::2].copy(), state.attitude.copy()

        with MockQtmServer({"cf": body}) as qtm:
            radio = RadioConfig(pose_forwarding=PoseForwarding.NONE)
            cfg = FlightConfig(estimator_timeout_s=0.5)
            t0 = time.monotonic()
            where = (controller, mock.uri, "127.0.0.1", "cf", tmp_path, cfg, radio)
            checks = check_hardware(*where, qtm_port=qtm.port)
            waited = time.monotonic() - t0
            with pytest.raises(FlightError, match="onboard estimator agrees with mocap"):
                fly_hardware(*where, qtm_port=qtm.port)
        assert not any(s.thrust_applied > 0 for s in mock.received()[0])
    estimator = next(c for c in checks if c.name == "onboard estimator agrees with mocap")
    assert not estimator.ok and "not within 0.5 s" in estimator.detail
    assert "position off by" in estimator.detail
    assert waited >= 0.5
