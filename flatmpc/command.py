"""The command Algorithm 1 sends to the vehicle: ``u = (T, phi, theta)`` of eq. 3, plus diagnostics."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from flatmpc.status import SolveStatus


@dataclass(frozen=True)
class Command:
    """One control command (Algorithm 1, line 5) and what produced it.

    Attributes:
        T: normalized collective thrust, m/s^2 (eq. 3: ``0 <= T <= T_max``).
        phi: roll angle, rad (paper convention of eq. 2).
        theta: pitch angle, rad (paper convention of eq. 2).
        v: virtual acceleration ``v_ref + v~`` fed to ``phi_psi`` (eq. 4), m/s^2, shape (3,).
        x_nominal: nominal initial error state ``x~*_k`` (eq. 23b), shape (6,).
        v_nominal: nominal first input ``v~*_k`` (eq. 23c), shape (3,).
        status: solver outcome; anything but OPTIMAL means a fallback command was used.
        iterations: solver iterations.
        solve_us: wall time of the solve, microseconds.
        fallback: True when the documented fallback produced this command.
        recovery: True when the recovery law (full input set, no tube) produced this command.
        compensation: offset-free compensation ``-d^_k`` included in ``v`` (m/s^2, shape (3,));
            zero without offset-free action (:mod:`flatmpc.offset_free`).
    """

    T: float
    phi: float
    theta: float
    v: np.ndarray = field(default_factory=lambda: np.zeros(3))
    x_nominal: np.ndarray = field(default_factory=lambda: np.zeros(6))
    v_nominal: np.ndarray = field(default_factory=lambda: np.zeros(3))
    status: SolveStatus = SolveStatus.OPTIMAL
    iterations: int = 0
    solve_us: float = 0.0
    fallback: bool = False
    compensation: np.ndarray = field(default_factory=lambda: np.zeros(3))
    recovery: bool = False
