"""Position and velocity from motion-capture poses, and the health of the pose stream.

The controller needs the full state of eq. 2, ``x = [x, vx, y, vy, z, vz]`` (m, m/s), but
motion capture measures position only. :class:`PositionVelocityKalman` is a Kalman filter on
the model of eq. 2 in continuous time: per axis a double integrator ``p'' = a`` driven by a
known acceleration (optional: the flat input ``v`` of eq. 4, since ``h_psi(phi_psi(v)) = v``)
plus white noise of spectral density ``q``. The three axes share dt and noise levels, so they
share one 2x2 covariance. The sample time is variable (``step(z, t)``).

:class:`PoseMonitor` turns poses and filter outcomes into a :class:`MocapHealth`: no data yet,
body lost (NaN / not visible), stream stale (no new frame for longer than a bound), or a jump
(the innovation failed the chi-square gate). :class:`PoseTracker` binds both to a
:class:`~firmware_bridge.mocap.PoseSource` callback and gives the state at any local time.
"""

from __future__ import annotations

import logging
import math
import threading
from dataclasses import dataclass
from enum import Enum

import numpy as np
from scipy.stats import chi2

from firmware_bridge.errors import EstimatorConfigError, EstimatorError
from firmware_bridge.mocap import Pose

LOG = logging.getLogger(__name__)

MEASURED_AXES = 3
"""The filter measures x, y, z: the innovation gate is chi-square with 3 degrees of freedom."""


class FilterUpdate(Enum):
    """What one :meth:`PositionVelocityKalman.step` did."""

    UNINITIALIZED = "uninitialized"
    """No position measured yet: the estimate is NaN."""
    INITIALIZED = "initialized"
    """First position: state set to it, velocity zero with its prior uncertainty."""
    UPDATED = "updated"
    """Predicted and corrected with the measurement."""
    PREDICTED = "predicted"
    """No measurement (body not visible): prediction only."""
    REJECTED = "rejected"
    """The measurement failed the innovation gate (a jump): prediction only."""
    RESET = "reset"
    """Too many rejections in a row: position re-initialized at the measurement, velocity kept."""


@dataclass(frozen=True)
class KalmanSettings:
    """Noise model and gate of :class:`PositionVelocityKalman`.

    Attributes:
        position_std_m: measurement noise, 1 sigma per axis, m (Qualisys: sub-millimetre).
        accel_psd: spectral density of the unmodelled acceleration, m^2/s^3 (white noise).
            The default suits a Crazyflie flying Ref. 2 without a known acceleration; with
            the flat input fed in (:meth:`PoseTracker.set_acceleration`) it can be lowered.
        initial_velocity_std_mps: prior velocity uncertainty at initialization, m/s.
        gate_probability: probability that a consistent measurement fails the gate.
        max_rejections: consecutive gate failures after which the filter re-initializes.
    """

    position_std_m: float = 1e-3
    accel_psd: float = 0.3
    initial_velocity_std_mps: float = 1.0
    gate_probability: float = 1e-6
    max_rejections: int = 10

    def __post_init__(self) -> None:
        for name in ("position_std_m", "accel_psd", "initial_velocity_std_mps"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise EstimatorConfigError(f"{name} must be a positive number, got {value}")
        if not 0 < self.gate_probability < 1:
            raise EstimatorConfigError(f"gate_probability must be in (0, 1), got {self.gate_probability}")
        if self.max_rejections < 1:
            raise EstimatorConfigError(f"max_rejections must be >= 1, got {self.max_rejections}")

    @property
    def gate(self) -> float:
        """Normalized-innovation-squared threshold (chi-square, 3 degrees of freedom)."""
        return float(chi2.isf(self.gate_probability, MEASURED_AXES))


@dataclass(frozen=True, eq=False)
class StateEstimate:
    """The filter's output after one step.

    Attributes:
        x: (6,) ``[x, vx, y, vy, z, vz]`` in m and m/s (eq. 2); NaN before initialization.
        covariance: (6, 6) covariance of ``x`` (same order).
        t: time of the estimate on the measurement clock, s.
        update: what the step did.
        nis: normalized innovation squared of the measurement (NaN without one).
    """

    x: np.ndarray
    covariance: np.ndarray
    t: float
    update: FilterUpdate
    nis: float


def transition(dt: float) -> np.ndarray:
    """Per-axis state transition ``A_1`` of eq. 2 with ``t_s = dt``: shape (2, 2)."""
    return np.array([[1.0, dt], [0.0, 1.0]])


def process_noise(dt: float, accel_psd: float) -> np.ndarray:
    """Per-axis covariance (2, 2) of white acceleration of density ``accel_psd`` over ``dt``."""
    return accel_psd * np.array([[dt**3 / 3.0, dt**2 / 2.0], [dt**2 / 2.0, dt]])


class PositionVelocityKalman:
    """Kalman filter for ``x = [x, vx, y, vy, z, vz]`` (eq. 2) from positions at variable times.

    State per axis ``s = (p, v)`` stacked as (3, 2); covariance (2, 2) shared by the axes.
    """

    def __init__(self, settings: KalmanSettings | None = None) -> None:
        self.settings = settings or KalmanSettings()
        self._gate = self.settings.gate
        self._r = self.settings.position_std_m**2
        self.reset()

    def reset(self) -> None:
        """Forget everything: the next measurement initializes the filter."""
        self._s = np.full((MEASURED_AXES, 2), np.nan)
        self._P = np.full((2, 2), np.nan)
        self._t = math.nan
        self._rejections = 0

    @property
    def initialized(self) -> bool:
        return math.isfinite(self._t)

    @property
    def time_s(self) -> float:
        """Time of the last step on the measurement clock, s (NaN before initialization)."""
        return self._t

    def step(self, z: np.ndarray | None, t: float, acceleration: np.ndarray | None = None) -> StateEstimate:
        """Advance to time ``t`` (s) and fuse position ``z`` (3,) m if given and finite.

        ``acceleration`` (3,) m/s^2 is the known acceleration over the interval since the last
        step (e.g. the flat input ``v`` of eq. 4); None means zero.
        """
        measurement = None if z is None else np.asarray(z, dtype=float).reshape(-1)
        if measurement is not None and measurement.shape != (MEASURED_AXES,):
            raise EstimatorError(f"position must have shape (3,), got {measurement.shape}")
        if measurement is not None and not np.all(np.isfinite(measurement)):
            measurement = None
        if not math.isfinite(t):
            raise EstimatorError(f"time must be finite, got {t}")
        if not self.initialized:
            if measurement is None:
                return self._estimate(t, FilterUpdate.UNINITIALIZED, math.nan)
            return self._initialize(measurement, t)
        if t < self._t:
            raise EstimatorError(f"time went backwards: {t} < {self._t}")
        self._predict(t, acceleration)
        if measurement is None:
            return self._estimate(t, FilterUpdate.PREDICTED, math.nan)
        return self._correct(measurement, t)

    def state_at(self, t: float, acceleration: np.ndarray | None = None) -> np.ndarray:
        """The state (6,) extrapolated to time ``t`` >= the last step, without changing the filter."""
        dt = t - self._t
        a = np.zeros(MEASURED_AXES) if acceleration is None else np.asarray(acceleration, float)
        s = self._s @ transition(dt).T + np.outer(a, [0.5 * dt**2, dt])
        return s.reshape(-1)

    def _initialize(self, z: np.ndarray, t: float) -> StateEstimate:
        self._s = np.column_stack([z, np.zeros(MEASURED_AXES)])
        self._P = np.diag([self._r, self.settings.initial_velocity_std_mps**2])
        self._t = t
        self._rejections = 0
        return self._estimate(t, FilterUpdate.INITIALIZED, math.nan)

    def _reinitialize(self, z: np.ndarray) -> None:
        """Position at ``z`` after a run of rejections; the velocity stays the predicted one, with
        its predicted variance (grown over the rejected frames). The position jumped (a marker
        swap, a knock), the drone did not stop: a velocity of zero here would put a velocity
        error of the flight speed into ``x~`` (eq. 20), far outside ``Z``, at the next step."""
        self._s = np.column_stack([z, self._s[:, 1]])
        self._P = np.diag([self._r, self._P[1, 1]])
        self._rejections = 0

    def _predict(self, t: float, acceleration: np.ndarray | None) -> None:
        dt = t - self._t
        F = transition(dt)
        self._s = self.state_at(t, acceleration).reshape(MEASURED_AXES, 2)
        self._P = F @ self._P @ F.T + process_noise(dt, self.settings.accel_psd)
        self._t = t

    def _correct(self, z: np.ndarray, t: float) -> StateEstimate:
        innovation = z - self._s[:, 0]
        S = self._P[0, 0] + self._r  # innovation variance, the same for every axis
        nis = float(innovation @ innovation / S)
        if nis > self._gate:
            self._rejections += 1
            if self._rejections > self.settings.max_rejections:
                self._reinitialize(z)
                return self._estimate(t, FilterUpdate.RESET, nis)
            return self._estimate(t, FilterUpdate.REJECTED, nis)
        self._rejections = 0
        K = self._P[:, 0] / S  # (2,) gain, H = [1, 0]
        self._s = self._s + np.outer(innovation, K)
        I_KH = np.eye(2) - np.outer(K, [1.0, 0.0])
        self._P = I_KH @ self._P @ I_KH.T + self._r * np.outer(K, K)  # Joseph form
        return self._estimate(t, FilterUpdate.UPDATED, nis)

    def _estimate(self, t: float, update: FilterUpdate, nis: float) -> StateEstimate:
        x = self._s.reshape(-1).copy()
        covariance = np.kron(np.eye(MEASURED_AXES), self._P)
        x.setflags(write=False)
        covariance.setflags(write=False)
        return StateEstimate(x=x, covariance=covariance, t=t, update=update, nis=nis)


ACCEPTED_UPDATES = frozenset({FilterUpdate.INITIALIZED, FilterUpdate.UPDATED, FilterUpdate.RESET})
"""Filter outcomes of a pose that passed the innovation gate (or re-initialized the filter)."""


class MocapHealth(Enum):
    """State of the pose stream, worst first."""

    NO_DATA = "no-data"
    """No pose received yet."""
    STALE = "stale"
    """No new frame for longer than ``stale_after_s``."""
    LOST = "lost"
    """The latest frame does not contain the body (NaN)."""
    JUMP = "jump"
    """The latest position failed the filter's innovation gate."""
    OK = "ok"


@dataclass(frozen=True)
class MonitorSettings:
    """Bounds of :class:`PoseMonitor`.

    Attributes:
        stale_after_s: a stream with no new frame for longer than this is stale, s
            (default: 10 frames at 100 Hz).
    """

    stale_after_s: float = 0.1

    def __post_init__(self) -> None:
        if not (math.isfinite(self.stale_after_s) and self.stale_after_s > 0):
            raise EstimatorConfigError(f"stale_after_s must be positive, got {self.stale_after_s}")


@dataclass(frozen=True)
class MocapCheck:
    """One health check.

    Attributes:
        health: the worst condition that holds.
        frame_age_s: local time since the latest frame arrived, s (inf before any).
        outage_s: local time since the latest good pose (visible and accepted), s (inf before
            any): what a "mocap lost for more than T" failsafe compares with T.
        frame: frame number of the latest pose, or None.
    """

    health: MocapHealth
    frame_age_s: float
    outage_s: float
    frame: int | None


class PoseMonitor:
    """Detects a lost body, a stale stream and position jumps; thread-safe.

    Call :meth:`observe` for every pose (e.g. from the source's callback) and :meth:`check`
    from any thread with the local ``time.monotonic()``.
    """

    def __init__(self, settings: MonitorSettings | None = None) -> None:
        self.settings = settings or MonitorSettings()
        self._lock = threading.Lock()
        self._latest: Pose | None = None
        self._jump = False
        self._last_good_s = -math.inf

    def observe(self, pose: Pose, update: FilterUpdate | None = None) -> None:
        """Record a pose and, if the pose went through a filter, what the filter did with it."""
        jump = update is FilterUpdate.REJECTED
        with self._lock:
            self._latest = pose
            self._jump = jump
            if pose.visible and not jump:
                self._last_good_s = pose.receive_time_s

    def check(self, now: float) -> MocapCheck:
        """Health at local monotonic time ``now`` (s)."""
        with self._lock:
            latest, jump, last_good_s = self._latest, self._jump, self._last_good_s
        outage_s = now - last_good_s
        if latest is None:
            return MocapCheck(MocapHealth.NO_DATA, math.inf, outage_s, None)
        age_s = now - latest.receive_time_s
        if age_s > self.settings.stale_after_s:
            health = MocapHealth.STALE
        elif not latest.visible:
            health = MocapHealth.LOST
        elif jump:
            health = MocapHealth.JUMP
        else:
            health = MocapHealth.OK
        return MocapCheck(health, age_s, outage_s, latest.frame)


class PoseTracker:
    """Filter + monitor fed by a pose source's callback; read the state from any thread.

    Example::

        tracker = PoseTracker()
        with QualisysPoseSource(host, "cf", on_pose=tracker.on_pose):
            x, check = tracker.snapshot(time.monotonic())
    """

    def __init__(self, kalman: KalmanSettings | None = None, monitor: MonitorSettings | None = None) -> None:
        self.filter = PositionVelocityKalman(kalman)
        self.monitor = PoseMonitor(monitor)
        self._lock = threading.Lock()
        self._acceleration = np.zeros(MEASURED_AXES)
        self._last_pose: Pose | None = None

    def set_acceleration(self, acceleration: np.ndarray) -> None:
        """Known acceleration (3,) m/s^2 from now on, e.g. the last command's ``v`` (eq. 4)."""
        a = np.asarray(acceleration, dtype=float).reshape(-1)
        if a.shape != (MEASURED_AXES,) or not np.all(np.isfinite(a)):
            raise EstimatorError(f"acceleration must be 3 finite numbers, got {acceleration!r}")
        with self._lock:
            self._acceleration = a

    def on_pose(self, pose: Pose) -> FilterUpdate:
        """Fuse one pose (timed by its source clock); use as a ``PoseSource`` callback.

        Returns what the filter did with it (``accepted(update)`` tells whether the gate let it
        in). A source clock that goes backwards (QTM restarted its measurement) restarts the filter.
        """
        with self._lock:
            if pose.source_time_s < self.filter.time_s:
                LOG.warning(
                    "mocap clock went back from %.3f s to %.3f s; filter restarted",
                    self.filter.time_s,
                    pose.source_time_s,
                )
                self.filter.reset()
            estimate = self.filter.step(
                pose.position if pose.visible else None, pose.source_time_s, self._acceleration
            )
            self._last_pose = pose
        self.monitor.observe(pose, estimate.update)
        return estimate.update

    def snapshot(self, now: float) -> tuple[np.ndarray, MocapCheck]:
        """State (6,) extrapolated to local monotonic time ``now`` (s), and the health check.

        The source clock is mapped to the local one through the latest pose's receive time,
        so the extrapolation covers transport latency and the time since the frame.
        """
        with self._lock:
            pose = self._last_pose
            if pose is None or not self.filter.initialized:
                x = np.full(2 * MEASURED_AXES, np.nan)
            else:
                t = pose.source_time_s + max(0.0, now - pose.receive_time_s)
                x = self.filter.state_at(t, self._acceleration)
        return x, self.monitor.check(now)
