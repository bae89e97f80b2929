"""Ref. 2 (eq. 28): a circle flown from and to hover through smooth transitions."""

from __future__ import annotations

import math

import numpy as np

from flatmpc.config import Config
from flatmpc.errors import ReferenceTrajectoryError
from flatmpc.reference.base import Reference, for_model, from_velocities
from flatmpc.reference.smoothstep import smoothstep, smoothstep_integral


def circle(
    config: Config,
    radius: float = 0.6,
    height: float = 0.5,
    omega: float = 0.2 * math.pi,
    laps: float = 2.0,
    ramp: float = 5.0,
    literal_y: bool = False,
) -> Reference:
    """Ref. 2 (eq. 28): ``x = r cos(theta)``, ``y = r sin(theta)``, ``z = height`` (m), from and to hover.

    Eq. 28 prints ``y = sin 0.6 omega t``; Fig. 2 shows a circle of radius 0.6 m, so we read it as
    ``y = 0.6 sin(omega t)``. ``literal_y=True`` gives the printed formula instead,
    ``y = sin(0.6 theta)`` (amplitude 1 m, frequency 0.6 omega).

    The phase ``theta(t)`` turns at ``omega`` rad/s between two transitions of ``ramp`` s in which
    the rate rises from 0 and falls back to 0 along a quintic smoothstep (the paper's "smooth
    curves" at the beginning and the end), so the position is C^3 and starts and ends at rest,
    at ``(r, 0, height)`` after ``laps`` turns, the transitions included: by default 2 turns, 1.5 at
    the full rate and half a turn in the two transitions together. The duration is
    ``2 pi laps / omega + ramp`` (25 s by default). ``v_ref`` is the mean acceleration over each
    step, so velocities are exact at the samples and positions within about
    ``r (omega ts)^2 / 12`` (under 1 mm by default) of the formula.

    Raises:
        ReferenceTrajectoryError: non-positive parameters, or ``laps`` too few to fit both
            transitions.
    """
    if min(radius, omega, laps, ramp) <= 0:
        raise ReferenceTrajectoryError(
            f"circle: radius = {radius}, omega = {omega}, laps = {laps}, ramp = {ramp} must all be > 0"
        )
    total = 2.0 * math.pi * laps
    if total < omega * ramp:
        raise ReferenceTrajectoryError(
            f"circle: {laps} laps do not fit the two {ramp} s transitions "
            f"(they alone turn {omega * ramp:.3g} rad)"
        )
    ts = config.model.ts
    T = total / omega + ramp
    t = ts * np.arange(math.ceil(T / ts - 1e-9) + 1)
    # rate = omega (s_up + s_down - 1): the transitions do not overlap.
    rate = omega * (smoothstep(t / ramp) + smoothstep((T - t) / ramp) - 1.0)
    turned = ramp * smoothstep_integral(t / ramp)  # int_0^t s(tau / ramp) dtau
    theta = omega * (
        turned + ramp * (smoothstep_integral(T / ramp) - smoothstep_integral((T - t) / ramp)) - t
    )
    amp_y, freq_y = (1.0, 0.6) if literal_y else (radius, 1.0)
    vel = np.column_stack(
        [-radius * rate * np.sin(theta), amp_y * freq_y * rate * np.cos(freq_y * theta), np.zeros_like(t)]
    )
    name = "circle-literal" if literal_y else "circle"
    ref = from_velocities(name, ts, np.array([radius, 0.0, height]), vel)
    return for_model(ref, config)
