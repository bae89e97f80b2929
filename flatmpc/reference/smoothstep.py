"""The quintic smoothstep ``s(u) = 10u^3 - 15u^4 + 6u^5``: a rest-to-rest profile of minimum jerk.

``s`` rises from 0 to 1 on ``[0, 1]`` with zero first and second derivatives at both ends, so a
motion ``p0 + (p1 - p0) s(t / T)`` starts and ends at rest with zero acceleration (C^2 joins).
Ref. 2's transitions from and to hover (:mod:`~flatmpc.reference.circle`, eq. 28) and the bridge's
take-off and landing segments (:mod:`firmware_bridge.flight`) use this one function.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike

from flatmpc.flatness import Array

MIN_JERK_PEAK_SPEED = 1.875
"""``max s' = s'(1/2) = 15/8``: the peak speed of a segment, in units of distance / duration."""


def smoothstep(u: ArrayLike, nu: int = 0) -> Array:
    """The ``nu``-th derivative (``nu`` in 0, 1, 2) of ``s`` at ``clip(u, 0, 1)``, same shape as ``u``.

    ``s`` is 0 before 0 and 1 after 1; its first and second derivatives vanish there, so clipping
    gives them exactly: ``s' = 30u^2 (1 - u)^2``, ``s'' = 60u (1 - u)(1 - 2u)``.
    """
    c = np.clip(np.asarray(u, dtype=float), 0.0, 1.0)
    if nu == 0:
        return c**3 * (10.0 - 15.0 * c + 6.0 * c**2)
    if nu == 1:
        return 30.0 * c**2 * (1.0 - c) ** 2
    if nu == 2:
        return 60.0 * c * (1.0 - c) * (1.0 - 2.0 * c)
    raise ValueError(f"smoothstep: derivative order nu = {nu} must be 0, 1 or 2")


def smoothstep_integral(u: ArrayLike) -> Array:
    """``int_0^u s``: 0 below 0, ``2.5u^4 - 3u^5 + u^6`` on [0, 1], ``u - 1/2`` beyond (s = 1 there)."""
    x = np.asarray(u, dtype=float)
    c = np.clip(x, 0.0, 1.0)
    return c**4 * (2.5 - 3.0 * c + c**2) + np.maximum(x - 1.0, 0.0)
