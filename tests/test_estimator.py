"""The position/velocity Kalman filter, the pose monitor and the tracker, on synthetic data.

References are independent: Van Loan's matrix exponential for the process noise, scipy's
discrete Riccati solver for the steady-state covariance, the chi-square distribution for the
innovation statistics, and analytic trajectories (Ref. 2 of the paper, eq. 28) for the truth.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.linalg import expm, solve_discrete_are
from scipy.stats import chi2

from firmware_bridge.estimator import (
    EstimatorError,
    FilterUpdate,
    KalmanSettings,
    MocapHealth,
    MonitorSettings,
    PoseMonitor,
    PoseTracker,
    PositionVelocityKalman,
    process_noise,
    transition,
)
from firmware_bridge.mocap import Pose

DT = 0.01  # 100 Hz motion capture


def van_loan(dt: float, q: float) -> tuple[np.ndarray, np.ndarray]:
    """(F, Q) of p'' = w, E[w w] = q delta, by Van Loan's method (matrix exponential)."""
    A = np.array([[0.0, 1.0], [0.0, 0.0]])
    G = np.array([[0.0], [1.0]])
    M = np.block([[-A, q * G @ G.T], [np.zeros((2, 2)), A.T]]) * dt
    E = expm(M)
    F = E[2:, 2:].T
    return F, F @ E[:2, 2:]


def steady_state_posterior(dt: float, q: float, r: float) -> np.ndarray:
    """Steady-state filtered covariance (2, 2) of the per-axis filter, from the DARE."""
    F, Q = van_loan(dt, q)
    H = np.array([[1.0, 0.0]])
    prior = solve_discrete_are(F.T, H.T, Q, np.array([[r]]))
    S = H @ prior @ H.T + r
    return prior - prior @ H.T @ np.linalg.solve(S, H @ prior)


def pose(position: np.ndarray, t: float, *, frame: int = 0, receive: float | None = None) -> Pose:
    return Pose.from_rotation(
        position, np.eye(3), source_time_s=t, receive_time_s=t if receive is None else receive, frame=frame
    )


def ref2(
    t: float, omega: float = 0.2 * math.pi, radius: float = 0.6
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Position, velocity, acceleration of the circle of eq. 28 (z = 0.5 m)."""
    c, s = math.cos(omega * t), math.sin(omega * t)
    return (
        np.array([radius * c, radius * s, 0.5]),
        np.array([-radius * omega * s, radius * omega * c, 0.0]),
        np.array([-radius * omega**2 * c, -radius * omega**2 * s, 0.0]),
    )


def velocity_rms(
    omega: float,
    settings: KalmanSettings,
    *,
    known_acceleration: bool,
    seed: int = 3,
    duration_s: float = 40.0,
) -> float:
    """RMS velocity error on the circle, 100 Hz +/- 20 % jitter, after a 2 s transient."""
    rng = np.random.default_rng(seed)
    kf = PositionVelocityKalman(settings)
    t, errors = 0.0, []
    while t < duration_s:
        t += DT * rng.uniform(0.8, 1.2)
        p, v, a = ref2(t, omega)
        z = p + rng.normal(0.0, settings.position_std_m, 3)
        estimate = kf.step(z, t, a if known_acceleration else None)
        if t > 2.0:
            errors.append(estimate.x[1::2] - v)
    return float(np.sqrt(np.mean(np.square(errors))))


def test_process_noise_and_transition_match_van_loan() -> None:
    for dt in (0.001, 0.01, 0.2):
        F, Q = van_loan(dt, 0.7)
        assert transition(dt) == pytest.approx(F)
        assert process_noise(dt, 0.7) == pytest.approx(Q, rel=1e-9)


def test_state_order_is_eq2() -> None:
    kf = PositionVelocityKalman()
    kf.step(np.array([1.0, 2.0, 3.0]), 0.0)
    estimate = kf.step(np.array([1.0, 2.0, 3.0]), 0.01)
    assert estimate.x.shape == (6,) and estimate.covariance.shape == (6, 6)
    assert estimate.x[0::2] == pytest.approx([1.0, 2.0, 3.0], abs=1e-9)  # x, y, z
    assert estimate.x[1::2] == pytest.approx([0.0, 0.0, 0.0], abs=1e-9)  # vx, vy, vz


def test_consistent_with_riccati_and_chi_square_on_model_data() -> None:
    """Truth drawn from the filter's own model: errors and innovations have their predicted law."""
    settings = KalmanSettings(position_std_m=1e-3, accel_psd=0.5)
    rng = np.random.default_rng(11)
    F, Q = van_loan(DT, settings.accel_psd)
    L = np.linalg.cholesky(Q)
    kf = PositionVelocityKalman(settings)
    state = np.zeros((3, 2))
    errors, nis = [], []
    for k in range(20_000):
        state = state @ F.T + rng.standard_normal((3, 2)) @ L.T
        z = state[:, 0] + rng.normal(0.0, settings.position_std_m, 3)
        estimate = kf.step(z, k * DT)
        if k > 500:
            errors.append(estimate.x.reshape(3, 2) - state)
            nis.append(estimate.nis)
    P = steady_state_posterior(DT, settings.accel_psd, settings.position_std_m**2)
    assert estimate.covariance[:2, :2] == pytest.approx(P, rel=1e-6)
    e = np.concatenate(errors)
    assert np.var(e[:, 0]) == pytest.approx(P[0, 0], rel=0.15)
    assert np.var(e[:, 1]) == pytest.approx(P[1, 1], rel=0.15)
    # An optimal filter's NIS is chi-square with 3 dof: mean 3, white.
    assert np.mean(nis) == pytest.approx(3.0, abs=0.1)
    assert np.mean(np.array(nis) > settings.gate) < 1e-3


def test_ref2_velocity_error_within_bound() -> None:
    """Ref. 2 at 100 Hz with 1 mm noise: velocity RMS below the filter's own steady-state sigma.

    The circle's acceleration (0.24 m/s^2) is far below what the default process noise allows
    for, so lag is negligible and the noise-driven error must stay under sqrt(P_vv).
    """
    settings = KalmanSettings()
    rms = velocity_rms(0.2 * math.pi, settings, known_acceleration=False)
    sigma_v = math.sqrt(steady_state_posterior(DT, settings.accel_psd, settings.position_std_m**2)[1, 1])
    assert rms < sigma_v
    assert rms < 0.05  # m/s, the bound documented for the default settings


def test_known_acceleration_removes_the_lag() -> None:
    """A fast circle (omega = pi, 5.9 m/s^2): feeding the acceleration (eq. 4's v) cuts the error."""
    settings = KalmanSettings(accel_psd=0.1)
    without = velocity_rms(math.pi, settings, known_acceleration=False, duration_s=20.0)
    with_input = velocity_rms(math.pi, settings, known_acceleration=True, duration_s=20.0)
    assert with_input < 0.03
    assert with_input < 0.5 * without


def test_missing_measurements_predict_and_grow_the_covariance() -> None:
    kf = PositionVelocityKalman()
    for k in range(50):
        kf.step(np.array([0.01 * k, 0.0, 0.0]), k * DT)  # 1 m/s along x
    before = kf.step(np.array([0.5, 0.0, 0.0]), 50 * DT)
    gap = kf.step(None, 60 * DT)
    nan = kf.step(np.full(3, np.nan), 70 * DT)
    assert gap.update is FilterUpdate.PREDICTED and nan.update is FilterUpdate.PREDICTED
    assert nan.covariance[0, 0] > gap.covariance[0, 0] > before.covariance[0, 0]
    assert nan.x[0] == pytest.approx(before.x[0] + before.x[1] * 0.2, abs=1e-9)
    assert kf.step(np.array([0.7, 0.0, 0.0]), 70 * DT + DT).update is FilterUpdate.UPDATED


def test_jump_is_rejected_then_reset() -> None:
    settings = KalmanSettings(max_rejections=3)
    kf = PositionVelocityKalman(settings)
    for k in range(20):
        kf.step(np.zeros(3), k * DT)
    jumped = np.array([0.2, 0.0, 0.0])
    updates = [kf.step(jumped, (20 + k) * DT) for k in range(4)]
    assert [u.update for u in updates] == [FilterUpdate.REJECTED] * 3 + [FilterUpdate.RESET]
    assert updates[0].nis > settings.gate
    assert updates[0].x[0] == pytest.approx(0.0, abs=1e-6)  # the jump did not move the state
    assert updates[-1].x[0] == pytest.approx(0.2)


def test_reset_keeps_the_predicted_velocity() -> None:
    """A jump in flight (marker swap: the position moves, the motion goes on at 0.5 m/s): after the
    reset the position is the measurement and the velocity the one the filter had, not zero."""
    settings = KalmanSettings(max_rejections=3)
    kf = PositionVelocityKalman(settings)
    for k in range(100):
        before = kf.step(np.array([0.005 * k, 0.0, 0.0]), k * DT)
    assert before.x[1] == pytest.approx(0.5, abs=0.01)
    offset = np.array([0.2, 0.0, 0.0])
    after = [kf.step(np.array([0.005 * k, 0.0, 0.0]) + offset, k * DT) for k in range(100, 104)]
    assert [u.update for u in after] == [FilterUpdate.REJECTED] * 3 + [FilterUpdate.RESET]
    reset = after[-1]
    assert reset.x[0] == pytest.approx(0.005 * 103 + 0.2)
    assert reset.x[1] == pytest.approx(0.5, abs=0.01)
    assert reset.covariance[0, 0] == pytest.approx(settings.position_std_m**2)
    assert reset.covariance[1, 1] > before.covariance[1, 1]  # grew over the rejected frames
    following = [kf.step(np.array([0.005 * k, 0.0, 0.0]) + offset, k * DT) for k in range(104, 110)]
    assert all(u.update is FilterUpdate.UPDATED for u in following)
    assert following[-1].x[1] == pytest.approx(0.5, abs=0.01)


def test_gate_is_the_chi_square_quantile() -> None:
    settings = KalmanSettings(gate_probability=1e-3)
    assert settings.gate == pytest.approx(chi2.ppf(1 - 1e-3, 3))


def test_bad_inputs_raise() -> None:
    kf = PositionVelocityKalman()
    assert kf.step(None, 0.0).update is FilterUpdate.UNINITIALIZED
    kf.step(np.zeros(3), 1.0)
    with pytest.raises(EstimatorError, match="backwards"):
        kf.step(np.zeros(3), 0.5)
    with pytest.raises(EstimatorError, match="shape"):
        kf.step(np.zeros(2), 2.0)
    with pytest.raises(EstimatorError, match="finite"):
        kf.step(np.zeros(3), math.nan)


@pytest.mark.parametrize(
    "kwargs",
    [
        {"position_std_m": 0.0},
        {"accel_psd": -1.0},
        {"gate_probability": 1.0},
        {"max_rejections": 0},
        {"initial_velocity_std_mps": math.inf},
    ],
)
def test_settings_are_validated(kwargs: dict[str, float]) -> None:
    with pytest.raises(EstimatorError):
        KalmanSettings(**kwargs)  # type: ignore[arg-type]


def test_monitor_settings_are_validated() -> None:
    with pytest.raises(EstimatorError):
        MonitorSettings(stale_after_s=0.0)


def test_monitor_health_sequence() -> None:
    monitor = PoseMonitor(MonitorSettings(stale_after_s=0.1))
    assert monitor.check(0.0).health is MocapHealth.NO_DATA
    monitor.observe(pose(np.zeros(3), 1.0, frame=1))
    check = monitor.check(1.05)
    assert (check.health, check.frame) == (MocapHealth.OK, 1)
    assert check.frame_age_s == pytest.approx(0.05)
    monitor.observe(pose(np.full(3, np.nan), 1.1, frame=2))
    lost = monitor.check(1.15)
    assert lost.health is MocapHealth.LOST and lost.outage_s == pytest.approx(0.15)
    monitor.observe(pose(np.zeros(3), 1.2, frame=3), FilterUpdate.REJECTED)
    assert monitor.check(1.2).health is MocapHealth.JUMP
    assert monitor.check(1.2).outage_s == pytest.approx(0.2)
    assert monitor.check(1.31).health is MocapHealth.STALE
    monitor.observe(pose(np.zeros(3), 1.4, frame=4), FilterUpdate.UPDATED)
    assert monitor.check(1.4).health is MocapHealth.OK


def test_tracker_extrapolates_to_local_time() -> None:
    """Source clock offset by 100 s from the local one; 10 ms transport latency."""
    tracker = PoseTracker()
    velocity = np.array([0.5, -0.2, 0.1])
    for k in range(100):
        t = k * DT
        tracker.on_pose(pose(velocity * t, 100.0 + t, frame=k, receive=t + 0.01))
    last_receive = 99 * DT + 0.01
    x, check = tracker.snapshot(last_receive + 0.04)
    assert check.health is MocapHealth.OK
    assert x[1::2] == pytest.approx(velocity, abs=1e-3)
    assert x[0::2] == pytest.approx(velocity * (99 * DT + 0.04), abs=1e-4)


def test_tracker_uses_the_known_acceleration() -> None:
    tracker = PoseTracker()
    tracker.on_pose(pose(np.zeros(3), 0.0))
    tracker.set_acceleration(np.array([0.0, 0.0, 2.0]))
    x, _ = tracker.snapshot(0.1)
    assert x[4] == pytest.approx(0.5 * 2.0 * 0.1**2)
    with pytest.raises(EstimatorError):
        tracker.set_acceleration(np.array([0.0, math.nan, 0.0]))


def test_tracker_restarts_when_the_mocap_clock_goes_back() -> None:
    tracker = PoseTracker()
    for k in range(10):
        tracker.on_pose(pose(np.array([0.01 * k, 0.0, 0.0]), 50.0 + k * DT))
    tracker.on_pose(pose(np.array([1.0, 1.0, 1.0]), 0.0, receive=0.0))  # QTM restarted
    x, check = tracker.snapshot(0.0)
    assert check.health is MocapHealth.OK
    assert x == pytest.approx([1.0, 0.0, 1.0, 0.0, 1.0, 0.0])


def test_tracker_before_any_pose() -> None:
    x, check = PoseTracker().snapshot(0.0)
    assert np.all(np.isnan(x)) and check.health is MocapHealth.NO_DATA
