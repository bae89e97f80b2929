"""The simulated vehicle: the nonlinear translation model of eq. 18 with ``h_psi(u)`` of eq. 2.

Per axis ``p'' = a - d p' + push`` with ``a = h_psi(u)`` (thrust and gravity), the plant's own
linear drag ``d`` (1/s; the controller's model may assume another) and an optional world-frame
acceleration ``push`` (m/s^2, held over the call). Optionally the commanded attitude and thrust
are not reached at once but through a first-order response of time constant ``tau`` (the inner
loop the paper assumes perfect), integrated with sub-steps inside each call. Each (sub-)step is
the exact zero-order hold of the linear part (:func:`flatmpc.flatness.discrete_model`).
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import ArrayLike

from flatmpc.flatness import NO_DRAG, Array, discrete_model, thrust_acceleration


class Plant:
    """Point-mass quadcopter translation dynamics driven by ``u = [T, phi, theta]``.

    Attributes:
        x: state ``[x, vx, y, vy, z, vz]`` (m, m/s), shape (6,).
        attitude: achieved ``[phi, theta, psi]`` (rad), shape (3,).
        thrust: achieved normalized thrust, m/s^2.
    """

    def __init__(
        self,
        x0: ArrayLike,
        g: float = 9.81,
        tau: float | None = None,
        substep: float = 0.005,
        drag: ArrayLike = NO_DRAG,
    ) -> None:
        self.x: Array = np.array(x0, dtype=float).reshape(6)
        self.g = g
        self.tau = tau
        self.substep = substep
        self.drag: Array = np.broadcast_to(np.asarray(drag, dtype=float), (3,)).copy()
        self.attitude: Array = np.zeros(3)
        self.thrust = g

    def step(
        self,
        u: ArrayLike,
        psi: float,
        dt: float,
        w: ArrayLike | None = None,
        push: ArrayLike | None = None,
    ) -> None:
        """Apply ``u`` for ``dt`` seconds at yaw ``psi`` (rad), then add the disturbance ``w (6,)``.

        ``push (3,)`` is a world-frame acceleration (m/s^2) acting during the step. Without
        ``tau`` the input acts at once and the step is exact (zero-order hold, eq. 18).
        """
        T_cmd, phi_cmd, theta_cmd = (float(c) for c in np.asarray(u, dtype=float))
        extra = [0.0, 0.0, 0.0] if push is None else [float(c) for c in np.asarray(push, dtype=float)]
        n = 1 if self.tau is None else max(1, int(np.ceil(dt / self.substep)))
        h = dt / n
        A, B = discrete_model(h, self.drag)
        hold = [
            (A[2 * i, 2 * i + 1], A[2 * i + 1, 2 * i + 1], B[2 * i, i], B[2 * i + 1, i]) for i in (0, 1, 2)
        ]
        phi, theta, T = float(self.attitude[0]), float(self.attitude[1]), float(self.thrust)
        if self.tau is None:
            phi, theta, T = phi_cmd, theta_cmd, T_cmd
        blend = 0.0 if self.tau is None else -math.expm1(-h / self.tau)
        x = [float(c) for c in self.x]
        for _ in range(n):  # plain floats: this loop is the simulation's inner loop
            phi += blend * (phi_cmd - phi)
            theta += blend * (theta_cmd - theta)
            T += blend * (T_cmd - T)
            a = thrust_acceleration(T, phi, theta, psi, self.g)
            for i, (a01, a11, b0, b1) in enumerate(hold):
                acc = a[i] + extra[i]
                p, v = x[2 * i], x[2 * i + 1]
                x[2 * i] = p + a01 * v + b0 * acc
                x[2 * i + 1] = a11 * v + b1 * acc
        self.attitude[:] = [phi, theta, psi]
        self.thrust = T
        self.x[:] = x
        if w is not None:
            self.x += np.asarray(w, dtype=float)
