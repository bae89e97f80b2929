"""The flight's safety monitor: pure logic that turns observations into a latched safe action.

:class:`SafetyMonitor` is fed observations with their host time (no clock, no I/O of its own)
from any thread (it holds a lock), and :meth:`SafetyMonitor.check` returns the verdict. The
verdict latches: a later event can only make the action more drastic (LAND -> STOP), never clear
it. Every event kind is recorded once in :attr:`SafetyMonitor.events` when it first happens, also
when it does not change the action (e.g. the mocap lost during a landing for a low battery).

Events and their responses (``EVENT_ACTIONS``); LAND is a controlled descent at a bounded rate
(with mocap: a descent segment from where the drone is; without: open loop, level, a little under
hover, for a computed time), then the motors stop on the ground:

- ``MOCAP_LOST`` -> LAND: no accepted pose for ``mocap_timeout_s`` (open-loop landing).
- ``GEOFENCE`` -> LAND: ``fence_frames`` accepted poses in a row outside the box, by at most
  ``fence_stop_margin_m``.
- ``FLYAWAY`` -> STOP: an accepted pose more than ``fence_stop_margin_m`` outside the box
  (``fence_frames`` in a row), or faster than ``max_speed_mps``: cut the motors before the drone
  leaves the safe volume (a drop from lab heights is what the net and the airframe are made for).
- ``SOLVER_FAILURES`` -> LAND: ``max_solver_failures`` non-optimal solves in a row (eqs. 22-23);
  each already used the documented fallback command, a streak means the tube is lost.
- ``CONTROL_STALL`` -> LAND: a control step not done within its deadline, or ``max_overruns``
  steps in a row over their time budget (a solver too slow for ``ts``).
- ``RADIO_ERROR`` -> STOP: the link reported an error or the drone went mute; we try the stop
  setpoint, and the firmware's own watchdog levels out after 0.5 s and stops after 2 s.
- ``LOW_BATTERY`` -> LAND: ``pm.vbat`` under ``min_vbat`` (3.2 V; the firmware's low-power
  shutdown starts at 3.0 V) for ``battery_hold_s``.
- ``OPERATOR_LAND`` -> LAND: the first Ctrl-C / SIGTERM.
- ``OPERATOR_STOP`` -> STOP: a second Ctrl-C / SIGTERM.
- ``LOG_FAILURE`` -> LAND: the flight log cannot be written (e.g. a full disk).
"""

from __future__ import annotations

import math
import threading
from dataclasses import dataclass
from enum import Enum

import numpy as np
from numpy.typing import ArrayLike

from firmware_bridge.errors import SafetyConfigError
from flatmpc.status import SolveStatus


class SafetyAction(Enum):
    """What the flight does about an event; ordered by severity."""

    CONTINUE = 0
    LAND = 1
    STOP = 2


class SafetyEvent(Enum):
    """Why the flight is ending early."""

    NONE = "none"
    MOCAP_LOST = "mocap_lost"
    GEOFENCE = "geofence"
    FLYAWAY = "flyaway"
    SOLVER_FAILURES = "solver_failures"
    CONTROL_STALL = "control_stall"
    RADIO_ERROR = "radio_error"
    LOW_BATTERY = "low_battery"
    OPERATOR_LAND = "operator_land"
    OPERATOR_STOP = "operator_stop"
    LOG_FAILURE = "log_failure"


EVENT_ACTIONS: dict[SafetyEvent, SafetyAction] = {
    SafetyEvent.NONE: SafetyAction.CONTINUE,
    SafetyEvent.MOCAP_LOST: SafetyAction.LAND,
    SafetyEvent.GEOFENCE: SafetyAction.LAND,
    SafetyEvent.FLYAWAY: SafetyAction.STOP,
    SafetyEvent.SOLVER_FAILURES: SafetyAction.LAND,
    SafetyEvent.CONTROL_STALL: SafetyAction.LAND,
    SafetyEvent.RADIO_ERROR: SafetyAction.STOP,
    SafetyEvent.LOW_BATTERY: SafetyAction.LAND,
    SafetyEvent.OPERATOR_LAND: SafetyAction.LAND,
    SafetyEvent.OPERATOR_STOP: SafetyAction.STOP,
    SafetyEvent.LOG_FAILURE: SafetyAction.LAND,
}


@dataclass(frozen=True)
class SafetyConfig:
    """Thresholds of the monitor.

    Attributes:
        mocap_timeout_s: longest tolerated time without an accepted pose, s.
        fence_min, fence_max: corners ``(x, y, z)`` of the geofence box, m.
        fence_stop_margin_m: a breach deeper than this stops the motors; a shallower one lands, m.
        fence_frames: consecutive accepted poses outside the box that make a breach.
        max_speed_mps: estimated speed above which the drone is flying away, m/s.
        max_solver_failures: non-optimal solves in a row that end the flight.
        max_overruns: control steps in a row over their time budget that end the flight.
        min_vbat: battery voltage under which the flight lands, V.
        battery_hold_s: how long the voltage must stay low, s (ignores sag spikes).
    """

    mocap_timeout_s: float = 0.2
    fence_min: tuple[float, float, float] = (-1.5, -1.5, -0.1)
    fence_max: tuple[float, float, float] = (1.5, 1.5, 2.0)
    fence_stop_margin_m: float = 0.25
    fence_frames: int = 3
    max_speed_mps: float = 3.0
    max_solver_failures: int = 5
    max_overruns: int = 5
    min_vbat: float = 3.2
    battery_hold_s: float = 1.0

    def __post_init__(self) -> None:
        if not self.mocap_timeout_s > 0:
            raise SafetyConfigError(f"mocap_timeout_s must be > 0, got {self.mocap_timeout_s}")
        if (
            len(self.fence_min) != 3
            or len(self.fence_max) != 3
            or any(lo >= hi for lo, hi in zip(self.fence_min, self.fence_max, strict=True))
        ):
            raise SafetyConfigError(
                f"the geofence needs fence_min < fence_max on x, y, z, got {self.fence_min} "
                f"and {self.fence_max}"
            )
        if self.fence_stop_margin_m < 0 or self.fence_frames < 1 or not self.max_speed_mps > 0:
            raise SafetyConfigError("fence_stop_margin_m >= 0, fence_frames >= 1, max_speed_mps > 0 needed")
        if self.max_solver_failures < 1 or self.max_overruns < 1:
            raise SafetyConfigError("max_solver_failures and max_overruns must be at least 1")
        if self.battery_hold_s < 0:
            raise SafetyConfigError("battery_hold_s must be >= 0")

    def breach(self, position: ArrayLike) -> float:
        """How far ``position (3,)`` m is outside the geofence box, m (0 inside, bounds included)."""
        p = np.asarray(position, dtype=float).reshape(3)
        below = np.array(self.fence_min) - p
        above = p - np.array(self.fence_max)
        return float(max(0.0, below.max(), above.max()))

    def inside(self, position: ArrayLike) -> bool:
        """True when ``position (3,)`` m is inside the geofence box (bounds included)."""
        return self.breach(position) == 0.0


@dataclass(frozen=True)
class SafetyVerdict:
    """The monitor's answer: the latched event, its action, a reason for people, and when."""

    event: SafetyEvent
    action: SafetyAction
    reason: str
    t: float | None = None

    @property
    def ok(self) -> bool:
        """True while nothing has happened."""
        return self.action is SafetyAction.CONTINUE


OK = SafetyVerdict(SafetyEvent.NONE, SafetyAction.CONTINUE, "")


class SafetyMonitor:
    """Latches the first (or most drastic) safety event of a flight; thread-safe."""

    def __init__(self, config: SafetyConfig | None = None, t_start: float = 0.0) -> None:
        self.config = config or SafetyConfig()
        self._lock = threading.Lock()
        self._verdict = OK
        self._last_pose_t = t_start
        self._failures = 0
        self._overruns = 0
        self._outside = 0
        self._low_since: float | None = None
        self.events: list[SafetyVerdict] = []
        """Every event kind raised, in order of first occurrence."""

    def _raise(self, event: SafetyEvent, reason: str, t: float) -> None:
        with self._lock:
            verdict = SafetyVerdict(event, EVENT_ACTIONS[event], reason, t)
            if all(e.event is not event for e in self.events):
                self.events.append(verdict)
            if verdict.action.value > self._verdict.action.value:
                self._verdict = verdict

    def observe_pose(self, t: float, position: ArrayLike | None, speed_mps: float = 0.0) -> None:
        """An accepted mocap pose at ``t`` s: ``position (3,)`` m (None / NaN: none), its speed."""
        if position is None:
            return
        position = np.asarray(position, dtype=float).reshape(3)
        if not np.all(np.isfinite(position)):
            return
        cfg = self.config
        with self._lock:
            self._last_pose_t = t
            depth = cfg.breach(position)
            self._outside = self._outside + 1 if depth > 0 else 0
            outside = self._outside
        p = ", ".join(f"{v:.2f}" for v in position)
        if outside >= cfg.fence_frames:
            where = f"position ({p}) m {depth:.2f} m outside the geofence {cfg.fence_min}..{cfg.fence_max}"
            if depth > cfg.fence_stop_margin_m:
                self._raise(SafetyEvent.FLYAWAY, f"{where} (stop margin {cfg.fence_stop_margin_m} m)", t)
            else:
                self._raise(SafetyEvent.GEOFENCE, where, t)
        if math.isfinite(speed_mps) and speed_mps > cfg.max_speed_mps:
            self._raise(
                SafetyEvent.FLYAWAY, f"speed {speed_mps:.2f} m/s at ({p}) over {cfg.max_speed_mps} m/s", t
            )

    def observe_solver(self, t: float, status: SolveStatus) -> None:
        """One MPC solve's outcome."""
        with self._lock:
            self._failures = 0 if status.ok else self._failures + 1
            failures = self._failures
        if failures >= self.config.max_solver_failures:
            self._raise(
                SafetyEvent.SOLVER_FAILURES, f"{failures} solver failures in a row (last: {status.name})", t
            )

    def observe_step_time(self, t: float, duration_s: float, budget_s: float) -> None:
        """One control step took ``duration_s`` s; its budget is ``budget_s`` s."""
        with self._lock:
            self._overruns = self._overruns + 1 if duration_s > budget_s else 0
            overruns = self._overruns
        if overruns >= self.config.max_overruns:
            self._raise(
                SafetyEvent.CONTROL_STALL,
                f"{overruns} control steps in a row over their {budget_s * 1e3:.0f} ms budget "
                f"(last {duration_s * 1e3:.0f} ms)",
                t,
            )

    def control_stalled(self, t: float, waited_s: float) -> None:
        """A control step has not returned after ``waited_s`` s."""
        self._raise(SafetyEvent.CONTROL_STALL, f"control step stalled for {waited_s * 1e3:.0f} ms", t)

    def observe_radio(self, t: float, error: str | None) -> None:
        """The link's error message, or None while healthy."""
        if error is not None:
            self._raise(SafetyEvent.RADIO_ERROR, f"radio error: {error}", t)

    def observe_battery(self, t: float, vbat: float) -> None:
        """A battery voltage sample, V."""
        if not math.isfinite(vbat):
            return
        with self._lock:
            if vbat >= self.config.min_vbat:
                self._low_since = None
                return
            if self._low_since is None:
                self._low_since = t
            low_for = t - self._low_since
        if low_for >= self.config.battery_hold_s:
            self._raise(
                SafetyEvent.LOW_BATTERY,
                f"battery {vbat:.2f} V under {self.config.min_vbat:.2f} V for {low_for:.1f} s",
                t,
            )

    def operator_request(self, t: float, count: int, what: str = "operator") -> None:
        """The ``count``-th Ctrl-C / SIGTERM / stop button: the first lands, a second stops."""
        if count >= 2:
            self._raise(SafetyEvent.OPERATOR_STOP, f"{what}: second request, motors off", t)
        elif count == 1:
            self._raise(SafetyEvent.OPERATOR_LAND, f"{what}: landing (again to stop the motors)", t)

    def log_failed(self, t: float, error: str) -> None:
        """The flight log could not be written."""
        self._raise(SafetyEvent.LOG_FAILURE, f"flight log failed: {error}", t)

    def check(self, t: float) -> SafetyVerdict:
        """The verdict at ``t`` s, after checking the mocap timeout."""
        with self._lock:
            age = t - self._last_pose_t
        if age > self.config.mocap_timeout_s:
            self._raise(
                SafetyEvent.MOCAP_LOST,
                f"no valid mocap pose for {age * 1000:.0f} ms "
                f"(limit {self.config.mocap_timeout_s * 1000:.0f} ms)",
                t,
            )
        return self.verdict

    @property
    def verdict(self) -> SafetyVerdict:
        """The latched verdict, without a new timeout check."""
        with self._lock:
            return self._verdict
