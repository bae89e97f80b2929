"""Differential flatness of the translation dynamics (Section II-A, eqs. 1-5).

The state is ``x = [x, vx, y, vy, z, vz]`` (m, m/s) and the physical input
``u = [T, phi, theta]`` (normalized thrust m/s^2, roll rad, pitch rad). Through the
flat-output map ``v = h_psi(u)`` (eq. 2) and its inverse ``u = phi_psi(v)`` (eq. 4) the
model becomes three double integrators in the virtual acceleration ``v`` (eq. 5).

Drag (an extension of the paper): with a linear drag ``d_i >= 0`` (1/s) per axis the flat model
is ``p_i'' = v_i - d_i p_i'``, where ``v = h_psi(u)`` is still the acceleration the thrust and
gravity produce (eq. 2) and ``-d p'`` the aerodynamic part. Its exact zero-order-hold
discretization (:func:`axis_model`) replaces eq. 2's ``A_1, B_1`` per axis; ``v`` keeps its
meaning, so ``phi_psi`` (eq. 4) and the input sets ``V_c``, ``V_c^in`` (eqs. 6-7) are unchanged:
the drag is in ``A_d``, and a reference that moves needs ``v_ref = a_ref + d p_ref'`` (eq. 20a
with the drag model). ``d = 0`` gives the paper's double integrator exactly.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from flatmpc.errors import DomainError

Array = NDArray[Any]
"""A float array; docstrings give the shape and the units."""


NO_DRAG = (0.0, 0.0, 0.0)


def double_integrator(ts: float) -> tuple[Array, Array]:
    """Per-axis ``A_1 (2, 2)`` and ``B_1 (2, 1)`` of eq. 2 for sampling time ``ts`` (s)."""
    A1 = np.array([[1.0, ts], [0.0, 1.0]])
    B1 = np.array([[0.5 * ts**2], [ts]])
    return A1, B1


def axis_model(ts: float, drag: float = 0.0) -> tuple[Array, Array]:
    """Exact zero-order hold of ``p'' = v - d p'`` over ``ts`` (s): ``A_1 (2, 2)``, ``B_1 (2, 1)``.

    With ``e = exp(-d ts)`` and ``c = (1 - e) / d``: ``A_1 = [[1, c], [0, e]]`` and
    ``B_1 = [[(ts - c) / d], [c]]``; ``d = 0`` is eq. 2's double integrator. For ``d ts < 1e-4``
    the series ``c = ts - d ts^2/2 + ...`` avoids the cancellation.
    """
    if drag < 0.0 or not np.isfinite(drag):
        raise DomainError(f"drag = {drag!r} 1/s: expected a finite number >= 0")
    if drag == 0.0:
        return double_integrator(ts)
    x = drag * ts
    if x < 1e-4:  # c and (ts - c) / d by their series (error O(x^4) relative)
        c = ts * (1.0 - x / 2.0 + x**2 / 6.0 - x**3 / 24.0)
        q = ts**2 * (0.5 - x / 6.0 + x**2 / 24.0 - x**3 / 120.0)
    else:
        c = -np.expm1(-x) / drag
        q = (ts - c) / drag
    return np.array([[1.0, c], [0.0, np.exp(-x)]]), np.array([[q], [c]])


def discrete_model(ts: float, drag: ArrayLike = NO_DRAG) -> tuple[Array, Array]:
    """``A_d (6, 6) = diag(A_x, A_y, A_z)`` and ``B_d (6, 3) = diag(B_x, B_y, B_z)`` (eq. 2).

    ``drag (3,)`` in 1/s per axis (:func:`axis_model`); zero gives eq. 2's identical blocks.
    """
    blocks = [axis_model(ts, float(d)) for d in np.broadcast_to(np.asarray(drag, dtype=float), (3,))]
    A, B = np.zeros((6, 6)), np.zeros((6, 3))
    for i, (A1, B1) in enumerate(blocks):
        A[2 * i : 2 * i + 2, 2 * i : 2 * i + 2] = A1
        B[2 * i : 2 * i + 2, i : i + 1] = B1
    return A, B


def thrust_acceleration(
    T: float, phi: float, theta: float, psi: float, g: float
) -> tuple[float, float, float]:
    """``h_psi(u)`` of eq. 2 on plain floats (the plant's inner loop calls it per sub-step), m/s^2."""
    cphi, sphi = math.cos(phi), math.sin(phi)
    stheta, ctheta = math.sin(theta), math.cos(theta)
    cpsi, spsi = math.cos(psi), math.sin(psi)
    return (
        T * (cphi * stheta * cpsi + sphi * spsi),
        T * (cphi * stheta * spsi - sphi * cpsi),
        -g + T * cphi * ctheta,
    )


def h_psi(u: ArrayLike, psi: float, g: float) -> Array:
    """Virtual acceleration ``v = h_psi(u) (3,)`` in m/s^2 of input ``u = [T, phi, theta]`` (eq. 2).

    The third entry includes gravity: ``v3 = -g + T cos(phi) cos(theta)``.
    """
    T, phi, theta = (float(c) for c in np.asarray(u, dtype=float))
    return np.array(thrust_acceleration(T, phi, theta, float(psi), g))


def phi_psi(v: ArrayLike, psi: float, g: float) -> Array:
    """Physical input ``u = [T, phi, theta] (3,)`` producing virtual acceleration ``v`` (eq. 4).

    Raises:
        DomainError: if ``v3 <= -g`` (eq. 5 holds only for ``v3 > -g``) or ``v`` is not finite.
    """
    v1, v2, v3 = np.asarray(v, dtype=float)
    if not np.all(np.isfinite([v1, v2, v3])):
        raise DomainError(f"phi_psi: virtual input v = {[v1, v2, v3]} is not finite")
    if v3 + g <= 0.0:
        raise DomainError(f"phi_psi: v3 = {v3:.4g} m/s^2 is outside the domain v3 > -g = {-g:.4g} (eq. 4)")
    T = float(np.sqrt(v1**2 + v2**2 + (v3 + g) ** 2))
    s, c = np.sin(psi), np.cos(psi)
    phi = float(np.arcsin(np.clip((v1 * s - v2 * c) / T, -1.0, 1.0)))
    theta = float(np.arctan((v1 * c + v2 * s) / (v3 + g)))
    return np.array([T, phi, theta])


def in_input_set(u: ArrayLike, T_max: float, eps_max: float, tol: float = 1e-9) -> bool:
    """Whether ``u = [T, phi, theta]`` lies in ``U`` (eq. 3).

    ``U``: ``0 <= T <= T_max`` and ``|phi|, |theta| <= eps_max``.
    """
    T, phi, theta = np.asarray(u, dtype=float)
    return bool(-tol <= T <= T_max + tol and abs(phi) <= eps_max + tol and abs(theta) <= eps_max + tol)
