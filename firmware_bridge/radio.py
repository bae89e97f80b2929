"""The radio link to a Crazyflie: connect, configure, stream setpoints, forward poses, read logs.

:class:`CrazyflieLink` wraps cflib's ``SyncCrazyflie`` for any URI (``radio://...``,
``udp://...``). cflib waits forever for a drone that does not answer, so every blocking step runs
under our own timeout and fails with a :class:`RadioError` that says what was awaited.

Connection sequence (all steps bounded in time):
  1. open the link and download the TOCs, then the parameter values;
  2. set ``stabilizer.estimator = 2`` (Kalman) and ``flightmode.stabModeYaw`` (yaw held at the
     absolute angle 0, see :mod:`firmware_bridge.wire`), waiting for the firmware's echo;
  3. send the zero setpoint (the thrust unlock) before any other setpoint;
  4. start a ``LogConfig`` with ``pm.vbat`` and ``stabilizer.roll/pitch/yaw``, and a second one
     with the drone's own estimate ``stateEstimate.x/y/z/yaw`` and ``supervisor.info`` (those of
     them the firmware has);
  5. start the streaming thread: it re-sends the latest setpoint at ``rate_hz`` (hold between the
     MPC steps of Algorithm 1), well inside the firmware's ``WATCHDOG_LEVEL_S``.

The Kalman reset is not part of the connection: the flight calls :meth:`CrazyflieLink.reset_estimator`
once poses flow to the drone, with the mocap yaw as the initial yaw.

A new command is sent at once from the caller's thread, so the delay from a control step to the
radio is one packet, and the stream's next send is rescheduled one period after it.

The stream's watchdog does not depend on the caller: when no fresh command came for
``command_timeout_s`` while a thrust is held, it stops re-sending the stale command and flies the
open-loop :class:`DescentPlan` it was given (level, a little under hover, for a bounded time), then
stops the motors. Leaving the context manager always ends as cflib's own sequences do
(``autonomous_sequence.py``, ``motion_commander.py``): the stop setpoint, then
``send_notify_setpoint_stop()`` (without it the firmware's supervisor, which still counts the drone
as flying after the stop, ends in "locked, reboot required" once the setpoints stop,
``supervisor_state_machine.c``), then the link is closed. cflib's ``Crazyflie.close_link()`` sends
a zero setpoint itself, which takes the commander back from notify-stop: so after a flight the
link waits until the supervisor no longer counts the drone as flying (``supervisor.info`` bit 4,
or ``IS_FLYING_HYSTERESIS_S`` if the firmware does not log it) before closing.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from enum import Enum
from types import TracebackType
from typing import Any

import cflib.crtp
import numpy as np
from cflib.crazyflie import Crazyflie
from cflib.crazyflie.log import LogConfig
from cflib.crazyflie.syncCrazyflie import SyncCrazyflie
from numpy.typing import ArrayLike

from firmware_bridge.errors import RadioError
from firmware_bridge.wire import (
    ESTIMATOR_KALMAN,
    LOG_PITCH,
    LOG_ROLL,
    LOG_VBAT,
    LOG_YAW,
    PARAM_ESTIMATOR,
    PARAM_YAW_MODE,
    WATCHDOG_LEVEL_S,
    ZERO_SETPOINT,
    Setpoint,
    SignMap,
    ThrustMap,
    YawMode,
    encode,
    log_attitude,
)
from flatmpc.command import Command
from flatmpc.errors import ConfigError

logger = logging.getLogger(__name__)

PARAM_KALMAN_RESET = "kalman.resetEstimation"
"""Writing 1 then 0 restarts the Kalman estimator (cflib examples do this after extpos starts)."""
PARAM_KALMAN_INITIAL_YAW = "kalman.initialYaw"
"""The yaw, rad, the Kalman estimator starts from at a reset (``kalman_core_params_defaults.h``:
0, i.e. the firmware assumes the drone faces +x)."""
LOG_ESTIMATE = ("stateEstimate.x", "stateEstimate.y", "stateEstimate.z", "stateEstimate.yaw")
"""The drone's own estimate: position m, yaw deg."""
LOG_SUPERVISOR_INFO = "supervisor.info"
"""The supervisor's bit field (``supervisor.c``; bits as cflib ``supervisor.py``)."""
SUPERVISOR_CAN_FLY_BIT = 3
SUPERVISOR_IS_FLYING_BIT = 4
SUPERVISOR_IS_LOCKED_BIT = 6
IS_FLYING_HYSTERESIS_S = 2.0
"""``IS_FLYING_HYSTERESIS_THRESHOLD`` (``supervisor.c``): the supervisor counts the drone as flying
this long after the motors went idle."""
LOG_PERIOD_RANGE_MS = (10, 2540)
"""A log block's period, ms (cflib ``LogConfig`` packs ``period / 10`` in one byte)."""


@dataclass(frozen=True)
class DescentPlan:
    """An open-loop descent the stream flies on its own, then motors off.

    Attributes:
        segments: ``(until_s, setpoint)``: each setpoint is held until ``until_s`` s after the
            plan started; the motors stop after the last.
    """

    segments: tuple[tuple[float, Setpoint], ...]

    def at(self, t: float) -> Setpoint | None:
        """The setpoint ``t`` s after the start, or None once the plan is over."""
        for until, setpoint in self.segments:
            if t < until:
                return setpoint
        return None


@dataclass(frozen=True)
class DroneEstimate:
    """The drone's own state, from its second log block.

    Attributes:
        t: host time of arrival, ``time.monotonic()`` s.
        position: ``stateEstimate.x/y/z``, m, shape (3,), or None if not logged.
        yaw: ``stateEstimate.yaw`` in rad, or None if not logged.
        supervisor_info: ``supervisor.info`` bit field, or None if not logged.
    """

    t: float
    position: np.ndarray | None
    yaw: float | None
    supervisor_info: int | None


class PoseForwarding(Enum):
    """How the mocap pose reaches the drone's estimator."""

    NONE = "none"
    EXTPOS = "extpos"
    """Position only (``send_extpos``): the drone's yaw stays its own gyro estimate."""
    EXTPOSE = "extpose"
    """Position and quaternion (``send_extpose``): the drone's yaw is the mocap yaw."""


@dataclass(frozen=True)
class RadioConfig:
    """Settings of the link.

    Attributes:
        rate_hz: setpoint streaming rate, Hz (default 100; must keep the period well under the
            firmware's 500 ms watchdog).
        connect_timeout_s: bound on opening the link and downloading the TOCs, s.
        param_timeout_s: bound on the parameter download and on each write's echo, s.
        estimator: value of ``stabilizer.estimator`` (2 = Kalman).
        yaw_mode: value of ``flightmode.stabModeYaw``.
        reset_estimator: the flight pulses ``kalman.resetEstimation`` in its pre-flight (once poses
            flow, with the mocap yaw as ``kalman.initialYaw``).
        unlock_count: zero setpoints sent before anything else (the thrust unlock).
        arm: send the supervisor's arming request before the unlock (firmware that requires
            arming, e.g. the brushless Crazyflie; the 2.1 brushed auto-arms by default).
        log_period_ms: period of the battery/attitude log block, ms.
        pose_forwarding: extpos, extpose or nothing.
        thrust_map: normalized thrust -> u16 (see :class:`firmware_bridge.wire.ThrustMap`).
        signs: paper angles -> cflib arguments.
    """

    rate_hz: float = 100.0
    connect_timeout_s: float = 10.0
    param_timeout_s: float = 5.0
    estimator: int = ESTIMATOR_KALMAN
    yaw_mode: YawMode = YawMode.ANGLE
    reset_estimator: bool = True
    unlock_count: int = 3
    arm: bool = False
    log_period_ms: int = 100
    pose_forwarding: PoseForwarding = PoseForwarding.EXTPOSE
    thrust_map: ThrustMap = field(default_factory=ThrustMap)
    signs: SignMap = field(default_factory=SignMap)

    def __post_init__(self) -> None:
        if not (self.rate_hz > 0 and 1.0 / self.rate_hz <= WATCHDOG_LEVEL_S / 5):
            raise ConfigError(
                f"RadioConfig.rate_hz = {self.rate_hz}: the period must be at most a fifth of "
                f"the firmware's {WATCHDOG_LEVEL_S * 1000:.0f} ms watchdog (rate >= "
                f"{5 / WATCHDOG_LEVEL_S:.0f} Hz)"
            )
        lo, hi = LOG_PERIOD_RANGE_MS
        if not lo <= self.log_period_ms <= hi:
            raise ConfigError(f"RadioConfig.log_period_ms must be in [{lo}, {hi}] ms")
        if self.connect_timeout_s <= 0 or self.param_timeout_s <= 0:
            raise ConfigError("RadioConfig timeouts must be positive")
        if self.unlock_count < 1:
            raise ConfigError("RadioConfig.unlock_count must be at least 1")


@dataclass(frozen=True)
class Telemetry:
    """The drone's own view, from its log block.

    Attributes:
        t: host time of arrival, ``time.monotonic()`` s.
        vbat: battery voltage, V.
        attitude: ``[phi, theta, psi]`` in the paper's convention, rad, shape (3,).
    """

    t: float
    vbat: float
    attitude: np.ndarray


@dataclass(frozen=True)
class StreamStats:
    """Achieved setpoint stream.

    Attributes:
        sent: setpoints sent (unlock included).
        rate_hz: setpoints per second of the flight's stream (:meth:`CrazyflieLink.stats`).
        period_ms_mean, jitter_ms: mean and standard deviation of the send intervals, ms.
        max_gap_ms: largest interval, ms.
        latency_ms_median, latency_ms_p99: delay from :meth:`CrazyflieLink.set_command` being
            called to its packet being handed to the link, ms.
    """

    sent: int
    rate_hz: float
    period_ms_mean: float
    jitter_ms: float
    max_gap_ms: float
    latency_ms_median: float
    latency_ms_p99: float


def _first_lines(message: str, n: int = 2) -> str:
    """cflib's error messages carry a traceback: keep up to ``n`` non-empty lines before it."""
    lines: list[str] = []
    for line in message.splitlines():
        if line.startswith("Traceback") or len(lines) == n:
            break
        if line.strip():
            lines.append(line.strip())
    return "; ".join(lines)


def _in_toc(toc: Any, complete_name: str) -> bool:
    """True if a cflib TOC holds ``group.name`` (without cflib's warning when it does not)."""
    group, _, name = complete_name.partition(".")
    return name in toc.toc.get(group, {})


def init_drivers_once() -> None:
    """cflib's ``init_drivers`` appends its drivers again on every call."""
    if not cflib.crtp.CLASSES:
        cflib.crtp.init_drivers()


class CrazyflieLink:
    """One Crazyflie over cflib; a context manager that always stops the motors on exit."""

    def __init__(self, uri: str, config: RadioConfig | None = None) -> None:
        self.uri = uri
        self.config = config or RadioConfig()
        self._cf: Crazyflie | None = None
        self._scf: SyncCrazyflie | None = None
        self._log: LogConfig | None = None
        self._lock = threading.Lock()
        self._wake = threading.Event()
        self._thread: threading.Thread | None = None
        self._streaming = False
        self._setpoint = ZERO_SETPOINT
        self._next_due = 0.0
        self._send_times: list[float] = []
        self._latencies: list[float] = []
        self._telemetry: Telemetry | None = None
        self._error: str | None = None
        self._stopped = False
        self._flew = False
        self._flight_from = 0  # index in _send_times of the first setpoint with thrust
        self.motors_stopped_at: float | None = None
        """``time.monotonic()`` of the stop setpoint, or None."""
        self._estimate: DroneEstimate | None = None
        self._estimate_log: LogConfig | None = None
        self._fresh_at = math.inf
        self._command_timeout_s = math.inf
        self._fallback: Callable[[], DescentPlan] | None = None
        self._plan: DescentPlan | None = None
        self._plan_start = 0.0
        self.plan_started_at: float | None = None
        """``time.monotonic()`` when the stream started an open-loop descent, or None."""
        self.plan_reason: str | None = None
        """Why the stream started it: ``"watchdog"`` (no fresh command) or ``"requested"``."""
        self.plan_done = threading.Event()
        """Set when an open-loop descent has run its full time and stopped the motors."""

    # --- connection ---------------------------------------------------------------------
    def connect(self) -> None:
        """Open, configure, unlock and start streaming; raises :class:`RadioError` on failure."""
        if self._scf is not None:
            raise RadioError(f"the link to {self.uri} is already open")
        init_drivers_once()
        self._cf = Crazyflie(rw_cache=None)
        self._scf = SyncCrazyflie(self.uri, cf=self._cf)
        self._cf.connection_lost.add_callback(self._on_connection_lost)
        try:
            self._open_link()
            self._await(self._scf.is_params_updated, self.config.param_timeout_s, "the parameter values")
            self._configure()
            self._unlock()
            self._start_log()
            self._start_stream()
        except BaseException:
            self.close()
            raise
        logger.info("connected to %s", self.uri)

    def _open_link(self) -> None:
        assert self._scf is not None and self._cf is not None
        failure: list[BaseException] = []

        def target() -> None:
            try:
                assert self._scf is not None
                self._scf.open_link()
            except Exception as exc:  # cflib raises bare Exception with its message
                failure.append(exc)

        thread = threading.Thread(target=target, name="cflib-open-link", daemon=True)
        thread.start()
        thread.join(self.config.connect_timeout_s)
        if thread.is_alive():
            message = (
                f"no answer from the Crazyflie at {self.uri} within "
                f"{self.config.connect_timeout_s:g} s (is it powered, in range, and is the URI "
                "right?)"
            )
            # Release cflib's blocked open_link through its public failure callback.
            self._cf.connection_failed.call(self.uri, message)
            thread.join(1.0)
            raise RadioError(message)
        if failure:
            raise RadioError(
                f"cannot connect to the Crazyflie at {self.uri}: {_first_lines(str(failure[0]))}"
            )

    def _await(self, condition: Callable[[], bool], timeout: float, what: str) -> None:
        deadline = time.monotonic() + timeout
        while not condition():
            if self._error is not None:
                raise RadioError(f"link to {self.uri} lost while waiting for {what}: {self._error}")
            if time.monotonic() > deadline:
                raise RadioError(f"the Crazyflie at {self.uri} did not send {what} within {timeout:g} s")
            time.sleep(0.002)

    def _set_param(self, name: str, value: float) -> None:
        """Write a parameter and wait for the firmware's echo of that value."""
        assert self._cf is not None
        if self._cf.param.toc.get_element_by_complete_name(name) is None:
            raise RadioError(f"the Crazyflie at {self.uri} has no parameter {name}")
        echoed = threading.Event()

        def on_update(complete_name: str, value_s: str) -> None:
            if math.isclose(float(value_s), value, rel_tol=1e-6, abs_tol=1e-9):
                echoed.set()

        group, short = name.split(".")
        self._cf.param.add_update_callback(group=group, name=short, cb=on_update)
        try:
            self._cf.param.set_value(name, value)
            if not echoed.wait(self.config.param_timeout_s):
                raise RadioError(
                    f"the Crazyflie at {self.uri} did not confirm {name} = {value} "
                    f"within {self.config.param_timeout_s:g} s"
                )
        finally:
            self._cf.param.remove_update_callback(group=group, name=short, cb=on_update)
        logger.info("param %s = %s", name, value)

    def _configure(self) -> None:
        self._set_param(PARAM_ESTIMATOR, self.config.estimator)
        self._set_param(PARAM_YAW_MODE, int(self.config.yaw_mode))

    def has_param(self, name: str) -> bool:
        """True if the firmware's parameter TOC holds ``name``."""
        return self._cf is not None and _in_toc(self._cf.param.toc, name)

    def reset_estimator(self, initial_yaw_rad: float) -> None:
        """Restart the Kalman estimator from ``initial_yaw_rad`` (``kalman.initialYaw``, if the
        firmware has it). Call once poses flow to the drone."""
        if self.has_param(PARAM_KALMAN_INITIAL_YAW):
            self._set_param(PARAM_KALMAN_INITIAL_YAW, float(initial_yaw_rad))
        self._set_param(PARAM_KALMAN_RESET, 1)
        self._set_param(PARAM_KALMAN_RESET, 0)

    def _unlock(self) -> None:
        """The firmware ignores thrust until it gets a zero-thrust setpoint: send it first."""
        assert self._cf is not None
        if self.config.arm:
            self._cf.supervisor.send_arming_request(True)
        period = 1.0 / self.config.rate_hz
        for _ in range(self.config.unlock_count):
            self._send(ZERO_SETPOINT)
            time.sleep(period)

    def _start_log(self) -> None:
        assert self._cf is not None
        log = LogConfig(name="flatmpc", period_in_ms=self.config.log_period_ms)
        for name in (LOG_VBAT, LOG_ROLL, LOG_PITCH, LOG_YAW):
            log.add_variable(name, "float")
        try:
            self._cf.log.add_config(log)
        except (KeyError, AttributeError) as exc:
            raise RadioError(f"cannot log from the Crazyflie at {self.uri}: {exc}") from exc
        log.data_received_cb.add_callback(self._on_log)
        log.start()
        if self._log is None:
            self._cf.connected.add_callback(self._on_setup_again)
        self._log = log
        names = [n for n in (*LOG_ESTIMATE, LOG_SUPERVISOR_INFO) if _in_toc(self._cf.log.toc, n)]
        if not names:
            return
        estimate = LogConfig(name="flatmpc-estimate", period_in_ms=self.config.log_period_ms)
        for name in names:
            estimate.add_variable(name, "uint16_t" if name == LOG_SUPERVISOR_INFO else "float")
        try:
            self._cf.log.add_config(estimate)
        except (KeyError, AttributeError) as exc:
            raise RadioError(f"cannot log from the Crazyflie at {self.uri}: {exc}") from exc
        estimate.data_received_cb.add_callback(self._on_estimate)
        estimate.start()
        self._estimate_log = estimate

    def _on_setup_again(self, uri: str) -> None:
        """cflib re-ran its connection setup (a link-source reply it did not expect makes it
        do so), which resets the firmware's log blocks: create ours again."""
        if self._log is None or not self._streaming:
            return
        logger.warning("cflib set the link to %s up again; restarting the log block", uri)
        try:
            self._start_log()
        except RadioError as exc:
            self._error = str(exc)

    def _on_log(self, timestamp: int, data: dict[str, float], logconf: LogConfig) -> None:
        try:
            values = [float(data[n]) for n in (LOG_VBAT, LOG_ROLL, LOG_PITCH, LOG_YAW)]
        except (KeyError, TypeError, ValueError):
            return
        if not all(math.isfinite(v) for v in values):
            logger.warning("discarding non-finite log data %s", data)
            return
        attitude = np.array(log_attitude(values[1], values[2], values[3]))
        self._telemetry = Telemetry(t=time.monotonic(), vbat=values[0], attitude=attitude)

    def _on_estimate(self, timestamp: int, data: dict[str, float], logconf: LogConfig) -> None:
        try:
            pos = [float(data[n]) for n in LOG_ESTIMATE[:3]] if LOG_ESTIMATE[0] in data else None
            yaw = math.radians(float(data[LOG_ESTIMATE[3]])) if LOG_ESTIMATE[3] in data else None
            info = int(data[LOG_SUPERVISOR_INFO]) if LOG_SUPERVISOR_INFO in data else None
        except (TypeError, ValueError):
            return
        position = np.array(pos) if pos is not None else None
        self._estimate = DroneEstimate(time.monotonic(), position, yaw, info)

    def _on_connection_lost(self, uri: str, message: str) -> None:
        self._error = _first_lines(message) or "link lost"
        logger.error("link to %s lost: %s", uri, self._error)

    # --- streaming ----------------------------------------------------------------------
    def _send(self, setpoint: Setpoint) -> None:
        """Hand one setpoint to cflib (caller holds no lock or ``self._lock``)."""
        assert self._cf is not None
        self._cf.commander.send_setpoint(setpoint.roll_deg, setpoint.pitch_deg, setpoint.yaw, setpoint.thrust)
        now = time.monotonic()
        if setpoint.thrust > 0 and not self._flew:
            self._flew, self._flight_from = True, len(self._send_times)
        self._send_times.append(now)
        self._next_due = now + 1.0 / self.config.rate_hz

    def _start_stream(self) -> None:
        self._streaming = True
        self._thread = threading.Thread(target=self._stream, name="setpoint-stream", daemon=True)
        self._thread.start()

    def _stream(self) -> None:
        while self._streaming:
            delay = self._next_due - time.monotonic()
            if delay > 0:
                self._wake.wait(delay)
                self._wake.clear()
                continue
            plan_over = False
            with self._lock:
                if not self._streaming:
                    return
                now = time.monotonic()
                if (
                    self._plan is None
                    and self._fallback is not None
                    and self._setpoint.thrust > 0
                    and now - self._fresh_at > self._command_timeout_s
                ):
                    logger.error(
                        "no fresh command for %.0f ms: open-loop descent", (now - self._fresh_at) * 1e3
                    )
                    self._start_plan(self._fallback(), "watchdog", now)
                if self._plan is not None:
                    setpoint = self._plan.at(now - self._plan_start)
                    plan_over = setpoint is None
                    if setpoint is not None:
                        self._setpoint = setpoint
                if not plan_over:
                    try:
                        self._send(self._setpoint)
                    except Exception as exc:  # cflib reports link errors as bare exceptions
                        self._error = self._error or f"send failed: {exc}"
                        logger.error("setpoint stream stopped: %s", exc)
                        self._streaming = False
            if plan_over:
                self.stop_motors()
                self.plan_done.set()
                return

    def _start_plan(self, plan: DescentPlan, reason: str, now: float) -> None:
        """Caller holds ``self._lock``."""
        self._plan, self._plan_start = plan, now
        self.plan_started_at, self.plan_reason = now, reason

    def set_watchdog(self, timeout_s: float, fallback: Callable[[], DescentPlan]) -> None:
        """Arm the stream's watchdog: no fresh command for ``timeout_s`` s while a thrust is held
        makes it fly ``fallback()`` (called on the stream thread: keep it quick)."""
        with self._lock:
            self._command_timeout_s, self._fallback = timeout_s, fallback
            self._fresh_at = time.monotonic()

    def descend_open_loop(self, plan: DescentPlan) -> None:
        """Fly ``plan`` from the stream now (e.g. without mocap); :attr:`plan_done` when over."""
        with self._lock:
            if self._plan is None:
                self._start_plan(plan, "requested", time.monotonic())
        self._wake.set()

    @property
    def descending_open_loop(self) -> bool:
        """True while (or after) the stream flies a :class:`DescentPlan`."""
        return self._plan is not None

    def encode(self, command: Command) -> Setpoint:
        """The setpoint this link sends for ``command`` (its thrust map and signs)."""
        return encode(command, self.config.thrust_map, self.config.signs)

    def set_command(self, command: Command) -> Setpoint | None:
        """Encode ``command``, send it now, and hold it in the stream until the next one.

        Returns None (nothing sent) while the stream flies an open-loop descent: it keeps it.

        Raises:
            RadioError: the link is not streaming (closed, stopped or broken).
        """
        t_call = time.monotonic()
        setpoint = self.encode(command)
        with self._lock:
            if not self._streaming:
                raise RadioError(
                    f"the link to {self.uri} is not streaming" + (f": {self._error}" if self._error else "")
                )
            if self._plan is not None:
                return None
            self._setpoint = setpoint
            self._fresh_at = t_call
            self._send(setpoint)
            self._latencies.append(self._send_times[-1] - t_call)
        return setpoint

    def send_pose(self, position: ArrayLike, quaternion: ArrayLike | None) -> None:
        """Forward a mocap pose: position m (3,), quaternion ``[qx, qy, qz, qw]`` (4,) or None.

        With ``PoseForwarding.EXTPOSE`` and no quaternion, the position alone is sent.
        """
        mode = self.config.pose_forwarding
        if mode is PoseForwarding.NONE or self._cf is None or self._stopped:
            return
        pos = [float(v) for v in np.asarray(position, dtype=float).reshape(3)]
        if not all(math.isfinite(v) for v in pos):
            return
        if mode is PoseForwarding.EXTPOSE and quaternion is not None:
            quat = np.asarray(quaternion, dtype=float).reshape(4)
            self._cf.extpos.send_extpose(*pos, *(float(q) for q in quat))
        else:
            self._cf.extpos.send_extpos(*pos)

    def stop_motors(self) -> None:
        """Stop streaming, send the stop setpoint (motors off), then notify-setpoint-stop as
        cflib's sequences do (else the supervisor locks the drone). Idempotent; never raises."""
        with self._lock:
            self._streaming = False
            self._wake.set()
            if self._stopped:
                return
            self._stopped = True
            self.motors_stopped_at = time.monotonic()
            if self._cf is not None and self._cf.link is not None:
                try:
                    for _ in range(3):
                        self._cf.commander.send_stop_setpoint()
                    self._cf.commander.send_notify_setpoint_stop()
                except Exception as exc:  # a dead link must not hide the original error
                    logger.error("stop setpoint not sent: %s", exc)
        if self._thread is not None and self._thread is not threading.current_thread():
            self._thread.join(1.0)

    # --- state --------------------------------------------------------------------------
    @property
    def telemetry(self) -> Telemetry | None:
        """The latest log sample, or None before the first."""
        return self._telemetry

    @property
    def estimate(self) -> DroneEstimate | None:
        """The drone's own estimate and supervisor bits, or None (not logged, or no sample yet)."""
        return self._estimate

    @property
    def logs_estimate(self) -> bool:
        """True if the firmware logs ``stateEstimate.*`` (the second log block has it)."""
        return self._estimate_log is not None and any(
            v.name == LOG_ESTIMATE[0] for v in self._estimate_log.variables
        )

    @property
    def logs_supervisor(self) -> bool:
        """True if the firmware logs ``supervisor.info``."""
        return self._estimate_log is not None and any(
            v.name == LOG_SUPERVISOR_INFO for v in self._estimate_log.variables
        )

    @property
    def error(self) -> str | None:
        """The link error cflib reported, or None while the link is healthy."""
        return self._error

    @property
    def last_sent_at(self) -> float:
        """``time.monotonic()`` of the last setpoint handed to the link, s (nan before any)."""
        with self._lock:
            return self._send_times[-1] if self._send_times else math.nan

    @property
    def streaming(self) -> bool:
        """True while setpoints are streamed."""
        return self._streaming

    def recent_rate_hz(self, window_s: float = 1.0) -> float:
        """Setpoints sent over the last ``window_s`` s, per second."""
        now = time.monotonic()
        with self._lock:
            tail = self._send_times[-int(window_s * self.config.rate_hz * 3) :]
        recent = sum(1 for t in tail if now - t <= window_s)
        return recent / window_s

    def stats(self) -> StreamStats:
        """Rate, jitter and latency of the setpoints sent so far: ``sent`` counts them all, the
        intervals are those of the flight's stream, from the first setpoint with thrust on (the
        unlock and the zero setpoints of the pre-flight move no motor), or of all if none had any."""
        with self._lock:
            count = len(self._send_times)
            times = np.array(self._send_times[self._flight_from :])
            latencies = np.array(self._latencies) * 1e3
        gaps = np.diff(times) * 1e3 if times.size > 1 else np.zeros(1)
        duration = times[-1] - times[0] if times.size > 1 else 0.0
        return StreamStats(
            sent=count,
            rate_hz=(times.size - 1) / duration if duration > 0 else 0.0,
            period_ms_mean=float(gaps.mean()),
            jitter_ms=float(gaps.std()),
            max_gap_ms=float(gaps.max()),
            latency_ms_median=float(np.median(latencies)) if latencies.size else math.nan,
            latency_ms_p99=float(np.percentile(latencies, 99)) if latencies.size else math.nan,
        )

    # --- shutdown -----------------------------------------------------------------------
    def _wait_not_flying(self) -> None:
        """After a flight, until the supervisor no longer counts the drone as flying (bounded)."""
        stopped = self.motors_stopped_at
        if not self._flew or stopped is None or self._error is not None or self._scf is None:
            return
        deadline = stopped + IS_FLYING_HYSTERESIS_S + 0.5
        while time.monotonic() < deadline and self._error is None:
            est = self._estimate
            if self.logs_supervisor and est is not None and est.t > stopped + 0.1:
                if (
                    est.supervisor_info is not None
                    and not est.supervisor_info >> SUPERVISOR_IS_FLYING_BIT & 1
                ):
                    return
            elif not self.logs_supervisor and time.monotonic() > stopped + IS_FLYING_HYSTERESIS_S + 0.1:
                return
            time.sleep(0.02)

    def close(self) -> None:
        """Stop the motors (stop, notify-stop), wait until the supervisor no longer counts the
        drone as flying, stop the threads, close the link. Never raises."""
        self.stop_motors()
        self._wait_not_flying()
        for log in (self._log, self._estimate_log):
            if log is not None:
                try:
                    log.stop()
                except Exception as exc:
                    logger.debug("log stop failed: %s", exc)
        self._log = self._estimate_log = None
        if self._scf is not None:
            try:
                self._scf.close_link()
            except Exception as exc:
                logger.error("closing %s failed: %s", self.uri, exc)
            self._scf = None

    def __enter__(self) -> CrazyflieLink:
        self.connect()
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()
