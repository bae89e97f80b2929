"""The one-step tube guarantee (eqs. 24-26), checked honestly, and the realized disturbance (eq. 21).

The guarantee of the tube law ``v~_k = v~*_k + K (x~_k - x~*_k)`` (eq. 24) is that the *next* error
stays in the tube the controller predicted one step earlier,

    x~_{k+1} in x~*_{1|k} (+) Z,    x~*_{1|k} = A_d x~*_k + B_d v~*_k,

and it holds whenever the realized disturbance ``w_k = x~_{k+1} - A_d x~_k - B_d v~_k`` lies in
``W``, because ``x~_{k+1} - x~*_{1|k} = A_cl (x~_k - x~*_k) + w_k`` and ``A_cl Z (+) W inside Z``.
``v~_k`` is the tube law's input: with offset-free action the compensation is left in ``w_k``
(:mod:`flatmpc.offset_free`). The check ``x~_k - x~*_k in Z`` (constraint 23b) says nothing: the
solver enforces it.

One function per quantity, used by the controller's recovery trigger
(:class:`flatmpc.controller.TubeController`), the simulation (:func:`flatmpc.simulate.run_episode`)
and the flight bridge (``firmware_bridge.flight``), so that all three count the same thing.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike

from flatmpc.command import Command
from flatmpc.flatness import Array
from flatmpc.sets import Polytope
from flatmpc.synthesis import TubeDesign

W_TOL = 1e-9
"""Relative round-off allowed before a realized ``|w_k,i|`` counts as outside ``w_max,i``."""
TUBE_TOL = 1e-7
"""Tolerance of the one-step tube check (the facets of ``Z`` are scaled to unit norm), m or m/s."""


def applied_tilde(command: Command, v_ref: ArrayLike) -> Array:
    """The tube law's input ``v~_k = v_k - v_ref_k - c_k (3,)`` (m/s^2), ``c_k`` the compensation."""
    return np.asarray(command.v, dtype=float) - np.asarray(v_ref, dtype=float) - command.compensation


def realized_w(design: TubeDesign, x_tilde: ArrayLike, v_tilde: ArrayLike, x_tilde_next: ArrayLike) -> Array:
    """``w_k = x~_{k+1} - A_d x~_k - B_d v~_k (6,)`` (eq. 21): what the tube had to absorb."""
    return np.asarray(x_tilde_next) - design.A @ np.asarray(x_tilde) - design.B @ np.asarray(v_tilde)


def has_plan(command: Command) -> bool:
    """Whether ``command`` came from eq. 24 with a nominal plan (not a fallback, not recovery)."""
    return command.status.ok and not command.recovery


def in_tube(design: TubeDesign, tube: Polytope, command: Command, x_tilde_next: ArrayLike) -> bool:
    """``x~_{k+1} in x~*_{1|k} (+) tube`` for the plan of ``command`` (``tube``: ``design.Z``, or
    a multiple of it).

    A command without a plan (:func:`has_plan` false) has no tube: False.
    """
    if not has_plan(command):
        return False
    predicted = design.A @ command.x_nominal + design.B @ command.v_nominal  # x~*_{1|k}
    return bool(tube.contains(np.asarray(x_tilde_next) - predicted, tol=TUBE_TOL)[0])


def w_ratio(w: ArrayLike, w_max: ArrayLike) -> Array:
    """Per step the largest ``|w_k,i| / w_max,i`` of ``w (n, 6)``: shape (n,); above 1, outside W."""
    w = np.asarray(w, dtype=float).reshape(-1, 6)
    if w.shape[0] == 0:
        return np.zeros(0)
    return np.max(np.abs(w) / np.asarray(w_max, dtype=float), axis=1)


def outside_w(ratio: ArrayLike) -> Array:
    """Which steps' ``w_k`` lie outside ``W`` (beyond round-off), from :func:`w_ratio`."""
    return np.asarray(ratio) > 1.0 + W_TOL
