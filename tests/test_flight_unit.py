"""The sequencer's landing, waiting and safety actions on a fake clock (firmware_bridge.flight).

No real time and no radio: a fake clock drives :class:`Flight` through its ``clock``/``sleep``
seam; a fake airframe (the flat model, eq. 18: ``p'' = v`` while the motors run, a fall after the
stop, the floor at z = 0) answers the commands of a fake link and streams poses into the real
:class:`PoseRelay` / :class:`PoseTracker`. The controller and the safety monitor are the real ones.
"""

from __future__ import annotations

import logging
import math
import re
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, cast

import numpy as np
import pytest

from firmware_bridge.estimator import PoseTracker
from firmware_bridge.flight import (
    Flight,
    FlightConfig,
    FlightError,
    FlightPhase,
    PoseRelay,
    _Segment,
    open_loop_descent,
)
from firmware_bridge.flightlog import FlightLogWriter, StepRecord
from firmware_bridge.mocap import Pose
from firmware_bridge.preflight import Check, estimator_check, supervisor_check, thrust_checks
from firmware_bridge.radio import (
    CrazyflieLink,
    DescentPlan,
    DroneEstimate,
    RadioConfig,
    StreamStats,
    Telemetry,
)
from firmware_bridge.safety import SafetyAction, SafetyEvent
from firmware_bridge.wire import Setpoint, ThrustMap, encode
from flatmpc.command import Command
from flatmpc.config import Config
from flatmpc.controller import TubeController
from flatmpc.reference import Reference
from flatmpc.synthesis import TubeDesign

G = 9.81
X0, Y0 = 0.25, -0.5


class FakeLink:
    """The radio as the sequencer sees it; its 'stream' flies a DescentPlan in World.sleep."""

    def __init__(self, world: World) -> None:
        self.world = world
        self.config = RadioConfig(reset_estimator=False)
        self.sent: list[tuple[float, FlightPhase | None, Command]] = []
        self.refused: list[float] = []
        self.stops: list[float] = []
        self.plans: list[tuple[float, DescentPlan]] = []
        self.plan_reason: str | None = None
        self.plan_done = threading.Event()
        self.streaming = True
        self.error: str | None = None
        self.vbat = 4.0
        self.telemetry_t: float | None = None  # None: fresh
        self.last_sent_at = math.nan
        self.logs_supervisor = False
        self.logs_estimate = False
        self.estimate: DroneEstimate | None = None
        self.watchdog: tuple[float, Any] | None = None

    @property
    def telemetry(self) -> Telemetry | None:
        t = self.world.t if self.telemetry_t is None else self.telemetry_t
        return Telemetry(t=t, vbat=self.vbat, attitude=np.zeros(3))

    def encode(self, command: Command) -> Setpoint:
        return encode(command, self.config.thrust_map, self.config.signs)

    def set_command(self, command: Command) -> Setpoint | None:
        if not self.streaming:
            from firmware_bridge.radio import RadioError

            raise RadioError("not streaming")
        if self.plans:
            self.refused.append(self.world.t)
            return None
        self.sent.append((self.world.t, self.world.flight_phase(), command))
        self.last_sent_at = self.world.t
        self.world.accel = np.asarray(command.v, dtype=float).copy()
        return self.encode(command)

    @property
    def descending_open_loop(self) -> bool:
        return bool(self.plans)

    def descend_open_loop(self, plan: DescentPlan) -> None:
        if not self.plans:
            self.plans.append((self.world.t, plan))
            self.plan_reason = "requested"

    def stop_motors(self) -> None:
        self.stops.append(self.world.t)
        self.streaming = False
        self.world.motors_on = False

    def set_watchdog(self, timeout_s: float, fallback: Any) -> None:
        self.watchdog = (timeout_s, fallback)

    def recent_rate_hz(self) -> float:
        return 0.0

    def stats(self) -> StreamStats:
        return StreamStats(len(self.sent), 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)

    def send_pose(self, position: Any, quaternion: Any) -> None:
        pass


class RecordingLog:
    """The flight log's interface, keeping the rows."""

    def __init__(self) -> None:
        self.rows: list[StepRecord] = []
        self.on_failure: Callable[[str], None] | None = None
        self.csv_path = Path("unused.csv")
        self.failure: str | None = None

    def write(self, record: StepRecord) -> None:
        self.rows.append(record)


class Stepped:
    """The real controller; ``World.sleep`` waits (real time) for a step it has handed out."""

    def __init__(self, controller: TubeController) -> None:
        self._controller = controller
        self.idle = threading.Event()
        self.idle.set()
        self.fault: Callable[[Command], Command] | None = None

    def __getattr__(self, name: str) -> Any:
        return getattr(self._controller, name)

    @property
    def step(self) -> Callable[[Any, float, int], Command]:
        self.idle.clear()  # read on the sequencer's thread when it submits the step
        return self._step

    def _step(self, x: Any, psi: float, k: int) -> Command:
        try:
            command = self._controller.step(x, psi, k)
            return self.fault(command) if self.fault is not None else command
        finally:
            self.idle.set()


@dataclass
class World:
    """Fake clock, airframe and mocap; history of ``(t, z, vz, motors_on)``."""

    z0: float
    t: float = 1000.0
    limit_s: float = 60.0
    visible: bool = True
    follow: bool = True
    motors_on: bool = True
    accel: np.ndarray = field(default_factory=lambda: np.zeros(3))
    events: list[tuple[float, Callable[[], None]]] = field(default_factory=list)
    history: list[tuple[float, float, float, bool]] = field(default_factory=list)
    stepped: Stepped | None = None
    flight: Flight | None = None
    link: FakeLink | None = None
    relay: PoseRelay | None = None

    def __post_init__(self) -> None:
        self.p = np.array([X0, Y0, self.z0])
        self.v = np.zeros(3)
        self.t_start = self.t
        self.frame = 0

    def flight_phase(self) -> FlightPhase | None:
        return None if self.flight is None else self.flight.phase

    def at(self, t: float, action: Callable[[], None]) -> None:
        """Run ``action`` once the clock reaches ``t``."""
        self.events.append((t, action))

    def clock(self) -> float:
        return self.t

    def _acceleration(self) -> np.ndarray:
        link = self.link
        if link is not None and link.plans and self.motors_on:
            start, plan = link.plans[0]
            sp = plan.at(self.t - start)
            if sp is None:  # the stream has flown the plan: motors off
                link.stop_motors()
                link.plan_done.set()
            else:
                return np.array([0.0, 0.0, link.config.thrust_map.to_accel(sp.thrust) - G])
        if not self.motors_on:
            return np.array([0.0, 0.0, -G])
        return self.accel if self.follow else np.zeros(3)

    def sleep(self, dt: float) -> None:
        if self.stepped is not None:
            assert self.stepped.idle.wait(30.0), "control step never finished"
        dt = max(dt, 1e-6)
        a = self._acceleration()
        self.p = self.p + self.v * dt + 0.5 * a * dt**2
        self.v = self.v + a * dt
        if self.p[2] <= 0.0:
            self.p[2], self.v[2] = 0.0, max(self.v[2], 0.0)
            if not self.motors_on:
                self.v[:] = 0.0
        self.t += dt
        self.history.append((self.t, float(self.p[2]), float(self.v[2]), self.motors_on))
        for when, action in list(self.events):
            if self.t >= when:
                self.events.remove((when, action))
                action()
        if self.t - self.t_start > self.limit_s:
            raise TimeoutError(f"the fake flight ran {self.limit_s} s")
        self.publish()

    def publish(self) -> None:
        self.frame += 1
        position = self.p if self.visible else np.full(3, np.nan)
        pose = Pose.from_rotation(
            position, np.eye(3), source_time_s=self.t, receive_time_s=self.t, frame=self.frame
        )
        assert self.relay is not None
        self.relay(pose)

    def hist(self) -> np.ndarray:
        return np.array(self.history)


@dataclass
class Rig:
    flight: Flight
    world: World
    link: FakeLink
    log: RecordingLog
    stepped: Stepped


def hover_ref(config: Config, z: float, steps: int) -> Reference:
    x = np.zeros((steps + 1, 6))
    x[:, 0], x[:, 2], x[:, 4] = X0, Y0, z
    ts = config.model.ts
    return Reference(f"hover-{z}", ts, ts * np.arange(steps + 1), x, np.zeros((steps, 3)))


FAST = FlightConfig(takeoff_s=1.0, settle_s=0.2)


def rig(
    design: TubeDesign,
    config: Config,
    z0: float,
    cfg: FlightConfig = FAST,
    ref_z: float = 1.0,
    steps: int = 10,
    reference: Reference | None = None,
) -> Rig:
    world = World(z0)
    link = FakeLink(world)
    relay = PoseRelay(PoseTracker())
    ref = reference or hover_ref(config, ref_z, steps)
    stepped = Stepped(TubeController(design, ref, backend="clarabel"))
    log = RecordingLog()
    flight = Flight(
        cast(CrazyflieLink, link),
        relay,
        cast(TubeController, stepped),
        cast(FlightLogWriter, log),
        cfg,
        clock=world.clock,
        sleep=world.sleep,
    )
    world.stepped, world.flight, world.link, world.relay = stepped, flight, link, relay
    for _ in range(30):  # the estimator converges on a still drone
        world.sleep(0.01)
    world.t_start = world.t
    flight.monitor = type(flight.monitor)(cfg.safety, t_start=world.t)
    flight._t0 = world.t
    return Rig(flight, world, link, log, stepped)


def hide_mocap_at(r: Rig, t: float) -> dict[str, float]:
    """Hide the drone from mocap at ``t``; the returned dict then holds the last visible pose's
    height ``z``, time ``t`` and the tracker's vertical speed ``vz`` there."""
    seen: dict[str, float] = {}

    def hide() -> None:
        last = r.flight.relay.last_visible
        assert last is not None
        seen["z"], seen["t"] = float(last.position[2]), last.receive_time_s
        seen["vz"] = float(r.flight.relay.tracker.snapshot(last.receive_time_s)[0][5])
        r.world.visible = False

    r.world.at(t, hide)
    return seen


def min_jerk_z(z0: float, z1: float, duration: float, t: float) -> float:
    s = min(max(t / duration, 0.0), 1.0)
    return z0 + (z1 - z0) * (10 * s**3 - 15 * s**4 + 6 * s**5)


def _crossing(z0: float, z1: float, duration: float) -> float:
    """When the min-jerk height from ``z0`` to ``z1 < 0`` reaches 0, s (bisection)."""
    lo, hi = 0.0, duration
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if min_jerk_z(z0, z1, duration, mid) > 0.0 else (lo, mid)
    return hi


# --- the open-loop descent ---------------------------------------------------------------------
def _tm() -> ThrustMap:
    return ThrustMap(mass_kg=1.0, newton_per_unit=1e-3, motor_off_below=1000)  # field = 1000 T


@pytest.mark.parametrize("height", [1.0, 0.02, 0.0])
def test_open_loop_descent_timing_and_thrusts(height: float) -> None:
    cfg = FlightConfig(blind_descent_mps=0.25, blind_accel=0.5, blind_drag_per_s=0.5, blind_extra_s=0.75)
    plan = open_loop_descent(lambda c: encode(c, _tm()), height, G, cfg)
    t_accel = 0.25 / 0.5  # reach the descent speed
    accel_drop = 0.5 * 0.5 * t_accel**2  # 0.0625 m
    t_total = t_accel + max(height - accel_drop, 0.0) / 0.25 + 0.75
    (t1, down), (t2, hold) = plan.segments
    assert t1 == pytest.approx(t_accel) and t2 == pytest.approx(t_total)
    assert down == Setpoint(0.0, 0.0, 0.0, round(1000 * (G - 0.5)))
    assert hold == Setpoint(0.0, 0.0, 0.0, round(1000 * (G - 0.5 * 0.25)))
    assert plan.at(t_total - 1e-9) == hold and plan.at(t_total) is None


@pytest.mark.parametrize("accel", [0.5, 1.25])
@pytest.mark.parametrize("climb", [1.5, 0.4, 0.0, -0.1, -0.25, -0.8])
def test_the_open_loop_descent_brakes_a_climb_or_a_fall_and_arrives_at_the_floor(
    climb: float, accel: float
) -> None:
    """Integrating ``z'' = T - g`` (level, no drag) under the plan from 1 m and ``climb`` m/s:
    the speed reaches the descent speed, and the floor is reached as the hold segment ends."""
    cfg = FlightConfig(blind_descent_mps=0.25, blind_accel=accel, blind_drag_per_s=0.0, blind_extra_s=0.75)
    plan = open_loop_descent(lambda c: encode(c, _tm()), 1.0, G, cfg, climb)
    z, vz, t, dt = 1.0, climb, 0.0, 1e-4
    while (sp := plan.at(t)) is not None and t < plan.segments[-1][0] - cfg.blind_extra_s:
        vz += (sp.thrust / 1000.0 - G) * dt
        z += vz * dt
        t += dt
    assert vz == pytest.approx(-0.25, abs=2e-3)  # the descent speed, from above or below
    assert z == pytest.approx(0.0, abs=2e-3)  # on the floor when the computed arrival comes


def test_the_open_loop_descent_ignores_a_non_finite_climb() -> None:
    cfg = FlightConfig()
    encoder = lambda c: encode(c, _tm())  # noqa: E731
    assert open_loop_descent(encoder, 1.0, G, cfg, math.nan) == open_loop_descent(encoder, 1.0, G, cfg)


@pytest.mark.parametrize("sign", [1.0, -1.0])
def test_the_open_loop_descent_clips_the_climb_to_the_speed_limit(sign: float) -> None:
    """A climb estimate beyond the geofence's speed limit (a glitch) counts as the limit, either way."""
    cfg = FlightConfig()
    encoder = lambda c: encode(c, _tm())  # noqa: E731
    limit = cfg.safety.max_speed_mps
    at_limit = open_loop_descent(encoder, 1.0, G, cfg, sign * limit)
    assert open_loop_descent(encoder, 1.0, G, cfg, sign * 100.0) == at_limit
    assert open_loop_descent(encoder, 1.0, G, cfg, sign * 0.9 * limit) != at_limit


# --- the controlled landing --------------------------------------------------------------------
@pytest.mark.parametrize(("z0", "duration"), [(1.0, 1.875 * 1.07 / 0.5), (0.3, 2.0)])
def test_the_landing_follows_its_segment_in_time_and_stops_after_touchdown(
    design: TubeDesign, config: Config, z0: float, duration: float, caplog: pytest.LogCaptureFixture
) -> None:
    r = rig(design, config, z0)
    asked = _record_frame_requests(r)
    t_call = r.world.t
    with caplog.at_level(logging.INFO, logger="firmware_bridge.flight"):
        r.flight._land()
    cfg = r.flight.config
    # the reference of every landing command is the min-jerk segment at (now - start)
    land = [row for row in r.log.rows if row.phase == "land"]
    assert len(land) >= 3
    _assert_rows_carry_pose_and_estimate(r, land)
    _assert_frames_asked_fresh(asked)
    # one command per step from the landing's start: at start + k ts
    sent = np.array([t for t, _, _ in r.link.sent])
    assert sent[0] == t_call
    np.testing.assert_allclose(sent - t_call, design.ts * np.arange(len(sent)), atol=FAST.poll_s + 1e-6)
    # the stop is logged with the estimate that decided it
    x_stop, _ = r.flight.relay.tracker.snapshot(r.link.stops[0])
    assert caplog.records[-1].getMessage() == (
        f"touchdown at {x_stop[4]:.3f} m, vz {x_stop[5]:.2f} m/s: motors off"
    )
    for row in land:
        t = row.t + r.flight._t0 - t_call
        assert row.reference[4] == pytest.approx(min_jerk_z(z0, -cfg.land_sink_m, duration, t), abs=1e-9)
        assert (row.reference[0], row.reference[2]) == pytest.approx((X0, Y0), abs=0.02)
    t_cross = _crossing(z0, -cfg.land_sink_m, duration)  # the reference reaches the ground
    # one stop, on the ground, slow, after the hold on the ground
    assert len(r.link.stops) == 1
    h = r.world.hist()
    t_stop = r.link.stops[0]
    before = h[h[:, 0] <= t_stop]
    z, vz = before[-1, 1], before[-1, 2]
    assert z <= cfg.touchdown_dz_m and abs(vz) <= cfg.touchdown_vz_mps
    landed_at = before[before[:, 1] > cfg.touchdown_dz_m, 0].max()
    assert t_stop - landed_at >= cfg.touchdown_hold_s
    assert t_stop - t_call >= t_cross
    assert t_stop - landed_at <= cfg.touchdown_hold_s + 2 * design.ts
    assert t_stop <= t_call + duration + cfg.touchdown_timeout_s
    # the descent never outran the bound (a peak of 1.875 x distance / duration)
    assert -h[h[:, 0] <= t_stop, 2].min() <= cfg.max_descent_mps * 1.1
    assert r.flight.phase is FlightPhase.LAND


@pytest.mark.parametrize("hold", [0.0, 0.1])
def test_the_touchdown_hold_is_timed_in_poll_slices_from_the_first_step_on_the_ground(
    design: TubeDesign, config: Config, hold: float
) -> None:
    """On the ground the sequencer stops sending and polls: the stop comes ``hold`` s after the
    step that first saw the touchdown (at once for a zero hold), not at a later step."""
    cfg = replace(FAST, touchdown_hold_s=hold)
    r = rig(design, config, 0.3, cfg=cfg)
    r.flight._land()
    last = r.link.sent[-1][0]
    assert len(r.link.stops) == 1
    if hold == 0.0:  # at once, at the step itself
        assert r.link.stops[0] == last
    else:
        assert hold <= r.link.stops[0] - last <= hold + cfg.poll_s + 1e-9


def test_the_touchdown_test_at_its_bounds(design: TubeDesign, config: Config) -> None:
    """Reference at the ground, height ``touchdown_dz_m`` and ``|vz|`` ``touchdown_vz_mps``
    (both signs): on the ground; a hair past any one of them: not."""
    r = rig(design, config, 1.0)
    r.flight._ground = np.array([0.0, 0.0, 0.0])
    cfg = r.flight.config
    dz, vz = cfg.touchdown_dz_m, cfg.touchdown_vz_mps

    def x(z: float, v: float) -> np.ndarray:
        return np.array([X0, 0.0, Y0, 0.0, z, v])

    on = r.flight._on_ground
    assert on(0.0, 0.0, x(dz, vz)) and on(0.0, 0.0, x(dz, -vz)) and on(-0.07, 0.0, x(-0.01, 0.0))
    assert not on(1e-9, 0.0, x(0.0, 0.0))  # the reference still above the ground
    assert not on(0.0, 0.0, x(dz + 1e-9, 0.0))
    assert not on(0.0, 0.0, x(0.0, vz + 1e-9)) and not on(0.0, 0.0, x(0.0, -vz - 1e-9))
    r.flight._ground = np.array([0.0, 0.0, 0.25])  # heights from the ground seen at take-off
    assert on(0.25, 0.25, x(0.25 + 0.5 * dz, 0.0)) and not on(0.25, 0.25, x(0.25 + 2 * dz, 0.0))


def test_a_drone_that_does_not_come_down_is_stopped_after_the_touchdown_timeout(
    design: TubeDesign, config: Config, caplog: pytest.LogCaptureFixture
) -> None:
    r = rig(design, config, 0.6)
    r.world.follow = False  # hangs at 0.6 m whatever it is told
    t_call = r.world.t
    with caplog.at_level(logging.WARNING, logger="firmware_bridge.flight"):
        r.flight._land()
    said = [rec.getMessage() for rec in caplog.records]
    assert said == ["no touchdown 2.0 s after the landing: motors off"]
    cfg = r.flight.config
    duration = max(cfg.land_s, 1.875 * (0.6 + cfg.land_sink_m) / cfg.max_descent_mps)
    assert len(r.link.stops) == 1
    assert t_call + duration + cfg.touchdown_timeout_s < r.link.stops[0]
    assert r.link.stops[0] <= t_call + duration + cfg.touchdown_timeout_s + design.ts + cfg.poll_s


def test_a_late_landing_step_resumes_the_grid_without_a_burst(design: TubeDesign, config: Config) -> None:
    """The sequencer loses 0.5 s (2.5 steps) just after a step: one late command, then the
    commands are back at ``start + k ts``, none twice."""
    cfg = replace(FAST, safety=replace(FAST.safety, mocap_timeout_s=1.0))
    r = rig(design, config, 1.0, cfg=cfg)
    t_call = r.world.t

    def lose() -> None:
        r.world.t += 0.5

    r.world.at(t_call + 0.61, lose)
    r.flight._land()
    k = (np.array([t for t, _, _ in r.link.sent]) - t_call) / design.ts
    late = (k > 3.5) & (k < 5.9)
    assert np.count_nonzero(late) == 1  # the late one at ~5.55 ts
    on_grid = k[~late]
    np.testing.assert_allclose(on_grid, np.round(on_grid), atol=FAST.poll_s / design.ts + 1e-5)
    assert list(np.round(on_grid)) == [0, 1, 2, 3, *range(6, 6 + len(on_grid) - 4)]


def test_the_touchdown_timeout_is_strict_and_checked_at_the_steps(design: TubeDesign, config: Config) -> None:
    """From 0.3 m the segment lasts ``land_s`` = 2 s; with the 2 s timeout its end, 4 s = 20 ts after
    the start, is itself a step instant: not yet past it, so the stop comes at the next step."""
    r = rig(design, config, 0.3)
    r.world.follow = False  # hangs at 0.3 m
    t_call = r.world.t
    r.flight._land()
    cfg = r.flight.config
    assert cfg.land_s + cfg.touchdown_timeout_s == 20 * design.ts
    assert r.link.stops == [pytest.approx(t_call + 21 * design.ts, abs=1e-5)]


def test_with_mocap_already_gone_the_landing_is_open_loop_at_once(design: TubeDesign, config: Config) -> None:
    r = rig(design, config, 1.0)
    r.world.visible = False
    for _ in range(30):  # 0.3 s: past the 0.2 s mocap timeout
        r.world.sleep(0.01)
    asked = _record_frame_requests(r)
    t_call = r.world.t
    r.flight._land()
    assert asked == [] and r.link.sent == []  # no frame awaited, no command
    assert r.link.plans and r.link.plans[0][0] == t_call and r.flight.phase is FlightPhase.BLIND_LAND


def test_a_drone_on_the_ground_with_the_reference_still_up_is_not_stopped(
    design: TubeDesign, config: Config
) -> None:
    """Touchdown needs the landing reference at the ground too (the height alone is not enough)."""
    r = rig(design, config, 0.003, cfg=replace(FAST, land_s=3.0))
    r.world.follow = False  # sits 3 mm up, within touchdown_dz_m of the ground
    t_call = r.world.t
    r.flight._land()
    t_cross = _crossing(0.003, -FAST.land_sink_m, 3.0)
    assert t_cross > 0.3
    assert t_cross + FAST.touchdown_hold_s <= r.link.stops[0] - t_call
    assert r.link.stops[0] - t_call <= t_cross + FAST.touchdown_hold_s + 2 * design.ts


def test_a_stop_during_the_landing_ends_it_at_once(design: TubeDesign, config: Config) -> None:
    r = rig(design, config, 1.0)
    t_req = r.world.t + 0.5
    r.world.at(t_req, lambda: r.flight.request_stop("SIGINT"))
    r.world.at(t_req + 0.05, lambda: r.flight.request_stop("SIGINT"))
    r.flight._handling = SafetyAction.LAND  # as after a first request
    r.flight._land()
    assert r.link.stops and r.link.stops[0] <= t_req + 0.05 + 2 * FAST.poll_s
    assert r.flight.phase is FlightPhase.STOPPED
    assert r.flight.monitor.verdict.event is SafetyEvent.OPERATOR_STOP
    assert all(t <= r.link.stops[0] for t, _, _ in r.link.sent)


# --- mocap lost during landing or take-off: the open-loop landing from the last height seen ------
def test_mocap_lost_during_the_landing_descends_open_loop_from_the_last_height(
    design: TubeDesign, config: Config, caplog: pytest.LogCaptureFixture
) -> None:
    r = rig(design, config, 1.0)
    seen = hide_mocap_at(r, r.world.t + 1.5)
    with caplog.at_level(logging.WARNING, logger="firmware_bridge.flight"):
        r.flight._land()
    said = re.fullmatch(
        r"open-loop landing from (\d+\.\d\d) m, climbing at (-?\d+\.\d\d) m/s",
        caplog.records[-1].getMessage(),
    )
    assert said is not None and said[1] == f"{seen['z']:.2f}"
    assert float(said[2]) == pytest.approx(seen["vz"], abs=0.2)  # the estimate at that frame, updated since
    cfg = r.flight.config
    assert len(r.link.plans) == 1
    t_plan, plan = r.link.plans[0]
    assert seen["t"] < t_plan <= seen["t"] + cfg.safety.mocap_timeout_s + design.ts + 2 * cfg.poll_s
    assert 0.2 < seen["z"] < 0.95  # it was descending
    dv = plan.segments[0][0] * cfg.blind_accel  # |climb + v|: the speed change of the first segment
    climb = min((dv - cfg.blind_descent_mps, -dv - cfg.blind_descent_mps), key=lambda c: abs(c - seen["vz"]))
    assert climb == pytest.approx(seen["vz"], abs=0.2) and climb < -0.1  # the descent's speed
    expected = open_loop_descent(r.link.encode, seen["z"], design.config.model.g, cfg, climb)
    assert plan.segments[0][0] == pytest.approx(expected.segments[0][0])
    assert plan.segments[1][0] == pytest.approx(expected.segments[1][0], abs=0.05 / cfg.blind_descent_mps)
    assert [sp for _, sp in plan.segments] == [sp for _, sp in expected.segments]
    # the sequencer waits for the stream to fly it all, sends nothing meanwhile
    assert r.link.plan_done.is_set() and r.flight.phase is FlightPhase.BLIND_LAND
    assert r.world.t >= t_plan + plan.segments[-1][0]
    assert r.world.t <= t_plan + plan.segments[-1][0] + 0.05 + cfg.poll_s
    assert all(t <= t_plan for t, _, _ in r.link.sent)


def test_the_open_loop_landing_returns_when_the_stream_dies(design: TubeDesign, config: Config) -> None:
    r = rig(design, config, 1.0)
    r.world.visible = False
    r.world.at(r.world.t + 0.5, lambda: setattr(r.link, "streaming", False))  # a broken link
    r.flight._land()
    assert r.link.plans and not r.link.plan_done.is_set()
    assert r.world.t <= r.link.plans[0][0] + 0.5 + 0.05 + FAST.poll_s


def test_a_stream_already_descending_is_not_given_a_second_plan(design: TubeDesign, config: Config) -> None:
    r = rig(design, config, 1.0)
    first = DescentPlan(((0.5, Setpoint(0.0, 0.0, 0.0, 30000)),))
    r.link.descend_open_loop(first)
    r.flight._land()
    assert r.link.plans == [(r.link.plans[0][0], first)] and r.flight.phase is FlightPhase.BLIND_LAND
    assert r.link.plan_done.is_set()


def test_without_any_pose_the_open_loop_landing_starts_from_the_fence_top(
    design: TubeDesign, config: Config
) -> None:
    r = rig(design, config, 1.0)
    r.flight.relay = PoseRelay(PoseTracker())  # never saw the body
    r.world.relay = r.flight.relay
    r.flight._ground = np.array([0.0, 0.0, 0.25])
    plan = r.flight._fallback_plan()
    top = r.flight.config.safety.fence_max[2] - 0.25
    assert plan == open_loop_descent(r.link.encode, top, design.config.model.g, r.flight.config)


def test_mocap_lost_during_take_off_lands_open_loop(design: TubeDesign, config: Config) -> None:
    cfg = replace(FAST, takeoff_s=3.0)  # lost near the end of the climb, at 0.1 m/s up
    r = rig(design, config, 0.0, cfg=cfg, ref_z=1.0)
    seen = hide_mocap_at(r, r.world.t + 2.7)
    r.flight._sequence()
    assert r.flight.monitor.events[0].event is SafetyEvent.MOCAP_LOST
    assert r.flight.phase is FlightPhase.DONE
    assert not any(phase is FlightPhase.TRACK for _, phase, _ in r.link.sent)
    assert len(r.link.plans) == 1 and r.link.plan_done.is_set()
    t_plan, plan = r.link.plans[0]
    lost_by = seen["t"] + FAST.safety.mocap_timeout_s
    assert lost_by < t_plan <= lost_by + 2 * FAST.poll_s + design.ts
    assert 0.9 < seen["z"] < 1.05
    assert all(phase is FlightPhase.TAKEOFF for _, phase, _ in r.link.sent)
    expected = open_loop_descent(r.link.encode, seen["z"], design.config.model.g, FAST, seen["vz"])
    assert plan.segments[1][0] == pytest.approx(expected.segments[1][0], abs=0.05 / FAST.blind_descent_mps)
    assert r.world.hist()[-1, 1] == 0.0  # on the floor


def _record_frame_requests(r: Rig) -> list[tuple[float, float]]:
    """``(after, now)`` of every ``wait_fresh`` the sequencer calls (the relay's own answer kept)."""
    asked: list[tuple[float, float]] = []
    wait_fresh = r.flight.relay.wait_fresh

    def recording(after: float, timeout: float) -> Pose | None:
        asked.append((after, r.world.t))
        return wait_fresh(after, timeout)

    r.flight.relay.wait_fresh = recording  # type: ignore[method-assign]
    return asked


def _assert_frames_asked_fresh(asked: list[tuple[float, float]], steps: int | None = None) -> None:
    """A frame of this instant counts as fresh, one of the previous poll slice does not."""
    assert asked and len(asked) == (steps or len(asked))
    for after, now in asked:
        assert now - FAST.poll_s < after < now


def _assert_rows_carry_pose_and_estimate(r: Rig, rows: list[StepRecord]) -> None:
    """Each commanded row logs the frame it used, the estimate it used, and the latency."""
    assert rows
    for row in rows:
        assert row.pose.shape == (4,) and np.all(np.isfinite(row.pose))
        assert row.estimate.shape == (6,) and np.all(np.isfinite(row.estimate))
        assert abs(row.estimate[4] - row.pose[2]) < 0.05
    assert len(r.flight._latencies) == len(r.link.sent)


def test_the_take_off_segment_is_timed_from_its_start(design: TubeDesign, config: Config) -> None:
    r = rig(design, config, 0.0, ref_z=1.0)
    asked = _record_frame_requests(r)
    t0 = r.world.t
    segment = _Segment(np.array([X0, Y0, 0.0]), np.array([X0, Y0, 1.0]), 1.0)
    action = r.flight._fly_segment(segment, FlightPhase.TAKEOFF)
    assert action is SafetyAction.CONTINUE
    rows = [row for row in r.log.rows if row.phase == "takeoff"]
    assert len(rows) == math.ceil(1.0 / design.ts) + 1
    for row in rows:
        assert row.reference[4] == pytest.approx(
            min_jerk_z(0.0, 1.0, 1.0, row.t + r.flight._t0 - t0), abs=1e-9
        )
    _assert_rows_carry_pose_and_estimate(r, rows)
    _assert_frames_asked_fresh(asked, len(rows))
    assert r.world.t - t0 == pytest.approx(1.0, abs=FAST.frame_wait_s)


# --- tracking honours LAND and STOP ------------------------------------------------------------
def _track_rig(design: TubeDesign, config: Config, steps: int = 15) -> Rig:
    r = rig(design, config, 1.0, ref_z=1.0, steps=steps)
    r.flight._worker = None
    return r


def test_tracking_stops_for_a_landing_request(design: TubeDesign, config: Config) -> None:
    r = _track_rig(design, config)
    t_req = r.world.t + 1.05
    r.world.at(t_req, lambda: r.flight.request_stop("SIGINT"))
    action = r.flight._track()
    assert action is SafetyAction.LAND
    assert r.flight.monitor.verdict.event is SafetyEvent.OPERATOR_LAND
    assert r.flight.monitor.verdict.t == pytest.approx(t_req, abs=FAST.poll_s + 1e-6)
    assert r.flight.monitor.verdict.reason == "operator (SIGINT): landing (again to stop the motors)"
    track = [t for t, phase, _ in r.link.sent if phase is FlightPhase.TRACK]
    assert track and max(track) <= t_req + FAST.poll_s
    assert r.world.t <= t_req + 2 * FAST.poll_s
    assert not r.link.stops


def test_tracking_stops_the_motors_for_a_second_request(design: TubeDesign, config: Config) -> None:
    r = _track_rig(design, config)
    t_req = r.world.t + 1.05
    r.world.at(t_req, lambda: (r.flight.request_stop("SIGINT"), r.flight.request_stop("SIGINT")))
    action = r.flight._track()
    assert action is SafetyAction.STOP and r.flight.phase is FlightPhase.STOPPED
    assert r.link.stops == [pytest.approx(t_req, abs=FAST.poll_s + 1e-6)]
    assert all(t <= t_req + FAST.poll_s for t, _, _ in r.link.sent)


def test_tracking_runs_the_whole_reference_when_nothing_happens(design: TubeDesign, config: Config) -> None:
    r = _track_rig(design, config, steps=8)
    asked = _record_frame_requests(r)
    t0 = r.world.t
    assert r.flight._track() is SafetyAction.CONTINUE
    track = [t for t, phase, _ in r.link.sent if phase is FlightPhase.TRACK]
    assert len(track) == 9
    rows = [row for row in r.log.rows if row.phase == "track"]
    _assert_rows_carry_pose_and_estimate(r, rows)
    _assert_frames_asked_fresh(asked, 9)
    np.testing.assert_array_equal([row.reference for row in rows], r.stepped.reference.x_ref)
    assert track[-1] - t0 == pytest.approx(8 * design.ts, abs=FAST.frame_wait_s + FAST.poll_s)
    assert r.flight._errors and max(r.flight._errors) < 0.05
    assert r.flight.monitor.verdict.ok


def test_solver_failures_in_tracking_land(design: TubeDesign, config: Config) -> None:
    r = _track_rig(design, config)
    r.stepped.fault = lambda c: replace(c, status=type(c.status).INFEASIBLE)
    t0 = r.world.t
    assert r.flight._track() is SafetyAction.LAND
    assert r.flight.monitor.verdict.event is SafetyEvent.SOLVER_FAILURES
    n = FAST.safety.max_solver_failures
    track = [t for t, phase, _ in r.link.sent if phase is FlightPhase.TRACK]
    assert len(track) == n - 1  # the n-th failure is not sent
    assert r.world.t - t0 <= (n - 1) * design.ts + FAST.frame_wait_s + FAST.poll_s
    v = r.flight.monitor.verdict
    assert v.t is not None and v.t == pytest.approx(t0 + (n - 1) * design.ts, abs=FAST.poll_s)


def test_steps_over_their_budget_in_a_row_land(design: TubeDesign, config: Config) -> None:
    """Each step takes 0.6 ts (over the 0.5 ts budget, under the 0.75 ts stall): the
    ``max_overruns``-th lands, unsent; their time is the sequencer's clock."""
    r = _track_rig(design, config)

    def slow(c: Command) -> Command:
        r.world.t += 0.6 * design.ts  # the sequencer's thread waits in World.sleep meanwhile
        return c

    r.stepped.fault = slow
    t0 = r.world.t
    assert r.flight._track() is SafetyAction.LAND
    v = r.flight.monitor.verdict
    n = FAST.safety.max_overruns
    assert v.event is SafetyEvent.CONTROL_STALL
    assert v.reason.startswith(f"{n} control steps in a row over their {0.5 * design.ts * 1e3:.0f} ms budget")
    assert len([1 for _, phase, _ in r.link.sent if phase is FlightPhase.TRACK]) == n - 1
    assert v.t is not None and v.t == pytest.approx(t0 + (n - 1) * design.ts + 0.6 * design.ts, abs=0.03)


def test_a_stalled_step_lands_within_its_deadline(design: TubeDesign, config: Config) -> None:
    r = _track_rig(design, config)
    release = threading.Event()

    def stall(c: Command) -> Command:
        release.wait(10.0)
        return c

    r.stepped.fault = stall
    r.world.stepped = None  # the sleep must not wait for the stalled step
    t0 = r.world.t
    try:
        assert r.flight._track() is SafetyAction.LAND
    finally:
        release.set()
    v = r.flight.monitor.verdict
    assert v.event is SafetyEvent.CONTROL_STALL
    assert v.t is not None and v.t - t0 == pytest.approx(
        FAST.stall_after_ts * design.ts, abs=FAST.poll_s + 1e-6
    )
    waited_ms = float(v.reason.removeprefix("control step stalled for ").removesuffix(" ms"))
    assert waited_ms == pytest.approx(FAST.stall_after_ts * design.ts * 1e3, abs=FAST.poll_s * 1e3 + 1)


def test_low_battery_in_flight_lands(design: TubeDesign, config: Config) -> None:
    r = _track_rig(design, config)
    t_low = r.world.t + 0.3
    r.world.at(t_low, lambda: setattr(r.link, "vbat", 3.0))
    assert r.flight._track() is SafetyAction.LAND
    v = r.flight.monitor.verdict
    assert v.event is SafetyEvent.LOW_BATTERY
    hold = FAST.safety.battery_hold_s
    assert v.t is not None and t_low + hold <= v.t <= t_low + hold + 2 * FAST.poll_s + FAST.frame_wait_s


def test_stale_telemetry_in_flight_stops(design: TubeDesign, config: Config) -> None:
    r = _track_rig(design, config)
    t_mute = r.world.t + 0.3
    r.world.at(t_mute, lambda: setattr(r.link, "telemetry_t", t_mute))
    assert r.flight._track() is SafetyAction.STOP
    v = r.flight.monitor.verdict
    stale = FAST.telemetry_stale_s
    assert len(r.link.stops) == 1
    assert t_mute + stale < r.link.stops[0] <= t_mute + stale + 2 * FAST.poll_s + FAST.frame_wait_s
    assert v.event is SafetyEvent.RADIO_ERROR and v.t == r.link.stops[0]
    assert v.reason == f"radio error: no telemetry from the drone for {r.link.stops[0] - t_mute:.1f} s"


def test_a_link_error_stops_at_once(
    design: TubeDesign, config: Config, caplog: pytest.LogCaptureFixture
) -> None:
    r = _track_rig(design, config)
    t_err = r.world.t + 0.5
    r.world.at(t_err, lambda: setattr(r.link, "error", "link lost"))
    with caplog.at_level(logging.ERROR, logger="firmware_bridge.flight"):
        assert r.flight._track() is SafetyAction.STOP
    assert r.link.stops == [pytest.approx(t_err, abs=FAST.poll_s + 1e-6)]
    v = r.flight.monitor.verdict
    assert v.reason == "radio error: link lost" and v.t == r.link.stops[0]
    assert [rec.getMessage() for rec in caplog.records] == ["STOP: radio error: link lost"]


def test_the_streams_watchdog_is_a_control_stall(design: TubeDesign, config: Config) -> None:
    r = _track_rig(design, config)
    t_wd = r.world.t + 0.5
    r.world.at(t_wd, lambda: setattr(r.link, "plan_reason", "watchdog"))
    assert r.flight._track() is SafetyAction.LAND
    v = r.flight.monitor.verdict
    assert v.event is SafetyEvent.CONTROL_STALL and v.t == pytest.approx(t_wd, abs=FAST.poll_s + 1e-6)
    assert f"{FAST.watchdog_after_ts * design.ts * 1e3:.0f} ms" in v.reason


# --- waiting -----------------------------------------------------------------------------------
def test_wait_until_sleeps_in_poll_slices_to_the_deadline(design: TubeDesign, config: Config) -> None:
    r = rig(design, config, 1.0)
    sleeps: list[float] = []
    sleep = r.world.sleep
    r.flight._sleep = lambda dt: (sleeps.append(dt), sleep(dt))[1]  # type: ignore[assignment]
    t0 = r.world.t
    assert r.flight._wait_until(t0 + 0.055) is SafetyAction.CONTINUE
    assert r.world.t == pytest.approx(t0 + 0.055, abs=1e-5)
    assert sleeps == pytest.approx([0.01] * 5 + [0.005])
    assert r.flight._wait_until(t0) is SafetyAction.CONTINUE and len(sleeps) == 6  # past: no sleep


def test_wait_until_returns_early_only_for_a_more_drastic_action(design: TubeDesign, config: Config) -> None:
    r = rig(design, config, 1.0)
    t0 = r.world.t
    r.world.at(t0 + 0.1, lambda: r.flight.request_stop())
    assert r.flight._wait_until(t0 + 1.0) is SafetyAction.LAND
    assert r.flight.monitor.verdict.reason.startswith("operator (stop requested): landing")
    assert r.world.t == pytest.approx(t0 + 0.1, abs=FAST.poll_s)
    r.flight._handling = SafetyAction.LAND  # already landing: a LAND no longer interrupts
    t1 = r.world.t
    assert r.flight._wait_until(t1 + 0.5) is SafetyAction.LAND
    assert r.world.t == pytest.approx(t1 + 0.5, abs=1e-5)
    assert r.flight._interrupted(SafetyAction.STOP) and not r.flight._interrupted(SafetyAction.LAND)


def test_wait_until_returns_when_the_step_is_done(design: TubeDesign, config: Config) -> None:
    from concurrent.futures import Future

    r = rig(design, config, 1.0)
    done: Future[Command] = Future()
    t0 = r.world.t
    r.world.at(t0 + 0.03, lambda: done.set_result(Command(T=G, phi=0.0, theta=0.0)))
    assert r.flight._wait_until(t0 + 1.0, done) is SafetyAction.CONTINUE
    assert r.world.t == pytest.approx(t0 + 0.03, abs=FAST.poll_s)


# --- the whole run: every stop_motors() ---------------------------------------------------------
def test_a_failed_preflight_stops_and_never_flies(design: TubeDesign, config: Config) -> None:
    r = rig(design, config, 0.0)
    r.link.vbat = 3.5  # under min_vbat_preflight 3.7
    with pytest.raises(FlightError, match="battery"):
        r.flight.run()
    assert len(r.link.stops) == 1 and r.link.sent == []


def test_a_flight_ends_with_the_motors_off_after_touchdown(design: TubeDesign, config: Config) -> None:
    r = rig(design, config, 0.0, ref_z=0.5, steps=5)
    r.link.logs_supervisor = False
    result = r.flight.run()
    assert result.outcome == "done" and result.safety_events == []
    phases = [phase for _, phase, _ in r.link.sent]
    assert {FlightPhase.TAKEOFF, FlightPhase.TRACK, FlightPhase.LAND} <= set(phases)
    assert len(r.link.stops) == 2  # after touchdown, then the closing one
    assert r.link.watchdog is not None and r.link.watchdog[0] == FAST.watchdog_after_ts * design.ts
    h = r.world.hist()
    assert h[h[:, 0] <= r.link.stops[0], 1][-1] <= FAST.touchdown_dz_m
    assert r.flight.status().phase == "done"


def test_an_exception_in_flight_still_stops_the_motors(design: TubeDesign, config: Config) -> None:
    r = rig(design, config, 0.0, ref_z=0.5, steps=5)

    def boom(c: Command) -> Command:
        raise RuntimeError("solver crashed")

    r.stepped.fault = boom
    with pytest.raises(RuntimeError, match="solver crashed"):
        r.flight.run()
    assert len(r.link.stops) == 1
    assert r.link.stops[0] >= max(t for t, _, _ in r.link.sent)


def test_a_stop_in_flight_skips_the_landing(design: TubeDesign, config: Config) -> None:
    r = rig(design, config, 0.0, ref_z=0.5, steps=10)
    r.world.at(r.world.t + 0.8, lambda: setattr(r.link, "error", "link lost"))
    result = r.flight.run()
    assert result.outcome == "stopped"
    assert not any(phase is FlightPhase.LAND for _, phase, _ in r.link.sent)
    assert r.flight.phase is FlightPhase.STOPPED


# --- the pre-flight checks (firmware_bridge.preflight) ------------------------------------------
def test_thrust_checks_state_the_limit_and_the_hover(config: Config) -> None:
    model = config.model
    ok = thrust_checks(ThrustMap(mass_kg=0.029), model)
    assert [c.ok for c in ok] == [True, True]
    assert ok[1].detail == f"hover at {0.029 * model.g / ThrustMap().newton_per_unit:.0f}"
    heavy = thrust_checks(ThrustMap(mass_kg=0.045), model)
    assert [c.ok for c in heavy] == [False, False]


SUPERVISOR = "supervisor can fly"
LOCKED = "power-cycle the drone (a flight ended without notify-setpoint-stop, or it crashed)"


@pytest.mark.parametrize(
    ("info", "ok", "detail"),
    [
        (0b1000, True, "supervisor.info 0x0008"),  # bit 3: can fly
        (0b1001000, False, f"locked (supervisor.info 0x0048): {LOCKED}"),  # bit 6: locked
        (0b1000000, False, f"locked (supervisor.info 0x0040): {LOCKED}"),
        (0b0000, False, "the supervisor says it cannot fly (info 0x0000)"),
        (None, False, "no supervisor.info sample from the drone"),
    ],
)
def test_supervisor_check(info: int | None, ok: bool, detail: str) -> None:
    link = FakeLink(World(0.0))
    link.logs_supervisor = True
    link.estimate = DroneEstimate(0.0, None, None, info)
    assert supervisor_check(cast(CrazyflieLink, link), 0.05) == Check(SUPERVISOR, ok, detail)


def test_supervisor_check_skipped_when_not_logged() -> None:
    link = FakeLink(World(0.0))
    assert supervisor_check(cast(CrazyflieLink, link), 0.05) == Check(
        SUPERVISOR, True, "supervisor.info not logged by this firmware: not checked"
    )


class FakeTime:
    """``time`` as :mod:`firmware_bridge.preflight` uses it: a clock that ``sleep`` advances by
    0.125 s (exact in binary, so a deadline is reached exactly)."""

    def __init__(self) -> None:
        self.now = 0.0
        self.asked: set[float] = set()

    def monotonic(self) -> float:
        return self.now

    def sleep(self, dt: float) -> None:
        self.asked.add(dt)
        self.now += 0.125


class ArrivingLink:
    """A link whose supervisor sample and estimate appear once the fake clock reaches ``at``."""

    def __init__(self, clock: FakeTime, at: float) -> None:
        self.clock, self.at = clock, at
        self.config = RadioConfig()
        self.logs_supervisor = self.logs_estimate = True

    @property
    def estimate(self) -> DroneEstimate | None:
        if self.clock.now < self.at:
            return None
        return DroneEstimate(self.clock.now, np.zeros(3), 0.0, 0b1000)

    def reset_estimator(self, yaw: float) -> None:
        pass


@pytest.fixture
def fake_time(monkeypatch: pytest.MonkeyPatch) -> FakeTime:
    from firmware_bridge import preflight

    clock = FakeTime()
    monkeypatch.setattr(preflight, "time", clock)
    return clock


@pytest.mark.parametrize(("at", "ok"), [(0.125, True), (0.375, True), (0.5, False)])
def test_a_supervisor_sample_counts_until_its_timeout_but_not_at_it(
    fake_time: FakeTime, at: float, ok: bool
) -> None:
    check = supervisor_check(cast(CrazyflieLink, ArrivingLink(fake_time, at)), 0.5)
    assert check.ok is ok and fake_time.asked == {0.01}  # polls every 10 ms
    assert fake_time.now == (at if ok else 0.5)  # polled in 10 ms sleeps (here 0.125 s), then given up


@pytest.mark.parametrize(("at", "ok"), [(0.125, True), (0.375, True), (0.5, False)])
def test_an_estimate_counts_until_its_timeout_but_not_at_it(fake_time: FakeTime, at: float, ok: bool) -> None:
    seen = _pose((0.0, 0.0, 0.0), 0.0)
    link = ArrivingLink(fake_time, at)
    check = estimator_check(cast(CrazyflieLink, link), seen, lambda: seen, lambda: 10, 10, 0.5, 0.05, 0.1)
    assert check.ok is ok and fake_time.asked == {0.01}  # polls every 10 ms
    if not ok:
        assert check.detail == "not within 0.5 s of the reset: no estimate from the drone"


def test_an_estimate_stamped_at_the_reset_instant_is_not_after_it(fake_time: FakeTime) -> None:
    """The link's estimate carries the current time: at the reset instant (0) it may predate the
    reset, so agreement is only taken from the next sample (after one 0.125 s sleep)."""
    seen = _pose((0.0, 0.0, 0.0), 0.0)
    link = ArrivingLink(fake_time, 0.0)
    check = estimator_check(cast(CrazyflieLink, link), seen, lambda: seen, lambda: 10, 10, 0.5, 0.05, 0.1)
    assert check.ok and fake_time.now == 0.125


def test_the_poses_wait_ends_at_one_second_exactly(fake_time: FakeTime) -> None:
    """Poses forwarded one per 0.125 s: 8 by the 1 s deadline (not 9 at it), then refused."""
    seen = _pose((0.0, 0.0, 0.0), 0.0)
    link = ArrivingLink(fake_time, 0.0)

    def forwarded() -> int:
        return int(fake_time.now / 0.125)

    check = estimator_check(cast(CrazyflieLink, link), seen, lambda: seen, forwarded, 9, 0.5, 0.05, 0.1)
    assert check == Check(
        "onboard estimator agrees with mocap", False, "only 8 poses reached the drone before its reset"
    )
    assert fake_time.now == 1.0
    check = estimator_check(cast(CrazyflieLink, link), seen, lambda: seen, lambda: 10, 10, 0.5, 0.05, 0.1)
    assert check.ok and fake_time.now == 1.125  # enough poses (10 of 10): no wait, one for a sample


def test_the_hover_check_uses_the_designs_gravity() -> None:
    """0.045 kg cannot hover at 9.81 m/s^2 on the default map, but can at 3 m/s^2."""
    from flatmpc.config import ModelConfig

    heavy = ThrustMap(mass_kg=0.045)
    low_g = ModelConfig(ts=0.2, g=3.0, T_max=4.0, eps_max=0.17)
    assert [c.ok for c in thrust_checks(heavy, low_g)] == [True, True]
    assert thrust_checks(heavy, replace(low_g, g=9.81, T_max=14.0))[1].ok is False


def test_thrust_check_details(config: Config) -> None:
    model = config.model
    tm = ThrustMap(mass_kg=0.029)
    limit, hover = thrust_checks(tm, model)
    assert limit == Check(
        "thrust limit covers T_max", True, f"{tm.T_limit:.2f} m/s^2 >= T_max {model.T_max:.2f} m/s^2"
    )
    assert hover.name == "hover thrust in range"
    low = thrust_checks(ThrustMap.from_hover(45000, mass_kg=0.03), model)[0]
    assert not low.ok and low.detail.startswith("thrust limit 13.08 m/s^2")


class EstimatorLink:
    """What estimator_check reads of the link: the reset, the estimate's arrival."""

    def __init__(self, position: tuple[float, float, float], yaw: float | None, fresh: bool = True) -> None:
        self.config = RadioConfig()
        self.logs_estimate = True
        self.resets: list[float] = []
        self.position, self.yaw, self.fresh = np.array(position), yaw, fresh
        self.fail: str | None = None

    def reset_estimator(self, yaw: float) -> None:
        if self.fail is not None:
            from firmware_bridge.radio import RadioError

            raise RadioError(self.fail)
        self.resets.append(yaw)

    @property
    def estimate(self) -> DroneEstimate:
        t = time.monotonic() + 1e-3 if self.fresh else 0.0
        return DroneEstimate(t, self.position, self.yaw, None)


def _pose(position: tuple[float, float, float], yaw: float) -> Pose:
    c, s = math.cos(yaw), math.sin(yaw)
    R = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    return Pose.from_rotation(np.array(position), R, source_time_s=0.0, receive_time_s=0.0, frame=1)


def _estimator(link: Any, seen: Pose | None, forwarded: int = 10, timeout: float = 0.05) -> Check:
    return estimator_check(
        cast(CrazyflieLink, link), seen, lambda: seen, lambda: forwarded, 10, timeout, 0.05, 0.125
    )


@pytest.mark.parametrize(
    ("dx", "dyaw", "ok"),
    [(0.0, 0.0, True), (0.05, 0.0, True), (0.05 + 1e-9, 0.0, False), (0.0, 0.125, True), (0.0, 0.126, False)],
)
def test_the_estimator_must_agree_within_its_tolerances(dx: float, dyaw: float, ok: bool) -> None:
    seen = _pose((0.0, 0.5, 0.0), 0.5)
    link = EstimatorLink((dx, 0.5, 0.0), 0.5 + dyaw)
    check = _estimator(link, seen)
    assert check.ok is ok and link.resets == [pytest.approx(0.5)]
    off = f"position off by {100 * dx:.1f} cm, yaw by {math.degrees(dyaw):.1f} deg"
    assert check.name == "onboard estimator agrees with mocap"
    if ok:
        assert check.detail == f"reset with initial yaw 29 deg; {off}"
    else:
        assert check.detail == f"not within 0.05 s of the reset: {off}"


def test_the_estimator_offset_is_stated_in_centimetres() -> None:
    check = _estimator(EstimatorLink((0.3, 0.5, 0.0), 0.5), _pose((0.0, 0.5, 0.0), 0.5))
    assert check.detail == "not within 0.05 s of the reset: position off by 30.0 cm, yaw by 0.0 deg"


def test_the_estimator_yaw_is_compared_across_the_wrap() -> None:
    seen = _pose((0.0, 0.0, 0.0), math.pi - 0.03)
    assert _estimator(EstimatorLink((0.0, 0.0, 0.0), -math.pi + 0.03), seen).ok
    assert _estimator(EstimatorLink((0.0, 0.0, 0.0), None), _pose((0.0, 0.0, 0.0), 0.0)).ok  # no yaw: 0


def test_an_estimate_from_before_the_reset_is_not_agreement() -> None:
    check = _estimator(EstimatorLink((0.0, 0.0, 0.0), 0.0, fresh=False), _pose((0.0, 0.0, 0.0), 0.0))
    assert not check.ok and check.detail == "not within 0.05 s of the reset: no estimate from the drone"


def test_the_estimator_check_without_reset_pose_or_log() -> None:
    link = EstimatorLink((0.0, 0.0, 0.0), 0.0)
    link.config = RadioConfig(reset_estimator=False)
    assert _estimator(link, None) == Check(
        "onboard estimator agrees with mocap", True, "no reset requested: not checked"
    )
    link.config = RadioConfig()
    name = "onboard estimator agrees with mocap"
    assert _estimator(link, None) == Check(name, False, "no mocap pose to start it from")
    assert link.resets == []
    link.logs_estimate = False
    check = _estimator(link, _pose((0.0, 0.0, 0.0), math.radians(30.0)))
    assert check == Check(
        name, True, "reset with initial yaw 30 deg; stateEstimate not logged by this firmware: not compared"
    )
    link.fail = "no echo"
    assert _estimator(link, _pose((0.0, 0.0, 0.0), 0.0)) == Check(name, False, "Kalman reset failed: no echo")


def test_the_reset_waits_for_the_poses_to_flow() -> None:
    link = EstimatorLink((0.0, 0.0, 0.0), 0.0)
    count = iter(range(1000))
    seen = _pose((0.0, 0.0, 0.0), 0.0)
    check = estimator_check(
        cast(CrazyflieLink, link), seen, lambda: seen, lambda: next(count), 10, 0.05, 0.05, 0.1
    )
    assert check.ok and len(link.resets) == 1


@pytest.mark.slow
def test_no_reset_before_enough_poses_reached_the_drone() -> None:
    link = EstimatorLink((0.0, 0.0, 0.0), 0.0)
    check = _estimator(link, _pose((0.0, 0.0, 0.0), 0.0), forwarded=9)  # waits its 1 s
    assert not check.ok and check.detail == "only 9 poses reached the drone before its reset"
    assert link.resets == []


# --- no estimate, a hidden body, the tube check of the tracking steps --------------------------
def _blind_rig(design: TubeDesign, config: Config) -> Rig:
    """A rig whose tracker has never seen the body: no estimate at all."""
    r = rig(design, config, 1.0)
    relay = PoseRelay(PoseTracker())
    relay.link, relay.on_accepted = r.flight.relay.link, r.flight.relay.on_accepted
    r.flight.relay = r.world.relay = relay
    r.world.visible = False
    r.flight.monitor = type(r.flight.monitor)(FAST.safety, t_start=r.world.t)
    return r


@pytest.mark.parametrize("phase", ["segment", "track"])
def test_without_an_estimate_nothing_is_sent_until_the_mocap_timeout(
    design: TubeDesign, config: Config, phase: str
) -> None:
    r = _blind_rig(design, config)
    t0 = r.world.t
    if phase == "segment":
        hold = _Segment(np.array([X0, Y0, 1.0]), np.array([X0, Y0, 1.0]), 1.0)
        action = r.flight._fly_segment(hold, FlightPhase.TAKEOFF)
    else:
        r.flight._worker = None
        action = r.flight._track()
    assert action is SafetyAction.LAND and r.flight.monitor.verdict.event is SafetyEvent.MOCAP_LOST
    assert r.link.sent == []
    assert r.world.t - t0 == pytest.approx(FAST.safety.mocap_timeout_s, abs=2 * FAST.poll_s + 1e-6)


def test_a_step_with_the_body_hidden_adds_no_tracking_error(design: TubeDesign, config: Config) -> None:
    """The error is mocap vs reference: a step whose frame did not see the body has none."""
    r = _track_rig(design, config, steps=8)
    t0 = r.world.t
    r.world.at(t0 + 0.55, lambda: setattr(r.world, "visible", False))
    r.world.at(t0 + 0.65, lambda: setattr(r.world, "visible", True))  # under the mocap timeout
    assert r.flight._track() is SafetyAction.CONTINUE
    sent = [t for t, phase, _ in r.link.sent if phase is FlightPhase.TRACK]
    assert len(sent) == 9 and len(r.flight._errors) == 8
    assert all(math.isfinite(e) for e in r.flight._errors)


def test_the_tube_check_of_tracking_is_eq_21_on_the_logged_steps(design: TubeDesign, config: Config) -> None:
    """On a moving reference, ``w_k = x~_{k+1} - A x~_k - B v~_k`` recomputed from the log rows
    (estimate, reference, command) gives the flight's ``w_max_ratio``; the steps are the pairs."""
    from flatmpc.config import merge
    from flatmpc.flatness import discrete_model
    from flatmpc.synthesis import synthesize

    steps, ts = 8, design.ts
    A, B = discrete_model(ts)
    x = np.zeros((steps + 1, 6))
    x[0] = [X0, 0.05, Y0, -0.05, 1.0, 0.0]
    v_ref = np.tile([0.05, -0.04, 0.03], (steps, 1))  # accelerating: x~ and x + x_ref differ in w
    for i in range(steps):
        x[i + 1] = A @ x[i] + B @ v_ref[i]
    line = Reference("accelerating", ts, ts * np.arange(steps + 1), x, v_ref)
    boxed = synthesize(merge({"reference": {"vref_box": 0.1}}))  # V_c^ref holds v_ref
    r = rig(boxed, config, 1.0, reference=line)
    r.flight._worker = None
    assert r.flight._track() is SafetyAction.CONTINUE
    rows = [row for row in r.log.rows if row.phase == "track"]
    assert len(rows) == steps + 1
    err = np.array([row.estimate - row.reference for row in rows])
    v = np.array([row.command.v for row in rows[:-1]]) - v_ref
    w = err[1:] - err[:-1] @ A.T - v @ B.T
    ratio = np.abs(w) / np.asarray(boxed.config.disturbance.w_max)
    tube_steps, violations, w_max_ratio, outside = r.flight.tube_summary()
    assert tube_steps == steps and 0 <= violations <= steps
    assert w_max_ratio == pytest.approx(ratio.max(), rel=1e-9)
    assert outside == pytest.approx(np.mean(np.any(ratio > 1.0 + 1e-9, axis=1)))


def test_mocap_is_gone_only_after_the_timeout(design: TubeDesign, config: Config) -> None:
    """Hidden for exactly ``mocap_timeout_s``: not yet gone (the bound is strict); just after: gone."""
    r = rig(design, config, 1.0)
    r.world.visible = False
    r.world.sleep(0.01)
    last = r.flight.relay.last_visible
    assert last is not None
    t_last = last.receive_time_s
    outage = r.flight.relay.tracker.snapshot(t_last + 0.1)[1].outage_s
    assert outage > 0
    r.flight.config = replace(FAST, safety=replace(FAST.safety, mocap_timeout_s=outage))
    assert not r.flight._mocap_gone(t_last + 0.05)  # hidden, but briefly
    assert not r.flight._mocap_gone(t_last + 0.1)  # at the timeout
    assert r.flight._mocap_gone(t_last + 0.1 + 1e-6)
