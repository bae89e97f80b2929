"""The flight sequencer: pre-flight checks -> take-off -> track (Algorithm 1) -> land -> motors off.

:class:`Flight` runs on the caller's (main) thread and ties together the radio link
(:class:`~firmware_bridge.radio.CrazyflieLink`), the mocap pose stream
(:class:`~firmware_bridge.mocap.PoseSource` feeding a :class:`PoseRelay`), the controller
(:class:`~flatmpc.controller.TubeController`), the safety monitor and the flight log.

Threads, and why a stalled control step cannot become a flyaway:

- The MPC step (``controller.step``, eqs. 22-23) runs on a worker thread. The main thread waits
  for it in ``poll_s`` slices and keeps the safety monitor, the signals (Python runs signal
  handlers on the main thread only) and the geofence working meanwhile. A step not done within
  ``stall_after_ts * ts`` raises ``CONTROL_STALL`` and the main thread lands with the local law,
  which needs no solver; ``max_overruns`` steps in a row over ``step_budget_ts * ts`` raise it too.
- The link's streaming thread re-sends the held setpoint between steps, but only for
  ``watchdog_after_ts * ts``: after that without a fresh command it flies an open-loop descent
  on its own (level, a little under hover, for a bounded time) and stops the motors, whatever
  the main thread does.
- Log rows go to a writer thread through a bounded queue (:mod:`firmware_bridge.flightlog`); a
  failing disk raises ``LOG_FAILURE`` and the flight lands.

Every control step (period ``ts``) waits for a fresh mocap frame, estimates ``x_k`` (6,),
computes the command and sends it at once. Take-off and landing follow a minimum-jerk segment
with the design's local law ``v = v_ref + K (x - x_ref)`` (eq. 24 with ``x~* = 0``), scaled into
``V_c^in`` (eq. 7) so that ``u = phi_psi(v)`` stays in ``U`` (eq. 3).

The response to each event is :data:`firmware_bridge.safety.EVENT_ACTIONS`. LAND is a controlled
descent from any height: with mocap a segment from where the drone is to just under the ground
seen at take-off, lasting long enough to keep the descent under ``max_descent_mps``; the stop is
sent once the touchdown is detected (height at the ground, vertical speed small, for
``touchdown_hold_s``). Without mocap the stream flies the open-loop descent for the time computed
from the last height seen, then stops. STOP cuts the motors at once. The first Ctrl-C / SIGTERM
lands, a second one stops (the handler only counts; the loop acts within ``poll_s``).

Every flight ends as cflib's sequences do: stop setpoint, notify-setpoint-stop, close (so a
second flight in the same power cycle works); the pre-flight (with the checks of
:mod:`firmware_bridge.preflight`) refuses a drone whose supervisor reports it locked or unable to
fly, a thrust map that cannot fly the design, and an onboard estimate that disagrees with mocap.
Any exception leaves :meth:`Flight.run` through a ``finally`` that stops the motors.

:func:`firmware_bridge.sim.fly_in_simulation` flies the same code against the mock firmware and a
fake QTM on loopback, through the real cflib and qtm-rt stacks.
"""

from __future__ import annotations

import functools
import gc
import logging
import math
import queue
import signal
import threading
import time
from collections.abc import Callable, Iterator
from concurrent import futures
from concurrent.futures import Future
from contextlib import contextmanager
from dataclasses import asdict, dataclass, field
from enum import Enum
from pathlib import Path
from types import FrameType
from typing import Any, TypeVar

import numpy as np

from firmware_bridge.errors import FlightError
from firmware_bridge.estimator import ACCEPTED_UPDATES, MocapHealth, PoseTracker
from firmware_bridge.flightlog import FlightLogWriter, StepRecord
from firmware_bridge.mocap import QTM_DEFAULT_PORT, Pose, QualisysPoseSource
from firmware_bridge.preflight import Check, estimator_check, handover_check, supervisor_check, thrust_checks
from firmware_bridge.radio import CrazyflieLink, DescentPlan, RadioConfig, RadioError
from firmware_bridge.safety import SafetyAction, SafetyConfig, SafetyMonitor, SafetyVerdict
from firmware_bridge.wire import Setpoint
from flatmpc.command import Command
from flatmpc.controller import TubeController, check_compatible, largest_step
from flatmpc.errors import ConfigError, FlatmpcError
from flatmpc.flatness import phi_psi
from flatmpc.reference.smoothstep import MIN_JERK_PEAK_SPEED, smoothstep
from flatmpc.tube import applied_tilde, in_tube, outside_w, realized_w, w_ratio

logger = logging.getLogger(__name__)
_T = TypeVar("_T")


TUBE_KEYS = ("tube_steps", "tube_violations", "w_max_ratio", "w_outside_fraction")
"""The honest tube check's keys in :class:`FlightResult` and the log sidecar's ``summary``."""


class FlightPhase(Enum):
    """Where the flight is."""

    PREFLIGHT = "preflight"
    TAKEOFF = "takeoff"
    TRACK = "track"
    LAND = "land"
    BLIND_LAND = "blind_land"
    STOPPED = "stopped"
    DONE = "done"


@dataclass(frozen=True)
class FlightConfig:
    """Settings of the sequence.

    Attributes:
        takeoff_s: duration of the take-off segment to the reference's start, s.
        settle_s: hover at the start before tracking, s.
        land_s: shortest landing segment, s (longer from higher up, see ``max_descent_mps``).
        max_descent_mps: bound on the landing segment's descent speed, m/s.
        land_sink_m: the landing segment ends this far under the ground seen at take-off, m, so
            that it reaches the ground still descending slowly.
        touchdown_dz_m, touchdown_vz_mps, touchdown_hold_s: touchdown = the landing reference
            at or under the ground, the estimated height within ``touchdown_dz_m`` of the ground
            and ``|vz|`` under ``touchdown_vz_mps``, all for ``touchdown_hold_s`` s; only then
            the stop setpoint.
        touchdown_timeout_s: after the landing segment, stop anyway after this long, s.
        min_vbat_preflight: battery voltage needed to take off, V.
        telemetry_timeout_s: wait for the first battery sample, s.
        telemetry_stale_s: no log sample from the drone for this long in flight is a radio
            error (a drone gone mute or out of range), s.
        frame_wait_s: at each step, wait this long for a fresh mocap frame, s.
        poll_s: safety check period, s.
        stall_after_ts: a control step not done after this many ``ts`` is a stall (under
            ``watchdog_after_ts - 1``, so that the landing's first command beats the stream's
            watchdog).
        step_budget_ts: ``max_overruns`` steps in a row slower than this many ``ts`` are a
            stall too (a solver too slow for the rate).
        watchdog_after_ts: the stream flies its open-loop descent after this many ``ts``
            without a fresh command.
        blind_descent_mps: descent speed of the open-loop landing, m/s.
        blind_accel: downward acceleration to reach that speed, m/s^2.
        blind_drag_per_s: vertical linear drag assumed by the open-loop landing, 1/s: it holds
            ``T = g - blind_drag_per_s * blind_descent_mps`` once at speed (a Crazyflie: about
            0.5; to calibrate).
        blind_extra_s: the open-loop landing runs this long past its computed arrival, s.
        poses_before_reset: mocap poses forwarded to the drone before the Kalman reset.
        estimator_timeout_s: wait this long for the drone's estimate to agree with mocap, s.
        estimator_position_tol_m, estimator_yaw_tol_rad: the agreement required.
        safety: thresholds of the safety monitor.
    """

    takeoff_s: float = 3.0
    settle_s: float = 1.0
    land_s: float = 2.0
    max_descent_mps: float = 0.5
    land_sink_m: float = 0.07
    touchdown_dz_m: float = 0.005
    touchdown_vz_mps: float = 0.15
    touchdown_hold_s: float = 0.2
    touchdown_timeout_s: float = 2.0
    min_vbat_preflight: float = 3.7
    telemetry_timeout_s: float = 2.0
    telemetry_stale_s: float = 1.0
    frame_wait_s: float = 0.03
    poll_s: float = 0.01
    stall_after_ts: float = 0.75
    step_budget_ts: float = 0.5
    watchdog_after_ts: float = 2.0
    blind_descent_mps: float = 0.3
    blind_accel: float = 1.0
    blind_drag_per_s: float = 0.5
    blind_extra_s: float = 1.0
    poses_before_reset: int = 10
    estimator_timeout_s: float = 3.0
    estimator_position_tol_m: float = 0.05
    estimator_yaw_tol_rad: float = 0.1
    safety: SafetyConfig = field(default_factory=SafetyConfig)

    def __post_init__(self) -> None:
        for name in (
            "takeoff_s",
            "land_s",
            "max_descent_mps",
            "touchdown_vz_mps",
            "frame_wait_s",
            "poll_s",
            "stall_after_ts",
            "step_budget_ts",
            "watchdog_after_ts",
            "blind_descent_mps",
            "blind_accel",
            "telemetry_timeout_s",
            "telemetry_stale_s",
            "estimator_timeout_s",
        ):
            if not getattr(self, name) > 0:
                raise ConfigError(f"FlightConfig.{name} must be > 0, got {getattr(self, name)}")
        for name in ("settle_s", "land_sink_m", "touchdown_dz_m", "touchdown_hold_s", "blind_drag_per_s"):
            if getattr(self, name) < 0:
                raise ConfigError(f"FlightConfig.{name} must be >= 0, got {getattr(self, name)}")
        if self.stall_after_ts >= self.watchdog_after_ts - 1.0:
            raise ConfigError("FlightConfig.stall_after_ts must be under watchdog_after_ts - 1")


@dataclass(frozen=True)
class FlightResult:
    """What a flight did.

    Attributes:
        rms_norm_m: RMS of the 3-D position error ``||p - p_ref||`` over the tracking steps
            (mocap vs ``x_ref``), m. (The simulator's ``rms_axis_mean_m`` is footnote 1's mean
            over x, y, z of each axis's RMS instead.)
        tube_steps: consecutive tracking steps ``k, k+1`` whose one-step tube was checked.
        tube_violations: of those, the steps with ``x~_{k+1}`` outside ``x~*_{1|k} (+) Z``, the
            states being the bridge's estimates (:func:`flatmpc.tube.in_tube`; a step without a
            plan counts as one).
        w_max_ratio: the largest ``|w_k,i| / w_max,i`` of the realized disturbance
            ``w_k = x~_{k+1} - A_d x~_k - B_d v~_k`` over those steps (NaN without any).
        w_outside_fraction: the share of those steps with ``w_k`` outside ``W`` (NaN without any).
        duration_s: wall time from take-off to motors off, s.
        steps: control steps logged (all phases).
        setpoints_sent, setpoint_rate_hz, setpoint_jitter_ms, setpoint_max_gap_ms: the stream.
        latency_ms_median, latency_ms_p99: mocap frame arrival -> setpoint sent, ms.
        safety_events: every event as ``{"event", "action", "reason", "t_s"}`` (``t_s`` from
            take-off).
        outcome: ``done`` (flown and landed), ``landed`` (a safety landing) or ``stopped``
            (motors cut in the air).
        checks: the pre-flight checks.
        log_path: the CSV log.
        log_cut_short: why the CSV ends early, or None.
        motor_stop: on the mock only, its true state when the motors stopped,
            ``{"t_s", "z_m", "vz_mps", "cause"}`` (filled by :func:`firmware_bridge.sim.fly_in_simulation`).
    """

    rms_norm_m: float
    tube_steps: int
    tube_violations: int
    w_max_ratio: float
    w_outside_fraction: float
    duration_s: float
    steps: int
    setpoints_sent: int
    setpoint_rate_hz: float
    setpoint_jitter_ms: float
    setpoint_max_gap_ms: float
    latency_ms_median: float
    latency_ms_p99: float
    safety_events: list[dict[str, Any]]
    outcome: str
    checks: list[Check]
    log_path: str
    log_cut_short: str | None = None
    motor_stop: dict[str, float | str] | None = None

    def to_json(self) -> dict[str, Any]:
        """A JSON-serializable dict."""
        return asdict(self)


@dataclass(frozen=True)
class FlightStatus:
    """What a pilot sees while flying (:meth:`Flight.status`).

    Attributes:
        phase: the flight phase.
        t_s: time since take-off, s (0 before).
        error_m: distance from the mocap position to the reference, m (NaN outside tracking).
        setpoint_rate_hz: setpoints sent over the last second, Hz.
        vbat: battery voltage, V (NaN before the first sample).
        last_event: the latest safety event and its action, or "".
    """

    phase: str
    t_s: float
    error_m: float
    setpoint_rate_hz: float
    vbat: float
    last_event: str

    def line(self) -> str:
        """One line of text."""
        err = "   -   " if not math.isfinite(self.error_m) else f"{100 * self.error_m:4.1f} cm"
        vbat = "  -  " if not math.isfinite(self.vbat) else f"{self.vbat:.2f} V"
        event = f"  {self.last_event}" if self.last_event else ""
        return (
            f"{self.phase:10s} {self.t_s:5.1f} s  err {err}  {self.setpoint_rate_hz:3.0f} Hz  {vbat}{event}"
        )


def open_loop_descent(
    thrust_map_encode: Callable[[Command], Setpoint],
    height_m: float,
    g: float,
    config: FlightConfig,
    climb_mps: float = 0.0,
) -> DescentPlan:
    """The open-loop landing from ``height_m`` m above the ground, climbing at ``climb_mps`` m/s
    (up positive; the last estimate, clipped to the speed limit): level, ``T = g -+ a`` until the
    vertical speed is ``-blind_descent_mps`` (braking a climb first, and braking a fall faster
    than that), then ``T = g - drag * speed`` (the speed held against linear drag) for the rest
    of the height, the climb's overshoot included, plus ``blind_extra_s``; then motors off."""
    v, a = config.blind_descent_mps, config.blind_accel
    climb = float(np.clip(climb_mps, -config.safety.max_speed_mps, config.safety.max_speed_mps))
    if not math.isfinite(climb):
        climb = 0.0
    sign = 1.0 if climb + v >= 0.0 else -1.0  # +1: accelerate down; -1: brake a fast fall
    t_accel = abs(climb + v) / a
    rest = max(height_m + sign * (climb**2 - v**2) / (2.0 * a), 0.0)  # height once at -v
    t_total = t_accel + rest / v + config.blind_extra_s
    down = thrust_map_encode(_level(g - sign * a, g))
    hold = thrust_map_encode(_level(g - config.blind_drag_per_s * v, g))
    return DescentPlan(((t_accel, down), (t_total, hold)))


def _level(T: float, g: float) -> Command:
    nan6, nan3 = np.full(6, np.nan), np.full(3, np.nan)
    return Command(T=T, phi=0.0, theta=0.0, v=np.array([0.0, 0.0, T - g]), x_nominal=nan6, v_nominal=nan3)


class PoseRelay:
    """The pose source's callback: feeds the estimator, forwards the pose to the drone.

    Pass it as ``on_pose`` to a :class:`~firmware_bridge.mocap.PoseSource`; attach the link once
    connected. :meth:`wait_fresh` blocks until a frame newer than a given time arrived.
    ``on_accepted(pose, speed_mps)`` is called for every pose the estimator's gate accepted.
    """

    def __init__(self, tracker: PoseTracker) -> None:
        self.tracker = tracker
        self.link: CrazyflieLink | None = None
        self.on_accepted: Callable[[Pose, float], None] | None = None
        self.forwarded = 0
        """Poses sent to the drone so far."""
        self._cond = threading.Condition()
        self._latest: Pose | None = None
        self._last_visible: Pose | None = None

    def __call__(self, pose: Pose) -> None:
        update = self.tracker.on_pose(pose)
        link = self.link
        if link is not None and pose.visible:
            link.send_pose(pose.position, pose.quaternion)
            self.forwarded += 1
        callback = self.on_accepted
        if callback is not None and pose.visible and update in ACCEPTED_UPDATES:
            x, _ = self.tracker.snapshot(pose.receive_time_s)
            callback(pose, float(np.linalg.norm(x[1::2])))
        with self._cond:  # last: the waiting control step runs as soon as this thread yields
            self._latest = pose
            if pose.visible:
                self._last_visible = pose
            self._cond.notify_all()

    @property
    def latest(self) -> Pose | None:
        """The most recent pose, visible or not."""
        with self._cond:
            return self._latest

    @property
    def last_visible(self) -> Pose | None:
        """The most recent pose in which the body was seen."""
        with self._cond:
            return self._last_visible

    def wait_fresh(self, after: float, timeout: float) -> Pose | None:
        """The first pose received after ``after`` (monotonic s), or the latest after ``timeout``."""
        deadline = time.monotonic() + timeout
        with self._cond:
            while self._latest is None or self._latest.receive_time_s <= after:
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    break
                self._cond.wait(remaining)
            return self._latest


@dataclass(frozen=True)
class _Segment:
    """Minimum-jerk segment from ``p0`` to ``p1`` (m) over ``duration`` s."""

    p0: np.ndarray
    p1: np.ndarray
    duration: float

    def at(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        """``(x_ref (6,), v_ref (3,))`` at ``t`` s from the start (held after the end)."""
        u = t / self.duration
        d = self.p1 - self.p0
        pos = self.p0 + d * smoothstep(u)
        vel = d * smoothstep(u, nu=1) / self.duration
        acc = d * smoothstep(u, nu=2) / self.duration**2
        x = np.empty(6)
        x[0::2], x[1::2] = pos, vel
        return x, acc


@contextmanager
def frozen_heap() -> Iterator[None]:
    """Keep the garbage collector's full passes out of the flight.

    A full pass of CPython's cyclic collector holds the GIL while it scans every object: with
    CasADi, SciPy and cflib loaded that is about 80,000 objects and 50-130 ms (measured), during
    which no thread runs: no setpoint, no mocap frame, no safety check. One collection before
    the checks, then ``gc.freeze()``, moves everything alive to the permanent generation, so the
    passes during the flight scan only what the flight allocates. ``gc.unfreeze()`` after it.
    """
    gc.collect()
    gc.freeze()
    try:
        yield
    finally:
        gc.unfreeze()


class _StepWorker:
    """One daemon thread that runs the control steps, so a stalled step blocks only itself."""

    def __init__(self) -> None:
        self._jobs: queue.Queue[tuple[Callable[[], Command], Future[Command]] | None] = queue.Queue()
        threading.Thread(target=self._run, name="control-step", daemon=True).start()

    def _run(self) -> None:
        while (item := self._jobs.get()) is not None:
            job, future = item
            try:
                future.set_result(job())
            except BaseException as exc:  # handed to the waiting thread
                future.set_exception(exc)

    def submit(self, job: Callable[[], Command]) -> Future[Command]:
        future: Future[Command] = Future()
        self._jobs.put((job, future))
        return future

    def close(self) -> None:
        """The thread ends after the job it runs (a stalled step is abandoned, not waited for)."""
        self._jobs.put(None)


class Flight:
    """One flight of ``controller.reference`` over ``link``, with poses from ``relay``.

    ``clock`` (monotonic s) and ``sleep`` time the sequencer; they must match the clock of the
    poses' ``receive_time_s`` and of the link (the defaults: ``time.monotonic``, ``time.sleep``).
    """

    def __init__(
        self,
        link: CrazyflieLink,
        relay: PoseRelay,
        controller: TubeController,
        log: FlightLogWriter,
        config: FlightConfig | None = None,
        clock: Callable[[], float] = time.monotonic,
        sleep: Callable[[float], None] = time.sleep,
    ) -> None:
        self._clock, self._sleep = clock, sleep  # a seam for tests: the sequencer's time
        # in real time a slice of waiting for the control step ends as soon as the step is done
        # (a sleep would send its command up to poll_s late); a test's clock sleeps its slices
        self._wait_step: Callable[[Future[Command], float], object] = (
            (lambda future, dt: futures.wait([future], timeout=dt))
            if sleep is time.sleep
            else (lambda future, dt: sleep(dt))
        )
        self.link = link
        self.relay = relay
        self.controller = controller
        self.log = log
        self.config = config or FlightConfig()
        self.monitor = SafetyMonitor(self.config.safety, t_start=self._clock())
        self.phase = FlightPhase.PREFLIGHT
        self.checks: list[Check] = []
        self.on_checks: Callable[[list[Check]], None] | None = None
        """Called with the pre-flight checks as soon as they are done (before take-off)."""
        self._requests = 0
        self._request_name = ""
        self._handling = SafetyAction.CONTINUE
        self._events_logged = 0
        self._k = 0
        self._t0 = self._clock()
        self._t_end: float | None = None
        self._errors: list[float] = []
        self._Z = controller.design.Z
        self._tracked: tuple[int, np.ndarray, Command, np.ndarray] | None = None
        self._w: list[np.ndarray] = []
        self._in_tube: list[bool] = []
        self._latencies: list[float] = []
        self._last_error = math.nan
        self._ground: np.ndarray | None = None
        self._g = controller.design.config.model.g
        self._ts = controller.design.ts
        self._worker: _StepWorker | None = None
        relay.link = link
        relay.on_accepted = self._on_accepted
        log.on_failure = lambda reason: self.monitor.log_failed(self._clock(), reason)

    def _on_accepted(self, pose: Pose, speed_mps: float) -> None:
        """The mocap thread: every accepted pose goes to the monitor (geofence, mocap timeout)."""
        self.monitor.observe_pose(pose.receive_time_s, pose.position, speed_mps)

    # --- checks -------------------------------------------------------------------------
    def preflight(self) -> list[Check]:
        """Battery, body visible, inside the geofence, reference inside it, design compatible,
        reference at rest at both ends, thrust map, supervisor, then the estimator start (reset
        after poses flow, agreement)."""
        cfg, checks = self.config, []
        deadline = self._clock() + cfg.telemetry_timeout_s
        while self.link.telemetry is None and self._clock() < deadline:
            self._sleep(0.01)
        tel = self.link.telemetry
        checks.append(
            Check(
                "battery",
                tel is not None and tel.vbat >= cfg.min_vbat_preflight,
                "no telemetry" if tel is None else f"{tel.vbat:.2f} V (need {cfg.min_vbat_preflight:.2f} V)",
            )
        )
        pose = self.relay.wait_fresh(self._clock(), 0.5)
        visible = pose is not None and pose.visible
        checks.append(Check("body visible", visible, "no frame" if pose is None else f"frame {pose.frame}"))
        inside = visible and pose is not None and cfg.safety.inside(pose.position)
        checks.append(
            Check(
                "inside geofence",
                inside,
                "n/a"
                if pose is None or not visible
                else "at " + ", ".join(f"{p:.2f}" for p in pose.position) + " m",
            )
        )
        if visible and pose is not None:
            self._ground = pose.position.copy()
        ref_pos = self.controller.reference.positions
        ref_inside = all(cfg.safety.inside(p) for p in ref_pos)
        checks.append(
            Check(
                "reference inside geofence",
                ref_inside,
                f"{len(ref_pos)} samples in {cfg.safety.fence_min}..{cfg.safety.fence_max}",
            )
        )
        try:
            check_compatible(self.controller.design, self.controller.reference)
            checks.append(
                Check("design and reference compatible", True, f"ts {self._ts} s, V_c^ref inside V_c")
            )
        except FlatmpcError as exc:
            checks.append(Check("design and reference compatible", False, str(exc)))
        checks.append(handover_check(self.controller.design, self.controller.reference))
        checks.extend(thrust_checks(self.link.config.thrust_map, self.controller.design.config.model))
        checks.append(supervisor_check(self.link, cfg.telemetry_timeout_s))
        checks.append(
            estimator_check(
                self.link,
                pose if visible else None,
                lambda: self.relay.last_visible,
                lambda: self.relay.forwarded,
                cfg.poses_before_reset,
                cfg.estimator_timeout_s,
                cfg.estimator_position_tol_m,
                cfg.estimator_yaw_tol_rad,
            )
        )
        for c in checks:
            logger.info("pre-flight %-32s %s  %s", c.name, "ok  " if c.ok else "FAIL", c.detail)
        self.checks = checks
        if self.on_checks is not None:
            self.on_checks(checks)
        return checks

    # --- one step -----------------------------------------------------------------------
    def _state(self, now: float) -> tuple[np.ndarray, float, Pose | None]:
        x, _ = self.relay.tracker.snapshot(now)
        pose = self.relay.latest
        psi = float(pose.euler[2]) if pose is not None and pose.visible else 0.0
        return x, psi, pose

    def _local_command(self, x: np.ndarray, psi: float, x_ref: np.ndarray, v_ref: np.ndarray) -> Command:
        """``v = v_ref + K (x - x_ref)`` scaled into ``V_c^in`` (eq. 7), then ``phi_psi`` (eq. 4)."""
        design = self.controller.design
        v = v_ref + design.K @ (x - x_ref)
        v = largest_step(np.zeros(3), v, design.V_in) * v  # V_in contains 0 (hover): shrink v toward it
        T, phi, theta = phi_psi(v, psi, self._g)
        nan6, nan3 = np.full(6, np.nan), np.full(3, np.nan)
        return Command(T=float(T), phi=float(phi), theta=float(theta), v=v, x_nominal=nan6, v_nominal=nan3)

    def _send(self, command: Command, pose: Pose | None, x: np.ndarray, x_ref: np.ndarray) -> None:
        if self.monitor.verdict.action is SafetyAction.STOP:
            return
        try:
            setpoint = self.link.set_command(command)
        except RadioError as exc:
            self.monitor.observe_radio(self._clock(), str(exc))
            return
        if setpoint is None:
            return
        if pose is not None:
            self._latencies.append(self.link.last_sent_at - pose.receive_time_s)
        self.relay.tracker.set_acceleration(np.asarray(command.v))
        self._write(command, setpoint, pose, x, x_ref, self.monitor.verdict)

    def _write(
        self,
        command: Command,
        setpoint: Setpoint | None,
        pose: Pose | None,
        x: np.ndarray,
        x_ref: np.ndarray,
        verdict: SafetyVerdict,
    ) -> None:
        pose_row = np.append(pose.position, pose.euler[2]) if pose is not None else np.full(4, np.nan)
        tel = self.link.telemetry
        telemetry = np.append(tel.vbat, tel.attitude) if tel is not None else np.full(4, np.nan)
        self.log.write(
            StepRecord(
                t=self._clock() - self._t0,
                k=self._k,
                phase=self.phase.value,
                pose=pose_row,
                estimate=x,
                reference=x_ref,
                command=command,
                setpoint=setpoint,
                safety_event=verdict.event.value,
                safety_action=verdict.action.name,
                telemetry=telemetry,
            )
        )
        self._k += 1

    def _log_new_events(self) -> None:
        """One row for every event not logged yet (STOPs included: no step follows them)."""
        events = list(self.monitor.events)
        nan6 = np.full(6, np.nan)
        while self._events_logged < len(events):
            event = events[self._events_logged]
            self._events_logged += 1
            command = Command(T=math.nan, phi=math.nan, theta=math.nan, v=np.full(3, np.nan))
            self._write(command, None, self.relay.latest, nan6, nan6, event)

    # --- safety -------------------------------------------------------------------------
    def _observe(self) -> SafetyAction:
        """Feed the monitor, act on a STOP at once, log new events; the latched action."""
        now = self._clock()
        self.monitor.observe_radio(now, self.link.error)
        tel = self.link.telemetry
        if tel is not None:
            self.monitor.observe_battery(tel.t, tel.vbat)
            if now - tel.t > self.config.telemetry_stale_s:
                self.monitor.observe_radio(now, f"no telemetry from the drone for {now - tel.t:.1f} s")
        if self.link.plan_reason == "watchdog":  # the stream's own watchdog took over
            self.monitor.control_stalled(now, self.config.watchdog_after_ts * self._ts)
        if self._requests:
            self.monitor.operator_request(now, self._requests, f"operator ({self._request_name})")
        verdict = self.monitor.check(now)
        if verdict.action is SafetyAction.STOP and self.phase is not FlightPhase.STOPPED:
            self.link.stop_motors()
            self.phase = FlightPhase.STOPPED
            logger.error("STOP: %s", verdict.reason)
        self._log_new_events()
        return verdict.action

    def _interrupted(self, action: SafetyAction) -> bool:
        """True when ``action`` is more drastic than what the sequence already does."""
        return action.value > self._handling.value

    def _wait_until(self, t: float, future: Future[Command] | None = None) -> SafetyAction:
        """Sleep until monotonic ``t`` (or ``future`` is done) in ``poll_s`` slices, checking
        safety; returns early only for an action more drastic than the one being handled."""
        action = self._observe()
        while not self._interrupted(action) and self._clock() < t:
            if future is not None and future.done():
                break
            dt = min(self.config.poll_s, max(0.0, t - self._clock()))
            if future is None:
                self._sleep(dt)
            else:
                self._wait_step(future, dt)
            action = self._observe()
        return action

    # --- phases -------------------------------------------------------------------------
    def _height(self, z: float) -> float:
        ground = 0.0 if self._ground is None else float(self._ground[2])
        return z - ground

    def _fly_segment(self, segment: _Segment, phase: FlightPhase) -> SafetyAction:
        """Fly ``segment`` with the local law; CONTINUE when done, else the interrupting action."""
        self.phase = phase
        start = self._clock()
        steps = math.ceil(segment.duration / self._ts)
        for i in range(steps + 1):
            action = self._wait_until(start + i * self._ts)
            if self._interrupted(action):
                return action
            pose = self.relay.wait_fresh(self._clock() - 1e-3, self.config.frame_wait_s)
            now = self._clock()
            x, psi, _ = self._state(now)
            if not np.all(np.isfinite(x)):
                continue  # no estimate: the monitor's mocap timeout decides
            x_ref, v_ref = segment.at(now - start)
            self._send(self._local_command(x, psi, x_ref, v_ref), pose, x, x_ref)
        return SafetyAction.CONTINUE

    def _mocap_gone(self, now: float) -> bool:
        x, check = self.relay.tracker.snapshot(now)
        gone = check.health is not MocapHealth.OK and check.outage_s > self.config.safety.mocap_timeout_s
        return gone or not np.all(np.isfinite(x))

    def _track(self) -> SafetyAction:
        self.phase = FlightPhase.TRACK
        reference, cfg = self.controller.reference, self.config
        self._worker = self._worker or _StepWorker()
        start = self._clock()
        for k in range(len(reference) + 1):
            action = self._wait_until(start + k * self._ts)
            if self._interrupted(action):
                return action
            pose = self.relay.wait_fresh(self._clock() - 1e-3, cfg.frame_wait_s)
            x, psi, _ = self._state(self._clock())
            if not np.all(np.isfinite(x)):
                continue  # no estimate: the monitor's mocap timeout decides
            t_step = self._clock()
            future = self._worker.submit(functools.partial(self.controller.step, x, psi, k))
            action = self._wait_until(t_step + cfg.stall_after_ts * self._ts, future)
            if not future.done():
                if not self._interrupted(action):
                    self.monitor.control_stalled(self._clock(), self._clock() - t_step)
                    action = self._observe()
                return action
            command = future.result()
            now = self._clock()
            self.monitor.observe_step_time(now, now - t_step, cfg.step_budget_ts * self._ts)
            self.monitor.observe_solver(now, command.status)
            if self._interrupted(self._observe()):
                return self.monitor.verdict.action
            x_ref, v_ref = self.controller.reference_at(k)
            self._check_tube(k, x - x_ref, command, v_ref)
            self._send(command, pose, x, x_ref)
            if pose is not None and pose.visible:
                self._last_error = float(np.linalg.norm(pose.position - x_ref[0::2]))
                self._errors.append(self._last_error)
        return SafetyAction.CONTINUE

    def _check_tube(self, k: int, x_tilde: np.ndarray, command: Command, v_ref: np.ndarray) -> None:
        """The honest one-step tube check and realized ``w`` of the step before ``k``, if it was ``k - 1``
        (:mod:`flatmpc.tube`, the same functions as :func:`flatmpc.simulate.run_episode`)."""
        if self._tracked is not None and self._tracked[0] == k - 1:
            _, x_prev, previous, v_ref_prev = self._tracked
            design = self.controller.design
            self._w.append(realized_w(design, x_prev, applied_tilde(previous, v_ref_prev), x_tilde))
            self._in_tube.append(in_tube(design, self._Z, previous, x_tilde))
        self._tracked = (k, x_tilde, command, v_ref)

    def tube_summary(self) -> tuple[int, int, float, float]:
        """``(tube_steps, tube_violations, w_max_ratio, w_outside_fraction)`` so far (``TUBE_KEYS``)."""
        ratio = w_ratio(np.array(self._w), self.controller.design.config.disturbance.w_max)
        return (
            len(self._in_tube),
            len(self._in_tube) - sum(self._in_tube),
            float(ratio.max()) if ratio.size else math.nan,
            float(np.mean(outside_w(ratio))) if ratio.size else math.nan,
        )

    def _land(self) -> None:
        """Controlled descent to the ground, stop after touchdown; open loop without mocap."""
        self._handling = max(self._handling, SafetyAction.LAND, key=lambda a: a.value)
        cfg = self.config
        now = self._clock()
        x, _, _ = self._state(now)
        if self.link.descending_open_loop or self._mocap_gone(now):
            self._blind_land()
            return
        self.phase = FlightPhase.LAND
        p0 = x[0::2]
        ground_z = p0[2] - self._height(p0[2])
        p1 = np.array([p0[0], p0[1], ground_z - cfg.land_sink_m])
        duration = max(cfg.land_s, MIN_JERK_PEAK_SPEED * float(p0[2] - p1[2]) / cfg.max_descent_mps)
        segment = _Segment(p0, p1, duration)
        start = self._clock()
        end = start + duration + cfg.touchdown_timeout_s
        down_since: float | None = None
        k = 0
        while True:
            action = self._wait_until(start + k * self._ts if down_since is None else now + cfg.poll_s)
            if self._interrupted(action):
                return
            if self.link.descending_open_loop:
                self._blind_land()
                return
            pose = self.relay.wait_fresh(self._clock() - 1e-3, cfg.frame_wait_s)
            now = self._clock()
            if self._mocap_gone(now):
                self._blind_land()
                return
            x, psi, _ = self._state(now)
            x_ref, v_ref = segment.at(now - start)
            if now >= start + k * self._ts:
                self._send(self._local_command(x, psi, x_ref, v_ref), pose, x, x_ref)
                k = max(k, math.floor((now - start) / self._ts)) + 1  # floor may round under k
            down_since = (down_since or now) if self._on_ground(float(x_ref[4]), ground_z, x) else None
            if down_since is not None and now - down_since >= cfg.touchdown_hold_s:
                logger.info("touchdown at %.3f m, vz %.2f m/s: motors off", x[4], x[5])
                break
            if now > end:
                logger.warning("no touchdown %.1f s after the landing: motors off", cfg.touchdown_timeout_s)
                break
        self.link.stop_motors()

    def _on_ground(self, z_ref: float, ground_z: float, x: np.ndarray) -> bool:
        """The touchdown test of one instant: the landing reference ``z_ref`` at or under the
        ground ``ground_z`` (m), the estimate ``x (6,)`` within ``touchdown_dz_m`` of the ground
        and ``|vz|`` at most ``touchdown_vz_mps``."""
        cfg = self.config
        return (
            z_ref <= ground_z
            and self._height(float(x[4])) <= cfg.touchdown_dz_m
            and abs(float(x[5])) <= cfg.touchdown_vz_mps
        )

    def _blind_land(self) -> None:
        """Open loop, flown by the stream (:func:`open_loop_descent` from the last height seen);
        the stream stops the motors when it has run its full time."""
        self.phase = FlightPhase.BLIND_LAND
        if not self.link.descending_open_loop:
            self.link.descend_open_loop(self._fallback_plan())
        while not self.link.plan_done.is_set() and self.link.streaming:
            if self._interrupted(self._wait_until(self._clock() + 0.05)):
                return

    def _fallback_plan(self) -> DescentPlan:
        """The open-loop descent from the last height seen (or the fence's top); any thread."""
        seen = self.relay.last_visible
        fence_top = self.config.safety.fence_max[2]
        height = self._height(float(seen.position[2])) if seen is not None else self._height(fence_top)
        climb = float(self.relay.tracker.snapshot(seen.receive_time_s)[0][5]) if seen is not None else 0.0
        logger.warning("open-loop landing from %.2f m, climbing at %.2f m/s", height, climb)
        return open_loop_descent(self.link.encode, max(height, 0.0), self._g, self.config, climb)

    @contextmanager
    def _signals(self) -> Iterator[None]:
        """SIGINT/SIGTERM -> counted operator requests (handlers only install on the main thread)."""
        if threading.current_thread() is not threading.main_thread():
            yield
            return

        def handler(signum: int, frame: FrameType | None) -> None:
            self.request_stop(signal.Signals(signum).name)

        previous = {sig: signal.signal(sig, handler) for sig in (signal.SIGINT, signal.SIGTERM)}
        try:
            yield
        finally:
            for sig, old in previous.items():
                signal.signal(sig, old)

    def request_stop(self, reason: str = "stop requested") -> None:
        """An operator request (thread-safe; acted on within ``poll_s``): the first lands, the
        second stops the motors."""
        self._request_name = reason
        self._requests += 1

    def status(self) -> FlightStatus:
        """What is happening now (any thread)."""
        events = self.monitor.events
        last = f"{events[-1].event.value}: {events[-1].action.name}" if events else ""
        tel = self.link.telemetry
        return FlightStatus(
            phase=self.phase.value,
            t_s=(self._t_end or self._clock()) - self._t0 if self.phase is not FlightPhase.PREFLIGHT else 0.0,
            error_m=self._last_error if self.phase is FlightPhase.TRACK else math.nan,
            setpoint_rate_hz=self.link.recent_rate_hz(),
            vbat=tel.vbat if tel is not None else math.nan,
            last_event=last,
        )

    def run(self) -> FlightResult:
        """Checks, then fly; always ends with the motors off. Raises FlightError on a failed check.

        The garbage collector's one full pass comes before the checks, on the ground
        (:func:`frozen_heap`).
        """
        with frozen_heap():
            return self._run()

    def _run(self) -> FlightResult:
        checks = self.preflight()
        failed = [c for c in checks if not c.ok]
        if failed:
            self.link.stop_motors()
            raise FlightError(
                "pre-flight checks failed: " + "; ".join(f"{c.name} ({c.detail})" for c in failed)
            )
        self._t0 = self._clock()
        self.monitor = SafetyMonitor(self.config.safety, t_start=self._t0)
        self.link.set_watchdog(self.config.watchdog_after_ts * self._ts, self._fallback_plan)
        with self._signals():
            try:
                self._sequence()
            finally:
                self.link.stop_motors()
                self._observe()
                self._t_end = self._clock()
                if self._worker is not None:
                    self._worker.close()
                    self._worker = None
        return self._result(checks, self._clock() - self._t0)

    def _sequence(self) -> None:
        x, _, _ = self._state(self._clock())
        start = self.controller.reference.x_ref[0][0::2]
        action = self._fly_segment(_Segment(x[0::2], start, self.config.takeoff_s), FlightPhase.TAKEOFF)
        if action is SafetyAction.CONTINUE:
            hold = _Segment(start, start, max(self.config.settle_s, 1e-3))
            action = self._fly_segment(hold, FlightPhase.TAKEOFF)
        if action is SafetyAction.CONTINUE:
            action = self._track()
        if action is SafetyAction.STOP or self.phase is FlightPhase.STOPPED:
            return
        self._land()
        if self.phase is not FlightPhase.STOPPED:
            self.phase = FlightPhase.DONE

    def _outcome(self) -> str:
        action = max((e.action.value for e in self.monitor.events), default=0)
        return {0: "done", 1: "landed", 2: "stopped"}[action]

    def _result(self, checks: list[Check], duration: float) -> FlightResult:
        stats = self.link.stats()
        lat = np.array(self._latencies) * 1e3
        errors = np.array(self._errors)
        tube_steps, tube_violations, w_max_ratio, w_outside_fraction = self.tube_summary()
        return FlightResult(
            rms_norm_m=float(np.sqrt(np.mean(errors**2))) if errors.size else math.nan,
            tube_steps=tube_steps,
            tube_violations=tube_violations,
            w_max_ratio=w_max_ratio,
            w_outside_fraction=w_outside_fraction,
            duration_s=duration,
            steps=self._k,
            setpoints_sent=stats.sent,
            setpoint_rate_hz=stats.rate_hz,
            setpoint_jitter_ms=stats.jitter_ms,
            setpoint_max_gap_ms=stats.max_gap_ms,
            latency_ms_median=float(np.median(lat)) if lat.size else math.nan,
            latency_ms_p99=float(np.percentile(lat, 99)) if lat.size else math.nan,
            safety_events=self.events_json(),
            outcome=self._outcome(),
            checks=checks,
            log_path=str(self.log.csv_path),
            log_cut_short=self.log.failure,
        )

    def events_json(self) -> list[dict[str, Any]]:
        """Every safety event as ``{"event", "action", "reason", "t_s"}``, ``t_s`` from take-off."""
        return [
            {
                "event": e.event.value,
                "action": e.action.name,
                "reason": e.reason,
                "t_s": None if e.t is None else e.t - self._t0,
            }
            for e in self.monitor.events
        ]


def flight_session(
    controller: TubeController,
    uri: str,
    open_source: Callable[[PoseRelay], Any],
    log_dir: str | Path,
    config: FlightConfig | None,
    radio: RadioConfig | None,
    sidecar: dict[str, Any],
    action: Callable[[Flight], _T],
) -> _T:
    """Open the pose source and the link, open the log, run ``action(flight)``, close all.

    The link's exit sends the stop setpoint whatever ``action`` did.
    """
    config = config or FlightConfig()
    radio = radio or RadioConfig()
    relay = PoseRelay(PoseTracker())
    with open_source(relay), CrazyflieLink(uri, radio) as link:
        log = FlightLogWriter(
            log_dir,
            {
                "design_hash": controller.design.content_hash,
                "reference": controller.reference.name,
                "backend": controller.backend,
                "design_config": asdict(controller.design.config),
                "flight_config": asdict(config),
                "radio_config": asdict(radio),
                **sidecar,
            },
        )
        flight = Flight(link, relay, controller, log, config)
        try:
            return action(flight)
        finally:
            log.close(
                {
                    "outcome": "preflight" if flight.phase is FlightPhase.PREFLIGHT else flight._outcome(),
                    "phase": flight.phase.value,
                    "checks": [asdict(c) for c in flight.checks],
                    "safety_events": flight.events_json(),
                    **dict(zip(TUBE_KEYS, flight.tube_summary(), strict=True)),
                }
            )


def qualisys_source(host: str, body: str, port: int, rate_hz: float) -> Callable[[PoseRelay], Any]:
    def open_source(relay: PoseRelay) -> QualisysPoseSource:
        return QualisysPoseSource(host, body, port=port, rate_hz=rate_hz, on_pose=relay)

    return open_source


def _hardware_session(
    controller: TubeController,
    uri: str,
    qtm_host: str,
    body: str,
    log_dir: str | Path,
    config: FlightConfig | None,
    radio: RadioConfig | None,
    qtm_port: int,
    qtm_rate_hz: float,
    action: Callable[[Flight], _T],
    **sidecar: Any,
) -> _T:
    """:func:`flight_session` against a real drone at ``uri`` and the QTM at ``qtm_host``."""
    source = qualisys_source(qtm_host, body, qtm_port, qtm_rate_hz)
    meta = {"uris": {"radio": uri, "qtm": f"{qtm_host}:{qtm_port}"}, "body": body, "simulated": False}
    return flight_session(controller, uri, source, log_dir, config, radio, meta | sidecar, action)


def check_hardware(
    controller: TubeController,
    uri: str,
    qtm_host: str,
    body: str,
    log_dir: str | Path,
    config: FlightConfig | None = None,
    radio: RadioConfig | None = None,
    *,
    qtm_port: int = QTM_DEFAULT_PORT,
    qtm_rate_hz: float = 100.0,
) -> list[Check]:
    """Connect to the drone and QTM and run the pre-flight checks, without taking off."""
    return _hardware_session(
        controller,
        uri,
        qtm_host,
        body,
        log_dir,
        config,
        radio,
        qtm_port,
        qtm_rate_hz,
        Flight.preflight,
        dry_run=True,
    )


def fly_hardware(
    controller: TubeController,
    uri: str,
    qtm_host: str,
    body: str,
    log_dir: str | Path,
    config: FlightConfig | None = None,
    radio: RadioConfig | None = None,
    *,
    qtm_port: int = QTM_DEFAULT_PORT,
    qtm_rate_hz: float = 100.0,
    on_ready: Callable[[Flight], None] | None = None,
) -> FlightResult:
    """Fly a real Crazyflie at ``uri`` with poses of ``body`` from the QTM at ``qtm_host``;
    ``on_ready(flight)`` runs just before (e.g. to show the checks and a status line)."""

    def fly(flight: Flight) -> FlightResult:
        if on_ready is not None:
            on_ready(flight)
        return flight.run()

    return _hardware_session(
        controller, uri, qtm_host, body, log_dir, config, radio, qtm_port, qtm_rate_hz, fly
    )
