"""Offset-free action: a disturbance observer on the nominal model and its compensation.

Not in the paper. A slowly varying disturbance that enters like an input (constant wind, a drag
or mass error, an inner-loop lag on a smooth reference) is modelled as ``d_k (3,)`` (m/s^2):

    x~_{k+1} = A_d x~_k + B_d (v~_k + d_k) + w'_k                       (eq. 21 with d)

The observer estimates it from the raw residual of the last step,
``r_k = x~_{k+1} - A_d x~_k - B_d v~_k^app = B_d d_k + w'_k`` (``v~^app`` the applied input), by
``d^_{k+1} = clip((1 - gamma) d^_k + gamma B^+ r_k, D)`` with ``B^+`` the ``W``-weighted
left inverse of ``B_d`` (``B^+ B_d = I``) and ``D = [-d_max, d_max]``. The controller applies
``v~^app_k = v~_k - d^_k`` where ``v~_k`` is the tube law of eq. 24.

When the guarantees hold:

- **Inputs (eq. 3).** The synthesis reserves ``D`` from ``V_c^in`` next to ``V_c^ref``:
  ``V~ = V_c^in (-) (V_c^ref (+) D)`` (eq. 21b), and ``V* = V~ (-) K Z`` as before. So
  ``v = v^ref + v~*  + K (x~ - x~*) - d^ in V_c^ref (+) V* (+) K Z (+) D inside V_c^in`` for every
  estimate in ``D`` (and the fallback's ``lambda K x~ in V~`` likewise), whatever the estimate's
  quality.
- **Tube (eq. 26, one step ahead).** With ``v~^app = v~ - d^`` the error obeys
  ``x~_{k+1} = A_d x~_k + B_d v~_k + w_k`` with the *compensated* residual
  ``w_k = B_d e_k + w'_k``, ``e_k = d_k - d^_k``, so ``x~_{k+1} in x~*_{1|k} (+) Z`` holds whenever
  ``w_k in W``: the same condition as without compensation (:mod:`flatmpc.tube`; ``flatmpc sim``
  and ``flatmpc fly`` report exactly this ``w_k``). The estimate's error obeys
  ``e_{k+1} = (1 - gamma) e_k - gamma B^+ w'_k + (d_{k+1} - d_k)``, a low-pass of DC gain 1, so
  after the transient ``|e_i| <= E_i = sum_j |B^+_ij| w'_max,j + sup |d_{k+1} - d_k|_i / gamma``
  (:func:`error_bound`), whatever ``gamma``. The guarantee therefore needs
  ``W`` to contain ``W' (+) B_d E`` (:func:`residual_box`), ``W'`` the box of the fast part. A
  ``W`` calibrated from the compensated residuals (``flatmpc calibrate``) includes it by
  construction.

  **Why it is off by default.** With the defaults (``gamma`` 0.2, ``W`` 0.02 per component,
  no drag), white ``w'`` filling ``W`` gives ``E`` = 0.109 m/s^2 per axis and a residual box of
  1.11 ``W`` in position and 2.09 ``W`` in velocity: the residual leaves ``W`` and the tube check
  does fail (``tests/test_offset_free.py``; README results). Inside the paper's ``W`` the
  guarantee holds only for a fast part up to 0.48 ``W`` per component (the largest ``c`` with
  ``W' = c W`` and ``W' (+) B_d E inside W``). So the guarantee for every ``w in W`` needs a design
  whose ``W`` was enlarged (or calibrated) for the observer, which moves ``Z``, ``V*`` and
  ``eps_f`` away from the paper's numbers; a default must not. Off, the paper's guarantee holds
  for every ``w in W``; on, for the enlarged or calibrated ``W``.
- **Recursive feasibility** of eqs. 22-23 is untouched: the nominal problem does not see ``d^``.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike

from flatmpc.flatness import Array
from flatmpc.synthesis import TubeDesign


def left_inverse(B: Array, w_max: ArrayLike) -> Array:
    """``B^+ (3, 6) = (B' S B)^-1 B' S`` with ``S = diag(w_max)^-2``: ``B^+ B = I``."""
    S = np.diag(1.0 / np.asarray(w_max, dtype=float) ** 2)
    return np.linalg.solve(B.T @ S @ B, B.T @ S)


def error_bound(B_plus: Array, w_fast: ArrayLike, slew: ArrayLike = 0.0, gain: float = 1.0) -> Array:
    """``E (3,)``: after the transient ``|d - d^| <= E`` per axis (m/s^2, module docstring), for a
    fast part ``|w'_j| <= w_fast_j (6,)`` and ``|d_{k+1} - d_k| <= slew (3,)`` per step."""
    return np.abs(B_plus) @ np.asarray(w_fast, dtype=float) + np.asarray(slew, dtype=float) / gain


def residual_box(B: Array, w_fast: ArrayLike, E: ArrayLike) -> Array:
    """Half-widths ``(6,)`` of the box ``W' (+) B_d E`` that holds the compensated residual ``w_k``."""
    return np.asarray(w_fast, dtype=float) + np.abs(B) @ np.asarray(E, dtype=float)


class DisturbanceObserver:
    """The observer of the module docstring for one design.

    Attributes:
        estimate: ``d^_k (3,)``, m/s^2, inside ``[-d_max, d_max]``.
    """

    def __init__(self, design: TubeDesign) -> None:
        tuning = design.config.tuning
        self.A, self.B = design.A, design.B
        self.B_plus = left_inverse(design.B, design.config.disturbance.w_max)
        self.gain = tuning.observer_gain
        self.d_max = np.asarray(tuning.d_max, dtype=float)
        self.estimate: Array = np.zeros(3)
        self._last: tuple[Array, Array] | None = None

    def reset(self) -> None:
        self.estimate = np.zeros(3)
        self._last = None

    def update(self, x_tilde: ArrayLike) -> Array:
        """Update with the new error ``x~_k (6,)``; returns the compensation ``-d^_k (3,)``."""
        x_tilde = np.asarray(x_tilde, dtype=float)
        if self._last is not None:
            x_prev, v_prev = self._last
            residual = x_tilde - self.A @ x_prev - self.B @ v_prev  # B d + w'
            blended = (1.0 - self.gain) * self.estimate + self.gain * (self.B_plus @ residual)
            self.estimate = np.clip(blended, -self.d_max, self.d_max)
        return -self.estimate

    def applied(self, x_tilde: ArrayLike, v_tilde_applied: ArrayLike) -> None:
        """Record the step's error ``x~_k`` and applied ``v~^app_k`` for the next update."""
        self._last = (np.array(x_tilde, dtype=float), np.array(v_tilde_applied, dtype=float))
