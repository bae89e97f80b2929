"""The onboard Kalman estimate as the mock firmware reports it (``stateEstimate.x/y/z/yaw``; pure).

The mock does not run the firmware's 9-state filter; it keeps the estimate's error from the true
state, which the IMU prediction carries unchanged and each motion-capture pose shrinks by a
scalar Kalman gain per axis. What it takes from crazyflie-firmware 2025.12.1:

- a reset (``kalman.resetEstimation``, ``estimator_kalman.c:228-231``) restarts the estimate at
  ``kalman.initialX/Y/Z`` and ``kalman.initialYaw`` (``kalman_core.c:133-147``; defaults 0: the
  firmware assumes the drone sits at the origin facing +x);
- with the initial standard deviations ``stdDevInitialPosition_xy = 100`` m,
  ``stdDevInitialPosition_z = 1`` m and ``stdDevInitialAttitude_yaw = 0.01`` rad
  (``kalman_core_params_defaults.h:52, 63-67``): the first pose snaps the position, while a wrong
  initial yaw is trusted and only pulled toward the mocap yaw by poses with a quaternion
  (``send_extpose``; ``send_extpos`` carries none);
- the measurement noise ``locSrv.extPosStdDev`` and ``locSrv.extQuatStdDev``.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import ArrayLike

INITIAL_POSITION_STD_M = (100.0, 100.0, 1.0)
"""``stdDevInitialPosition_xy``, ``_xy``, ``_z`` (``kalman_core_params_defaults.h:63-64``)."""
INITIAL_YAW_STD_RAD = 0.01
"""``KALMAN_INITIAL_YAW_STD`` (``kalman_core_params_defaults.h:52``)."""


def wrap_angle(a: float) -> float:
    """``a`` rad wrapped to ``[-pi, pi)``."""
    return (a + math.pi) % (2.0 * math.pi) - math.pi


class OnboardEstimate:
    """Estimate = truth + error; the error is reset and shrunk by pose updates."""

    def __init__(self) -> None:
        self.position_error = np.zeros(3)
        self.yaw_error = 0.0
        self._p_position = np.square(INITIAL_POSITION_STD_M)
        self._p_yaw = INITIAL_YAW_STD_RAD**2
        self.resets = 0

    def reset(
        self, true_position: ArrayLike, true_yaw: float, initial: ArrayLike, initial_yaw: float
    ) -> None:
        """``kalmanCoreInit``: the estimate restarts at ``initial (3,)`` m and ``initial_yaw`` rad."""
        self.position_error = np.asarray(initial, dtype=float) - np.asarray(true_position, dtype=float)
        self.yaw_error = wrap_angle(initial_yaw - true_yaw)
        self._p_position = np.square(INITIAL_POSITION_STD_M)
        self._p_yaw = INITIAL_YAW_STD_RAD**2
        self.resets += 1

    def update_position(self, measured_error: ArrayLike, std_m: float) -> None:
        """A pose whose position differs from the truth by ``measured_error (3,)`` m."""
        gain = self._p_position / (self._p_position + std_m**2)
        self.position_error += gain * (np.asarray(measured_error, dtype=float) - self.position_error)
        self._p_position = (1.0 - gain) * self._p_position

    def update_yaw(self, measured_error: float, std_rad: float) -> None:
        """A pose with a quaternion whose yaw differs from the truth by ``measured_error`` rad."""
        gain = self._p_yaw / (self._p_yaw + std_rad**2)
        self.yaw_error = wrap_angle(self.yaw_error + gain * wrap_angle(measured_error - self.yaw_error))
        self._p_yaw = (1.0 - gain) * self._p_yaw

    def estimate(self, true_position: ArrayLike, true_yaw: float) -> tuple[np.ndarray, float]:
        """``stateEstimate.x/y/z`` (m) and yaw (rad) for the true pose."""
        return np.asarray(true_position, dtype=float) + self.position_error, wrap_angle(
            true_yaw + self.yaw_error
        )
