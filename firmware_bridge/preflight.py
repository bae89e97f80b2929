"""The pre-flight checks that need the drone (thrust map, supervisor, onboard estimator start) and
the reference's hand-overs.

:meth:`firmware_bridge.flight.Flight.preflight` runs these after its own (battery, body visible,
geofence, reference, design); each returns a :class:`Check` whose ``detail`` is one line for the
pilot.

- :func:`thrust_checks`: the firmware caps the thrust field at 60000, so the thrust limit of the
  map must cover the design's ``T_max`` (eq. 3), and the hover field must lie inside the motors'
  range (:func:`firmware_bridge.wire.thrust_limit_problem`, :func:`~firmware_bridge.wire.hover_problem`).
- :func:`supervisor_check`: ``supervisor.info`` (``supervisor.c``) must say "can fly" and not
  "locked" (a drone left locked by a flight that ended without notify-setpoint-stop, or a crash,
  zeroes every setpoint until it is power-cycled).
- :func:`estimator_check`: the Kalman estimator is reset only once poses flow to the drone, with the
  mocap yaw as ``kalman.initialYaw`` (after a reset the firmware otherwise assumes +x), and the
  drone's own ``stateEstimate`` must then agree with mocap within a tolerance before take-off.
- :func:`handover_check`: the take-off ends at rest on the reference's first point and the landing
  starts at rest, so the reference must start and end (nearly) at rest.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from firmware_bridge.mocap import Pose
from firmware_bridge.radio import (
    SUPERVISOR_CAN_FLY_BIT,
    SUPERVISOR_IS_LOCKED_BIT,
    CrazyflieLink,
    RadioError,
)
from firmware_bridge.wire import ThrustMap, hover_problem, thrust_limit_problem
from flatmpc.config import ModelConfig
from flatmpc.controller import largest_step
from flatmpc.reference import Reference
from flatmpc.synthesis import TubeDesign


@dataclass(frozen=True)
class Check:
    """One pre-flight check and its outcome."""

    name: str
    ok: bool
    detail: str


def thrust_checks(thrust_map: ThrustMap, model: ModelConfig) -> list[Check]:
    """The thrust map against the design: the cap covers ``T_max`` (eq. 3), hover in range."""
    hover = thrust_map.mass_kg * model.g / thrust_map.newton_per_unit
    limit = thrust_limit_problem(thrust_map, model.T_max)
    hover_issue = hover_problem(thrust_map, model.g)
    return [
        Check(
            "thrust limit covers T_max",
            limit is None,
            limit or f"{thrust_map.T_limit:.2f} m/s^2 >= T_max {model.T_max:.2f} m/s^2",
        ),
        Check("hover thrust in range", hover_issue is None, hover_issue or f"hover at {hover:.0f}"),
    ]


def handover_check(design: TubeDesign, reference: Reference) -> Check:
    """The take-off hands over at rest to ``x_ref_0``, and the landing starts at rest from
    ``x_ref_K``: the tracking error ``x~`` (eq. 20) jumps there by the reference's velocity. Each
    jump must lie in ``Z`` (eq. 23b), an error the tube tolerates at every step; a reference that
    starts or ends in motion would otherwise begin its tracking outside the tube, or end it with a
    jump the landing brakes."""
    issues, speeds = [], []
    for where, x in (("starts", reference.x_ref[0]), ("ends", reference.x_ref[-1])):
        jump = np.zeros(6)
        jump[1::2] = x[1::2]  # Z is symmetric: the sign of the jump does not matter
        speed = float(np.linalg.norm(x[1::2]))
        speeds.append(f"{where} at {speed:.3f} m/s")
        if not design.Z.contains(jump[None, :])[0]:
            held = largest_step(np.zeros(6), jump, design.Z) * speed  # the part of it Z holds
            issues.append(
                f"{where} moving at ({', '.join(f'{v:.3f}' for v in x[1::2])}) m/s "
                f"(Z holds at most {held:.3f} m/s that way)"
            )
    name = "reference starts and ends at rest"
    if issues:
        return Check(
            name,
            False,
            f"reference {reference.name!r} {' and '.join(issues)}: the take-off hands over and the "
            "landing starts at rest, and that jump in the error must lie in the tube Z; "
            "bring the reference to rest at both ends",
        )
    return Check(name, True, f"{', '.join(speeds)} (inside Z)")


def supervisor_check(link: CrazyflieLink, timeout_s: float) -> Check:
    """``supervisor.info`` within ``timeout_s`` s: not locked, can fly (not checked if not logged)."""
    name = "supervisor can fly"
    if not link.logs_supervisor:
        return Check(name, True, "supervisor.info not logged by this firmware: not checked")
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        est = link.estimate
        if est is not None and est.supervisor_info is not None:
            info = est.supervisor_info
            if info >> SUPERVISOR_IS_LOCKED_BIT & 1:
                return Check(
                    name,
                    False,
                    f"locked (supervisor.info 0x{info:04x}): power-cycle the drone (a flight ended "
                    "without notify-setpoint-stop, or it crashed)",
                )
            if not info >> SUPERVISOR_CAN_FLY_BIT & 1:
                return Check(name, False, f"the supervisor says it cannot fly (info 0x{info:04x})")
            return Check(name, True, f"supervisor.info 0x{info:04x}")
        time.sleep(0.01)
    return Check(name, False, "no supervisor.info sample from the drone")


def estimator_check(
    link: CrazyflieLink,
    pose: Pose | None,
    last_visible: Callable[[], Pose | None],
    forwarded: Callable[[], int],
    poses_before_reset: int,
    timeout_s: float,
    position_tol_m: float,
    yaw_tol_rad: float,
) -> Check:
    """Wait for ``poses_before_reset`` poses forwarded to the drone, reset its Kalman estimator
    from ``pose``'s yaw, then wait up to ``timeout_s`` s for its ``stateEstimate`` to agree with
    the latest mocap pose within ``position_tol_m`` m and ``yaw_tol_rad`` rad."""
    name = "onboard estimator agrees with mocap"
    if not link.config.reset_estimator:
        return Check(name, True, "no reset requested: not checked")
    if pose is None:
        return Check(name, False, "no mocap pose to start it from")
    deadline = time.monotonic() + 1.0
    while forwarded() < poses_before_reset and time.monotonic() < deadline:
        time.sleep(0.005)
    if forwarded() < poses_before_reset:
        return Check(name, False, f"only {forwarded()} poses reached the drone before its reset")
    yaw = float(pose.euler[2])
    try:
        link.reset_estimator(yaw)
    except RadioError as exc:
        return Check(name, False, f"Kalman reset failed: {exc}")
    t_reset = time.monotonic()
    started = f"reset with initial yaw {math.degrees(yaw):.0f} deg"
    if not link.logs_estimate:
        return Check(name, True, f"{started}; stateEstimate not logged by this firmware: not compared")
    off = "no estimate from the drone"
    while time.monotonic() < t_reset + timeout_s:
        est, seen = link.estimate, last_visible()
        if est is not None and est.t > t_reset and est.position is not None and seen is not None:
            dp = float(np.linalg.norm(est.position - seen.position))
            dyaw = abs(math.remainder((est.yaw or 0.0) - float(seen.euler[2]), math.tau))
            off = f"position off by {dp * 100:.1f} cm, yaw by {math.degrees(dyaw):.1f} deg"
            if dp <= position_tol_m and dyaw <= yaw_tol_rad:
                return Check(name, True, f"{started}; {off}")
        time.sleep(0.01)
    return Check(name, False, f"not within {timeout_s:g} s of the reset: {off}")
