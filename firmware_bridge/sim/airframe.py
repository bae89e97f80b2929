"""The mock firmware's vehicle: eq. 18 with Crazyflie-like drag, rotor and attitude lag, and a floor.

The translation model is the paper's ``x_ddot = h_psi(u)`` (eq. 2) plus what a real Crazyflie adds
and the MPC does not model:

- linear drag ``-D v`` with ``D = diag(drag_xy, drag_xy, drag_z)`` 1/s (rotor drag of a
  Crazyflie-sized quadrotor is close to linear in airspeed, about 0.3-0.5 1/s);
- first-order rotor lag of the collective thrust (``rotor_tau``, s) and of the attitude loop
  (``attitude_tau``, s) toward the commanded values;
- the floor at ``z = 0``: the vehicle rests on it (no sinking, no sliding while the thrust does
  not lift it) and each touchdown's speed is recorded.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike

from flatmpc.errors import ConfigError
from flatmpc.flatness import Array, h_psi


@dataclass(frozen=True)
class AirframeSettings:
    """The simulated airframe.

    Attributes:
        drag_xy: horizontal linear drag coefficient, 1/s.
        drag_z: vertical linear drag coefficient, 1/s.
        rotor_tau: time constant of the collective thrust response, s (0: instant).
        attitude_tau: time constant of the roll/pitch response, s (0: instant).
        g: gravitational acceleration, m/s^2.
    """

    drag_xy: float = 0.4
    drag_z: float = 0.5
    rotor_tau: float = 0.1
    attitude_tau: float = 0.03
    g: float = 9.81

    def __post_init__(self) -> None:
        for name in ("drag_xy", "drag_z", "rotor_tau", "attitude_tau"):
            value = getattr(self, name)
            if not (value >= 0 and math.isfinite(value)):
                raise ConfigError(f"AirframeSettings.{name} must be >= 0, got {value}")


def _blend(dt: float, tau: float) -> float:
    """Exact first-order step toward the target over ``dt`` s with time constant ``tau`` s."""
    return 1.0 if tau <= 0.0 else 1.0 - math.exp(-dt / tau)


class Airframe:
    """Point mass above a floor, driven by ``[T, phi, theta]`` through the lags.

    Attributes:
        x: state ``[x, vx, y, vy, z, vz]`` (m, m/s), shape (6,).
        attitude: achieved ``[phi, theta, psi]`` (rad), shape (3,).
        thrust: achieved normalized thrust, m/s^2.
    """

    def __init__(self, x0: ArrayLike, settings: AirframeSettings | None = None) -> None:
        self.settings = settings or AirframeSettings()
        self.x: Array = np.array(x0, dtype=float).reshape(6)
        self.attitude: Array = np.zeros(3)
        self.thrust = 0.0
        s = self.settings
        self._drag = np.array([s.drag_xy, s.drag_xy, s.drag_z])

    @property
    def on_floor(self) -> bool:
        """True while resting on the floor."""
        return self.x[4] <= 0.0 and self.x[5] <= 0.0

    def step(self, u: ArrayLike, psi: float, dt: float) -> float | None:
        """Advance ``dt`` s under the command ``u = [T, phi, theta]`` at yaw ``psi`` (rad).

        Returns the touchdown speed (m/s, >= 0) if the vehicle reached the floor in this step.
        """
        s = self.settings
        T_cmd, phi_cmd, theta_cmd = (float(v) for v in np.asarray(u, dtype=float))
        self.thrust += _blend(dt, s.rotor_tau) * (T_cmd - self.thrust)
        self.attitude[:2] += _blend(dt, s.attitude_tau) * (np.array([phi_cmd, theta_cmd]) - self.attitude[:2])
        self.attitude[2] = psi
        pos, vel = self.x[0::2], self.x[1::2]
        a = h_psi([self.thrust, *self.attitude[:2]], psi, s.g) - self._drag * vel
        if self.on_floor and a[2] <= 0.0:  # resting: the floor carries the weight, friction holds it
            self.x[1::2] = 0.0
            self.x[4] = 0.0
            return None
        vel_new = vel + dt * a
        self.x[0::2] = pos + 0.5 * dt * (vel + vel_new)
        self.x[1::2] = vel_new
        if self.x[4] < 0.0:  # touchdown
            speed = -float(self.x[5])
            self.x[4] = 0.0
            self.x[1::2] = 0.0
            return max(0.0, speed)
        return None
