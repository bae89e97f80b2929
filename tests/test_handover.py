"""The reference's hand-overs: a flight takes off to its first point at rest and lands from its last
at rest, so a reference that starts or ends in motion is refused before take-off
(:func:`firmware_bridge.preflight.handover_check`)."""

from __future__ import annotations

import numpy as np
import pytest

from firmware_bridge.flight import FlightError
from firmware_bridge.preflight import handover_check
from flatmpc.config import Config
from flatmpc.reference import Reference, circle, waypoints
from flatmpc.reference.base import from_velocities
from flatmpc.synthesis import TubeDesign

from .test_flight_unit import X0, Y0, rig

NAME = "reference starts and ends at rest"


def velocity_slice(design: TubeDesign, axis: int) -> float:
    """The largest ``s`` with ``s e_(2 axis + 1)`` in ``Z``: the smallest ``b_i / A_i,j`` over the
    rows of ``Z`` that grow along that velocity (Z holds 0, so every ``b_i`` >= 0)."""
    column = design.Z.A[:, 2 * axis + 1]
    grows = column > 1e-12
    return float(np.min(design.Z.b[grows] / column[grows]))


def braking(config: Config, v_start: np.ndarray, v_end: np.ndarray, steps: int = 20) -> Reference:
    """A reference at 1 m whose velocity goes linearly from ``v_start`` to ``v_end`` (m/s)."""
    s = np.linspace(0.0, 1.0, steps + 1)[:, None]
    vel = (1 - s) * v_start + s * v_end
    return from_velocities("braking", config.model.ts, np.array([X0, Y0, 1.0]), vel)


@pytest.mark.parametrize("make", [waypoints, circle])
def test_the_paper_references_start_and_end_at_rest(make, design: TubeDesign, config: Config) -> None:  # type: ignore[no-untyped-def]
    check = handover_check(design, make(config))
    assert check.ok and check.name == NAME and "starts at 0.000 m/s, ends at 0.000 m/s" in check.detail


@pytest.mark.parametrize("axis", [0, 1, 2])
@pytest.mark.parametrize("sign", [1.0, -1.0])
@pytest.mark.parametrize("end", ["start", "end"])
def test_a_hand_over_speed_just_inside_z_passes_and_just_outside_is_refused(
    design: TubeDesign, config: Config, axis: int, sign: float, end: str
) -> None:
    limit = velocity_slice(design, axis)
    assert 0.01 < limit < 1.0
    for scale, ok in ((0.99, True), (1.01, False)):
        v = np.zeros(3)
        v[axis] = sign * scale * limit
        ref = braking(config, v, np.zeros(3)) if end == "start" else braking(config, np.zeros(3), v)
        check = handover_check(design, ref)
        assert check.ok is ok, (scale, check.detail)
        if not ok:
            assert f"{'starts' if end == 'start' else 'ends'} moving at" in check.detail
            assert ("ends moving" in check.detail) is (end == "end")


def test_a_refused_hand_over_names_both_ends_and_the_way_out(design: TubeDesign, config: Config) -> None:
    v = np.array([0.4, 0.0, 0.0])
    check = handover_check(design, braking(config, v, v))
    assert not check.ok
    held = velocity_slice(design, 0)
    moving = f"moving at (0.400, 0.000, 0.000) m/s (Z holds at most {held:.3f} m/s that way)"
    assert f"starts {moving} and ends {moving}" in check.detail
    why = (
        "the take-off hands over and the landing starts at rest, "
        "and that jump in the error must lie in the tube Z"
    )
    assert check.detail.endswith(f": {why}; bring the reference to rest at both ends")


def test_a_flight_on_a_moving_reference_never_takes_off(design: TubeDesign, config: Config) -> None:
    """Refused in the pre-flight: the motors get their stop and no setpoint is ever sent (constant
    speed, so ``v_ref = 0`` fits the design's ``V_c^ref``)."""
    v = np.array([0.0, 0.4, 0.0])
    ref = braking(config, v, v, steps=5)
    r = rig(design, config, 0.0, reference=ref)
    with pytest.raises(FlightError, match=NAME):
        r.flight.run()
    assert len(r.link.stops) == 1 and r.link.sent == []
