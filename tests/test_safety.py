"""The pure safety monitor (firmware_bridge.safety)."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from firmware_bridge.safety import (
    EVENT_ACTIONS,
    SafetyAction,
    SafetyConfig,
    SafetyConfigError,
    SafetyEvent,
    SafetyMonitor,
)
from flatmpc.status import SolveStatus

INSIDE = (0.0, 0.0, 1.0)


def test_every_event_has_a_defined_action() -> None:
    assert set(EVENT_ACTIONS) == set(SafetyEvent)
    assert EVENT_ACTIONS[SafetyEvent.OPERATOR_STOP] is SafetyAction.STOP
    assert EVENT_ACTIONS[SafetyEvent.MOCAP_LOST] is SafetyAction.LAND
    assert EVENT_ACTIONS[SafetyEvent.RADIO_ERROR] is SafetyAction.STOP


def test_the_default_land_threshold_leaves_margin_over_the_firmware_shutdown() -> None:
    assert SafetyConfig().min_vbat >= 3.2


def test_quiet_flight_continues() -> None:
    mon = SafetyMonitor(SafetyConfig(mocap_timeout_s=0.1))
    for i in range(100):
        t = i * 0.01
        mon.observe_pose(t, INSIDE)
        mon.observe_solver(t, SolveStatus.OPTIMAL)
        mon.observe_radio(t, None)
        mon.observe_battery(t, 3.9)
        assert mon.check(t).ok


def test_mocap_lost_longer_than_the_timeout_lands() -> None:
    mon = SafetyMonitor(SafetyConfig(mocap_timeout_s=0.2))
    mon.observe_pose(0.0, INSIDE)
    for t in (0.05, 0.1, 0.2):
        mon.observe_pose(t, (float("nan"),) * 3)  # hidden body
        assert mon.check(t).ok
    v = mon.check(0.21)
    assert v.event is SafetyEvent.MOCAP_LOST and v.action is SafetyAction.LAND
    assert "ms" in v.reason and v.t == 0.21


def test_a_large_breach_stops_and_beats_an_earlier_landing() -> None:
    mon = SafetyMonitor(SafetyConfig(mocap_timeout_s=0.1, fence_max=(1.0, 1.0, 2.0), fence_frames=2))
    mon.check(0.5)  # mocap lost -> LAND
    assert mon.verdict.action is SafetyAction.LAND
    mon.observe_pose(0.6, (1.3, 0.0, 1.0))
    assert mon.check(0.6).event is SafetyEvent.MOCAP_LOST  # one frame outside is not a breach
    mon.observe_pose(0.61, (1.3, 0.0, 1.0))
    v = mon.check(0.61)
    assert v.event is SafetyEvent.FLYAWAY and v.action is SafetyAction.STOP
    assert "1.30" in v.reason and "0.30 m outside" in v.reason
    assert [e.event for e in mon.events] == [SafetyEvent.MOCAP_LOST, SafetyEvent.FLYAWAY]


def test_a_small_breach_lands_and_one_bad_frame_does_nothing() -> None:
    mon = SafetyMonitor(SafetyConfig(fence_max=(1.0, 1.0, 2.0), fence_frames=3, fence_stop_margin_m=0.25))
    for i, x in enumerate([0.9, 1.5, 0.9, 1.1, 1.1]):  # a lone outlier, then two frames outside
        mon.observe_pose(0.01 * i, (x, 0.0, 1.0))
        assert mon.check(0.01 * i).ok
    mon.observe_pose(0.05, (1.1, 0.0, 1.0))
    v = mon.check(0.05)
    assert v.event is SafetyEvent.GEOFENCE and v.action is SafetyAction.LAND


def test_a_flyaway_speed_stops() -> None:
    mon = SafetyMonitor(SafetyConfig(max_speed_mps=2.0))
    mon.observe_pose(0.0, INSIDE, speed_mps=1.9)
    assert mon.check(0.0).ok
    mon.observe_pose(0.01, INSIDE, speed_mps=2.1)
    assert mon.check(0.01).event is SafetyEvent.FLYAWAY


def test_first_operator_request_lands_the_second_stops() -> None:
    mon = SafetyMonitor()
    mon.operator_request(0.0, 1, "SIGINT")
    v = mon.check(0.0)
    assert v.event is SafetyEvent.OPERATOR_LAND and v.action is SafetyAction.LAND and "SIGINT" in v.reason
    mon.operator_request(0.1, 2, "SIGINT")
    v = mon.check(0.1)
    assert v.event is SafetyEvent.OPERATOR_STOP and v.action is SafetyAction.STOP
    assert [e.event for e in mon.events] == [SafetyEvent.OPERATOR_LAND, SafetyEvent.OPERATOR_STOP]


def test_steps_slower_than_ts_every_time_raise_a_stall() -> None:
    mon = SafetyMonitor(SafetyConfig(max_overruns=3, mocap_timeout_s=10))
    for d in (0.25, 0.25, 0.1, 0.25, 0.25):
        mon.observe_step_time(0.0, d, 0.2)
    assert mon.check(0.0).ok
    mon.observe_step_time(0.0, 0.25, 0.2)
    v = mon.check(0.0)
    assert v.event is SafetyEvent.CONTROL_STALL and v.action is SafetyAction.LAND


def test_later_events_are_recorded_without_changing_the_action() -> None:
    mon = SafetyMonitor(SafetyConfig(mocap_timeout_s=10))
    mon.log_failed(0.0, "No space left on device")
    mon.observe_battery(0.0, 3.0)
    mon.observe_battery(2.0, 3.0)
    assert mon.check(2.0).event is SafetyEvent.LOG_FAILURE
    assert [e.event for e in mon.events] == [SafetyEvent.LOG_FAILURE, SafetyEvent.LOW_BATTERY]


def test_a_stop_is_never_downgraded() -> None:
    mon = SafetyMonitor()
    mon.operator_request(0.0, 2, "SIGTERM")
    for _ in range(10):
        mon.observe_solver(0.0, SolveStatus.INFEASIBLE)
    v = mon.check(0.0)
    assert v.event is SafetyEvent.OPERATOR_STOP and "SIGTERM" in v.reason


def test_solver_failure_streak_lands_only_when_consecutive() -> None:
    mon = SafetyMonitor(SafetyConfig(max_solver_failures=3))
    seq = [
        SolveStatus.INFEASIBLE,
        SolveStatus.INFEASIBLE,
        SolveStatus.OPTIMAL,
        SolveStatus.ITERATION_LIMIT,
        SolveStatus.NUMERICAL_FAILURE,
    ]
    for s in seq:
        mon.observe_pose(0.0, INSIDE)
        mon.observe_solver(0.0, s)
    assert mon.check(0.0).ok
    mon.observe_solver(0.0, SolveStatus.INFEASIBLE)
    v = mon.check(0.0)
    assert v.event is SafetyEvent.SOLVER_FAILURES and v.action is SafetyAction.LAND
    assert "INFEASIBLE" in v.reason


def test_radio_error_stops() -> None:
    mon = SafetyMonitor()
    mon.observe_pose(0.0, INSIDE)
    mon.observe_radio(0.0, "Connection refused")
    v = mon.check(0.0)
    assert v.event is SafetyEvent.RADIO_ERROR and v.action is SafetyAction.STOP
    assert "Connection refused" in v.reason


def test_low_battery_must_persist() -> None:
    mon = SafetyMonitor(SafetyConfig(min_vbat=3.2, battery_hold_s=0.5, mocap_timeout_s=10))
    mon.observe_battery(0.0, 3.0)
    mon.observe_battery(0.3, 3.5)  # a sag spike, recovered
    mon.observe_battery(0.4, 3.1)
    mon.observe_battery(0.8, 3.1)
    assert mon.check(0.8).ok
    mon.observe_battery(0.9, 3.1)
    assert mon.check(0.9).event is SafetyEvent.LOW_BATTERY


@pytest.mark.parametrize(
    "bad",
    [
        {"mocap_timeout_s": 0.0},
        {"fence_min": (0.0, 0.0, 0.0), "fence_max": (1.0, 0.0, 1.0)},
        {"max_solver_failures": 0},
        {"battery_hold_s": -1.0},
        {"fence_frames": 0},
        {"max_overruns": 0},
    ],
)
def test_config_is_validated(bad: dict[str, object]) -> None:
    with pytest.raises(SafetyConfigError):
        SafetyConfig(**bad)  # type: ignore[arg-type]


# --- every threshold at, just inside and just outside its boundary ---------------------------
# Values chosen exactly representable in binary, so "at the boundary" is exact.
EPS = 2.0**-20


def _verdict_after(mon: SafetyMonitor, t: float) -> SafetyEvent:
    return mon.check(t).event


@pytest.mark.parametrize(
    ("age", "event"),
    [(0.25 - EPS, SafetyEvent.NONE), (0.25, SafetyEvent.NONE), (0.25 + EPS, SafetyEvent.MOCAP_LOST)],
)
def test_the_mocap_timeout_is_strict_and_counts_from_the_start_time(age: float, event: SafetyEvent) -> None:
    mon = SafetyMonitor(SafetyConfig(mocap_timeout_s=0.25), t_start=100.0)
    assert _verdict_after(mon, 100.0 + age) is event


def test_an_accepted_pose_resets_the_mocap_timeout_and_a_hidden_one_does_not() -> None:
    mon = SafetyMonitor(SafetyConfig(mocap_timeout_s=0.25), t_start=0.0)
    mon.observe_pose(0.5, INSIDE)
    assert mon.check(0.75).ok
    mon.observe_pose(0.7, None)  # no pose
    mon.observe_pose(0.7, (0.0, float("inf"), 1.0))  # not finite
    assert mon.check(0.75 + EPS).event is SafetyEvent.MOCAP_LOST
    v = mon.verdict
    assert v.action is SafetyAction.LAND and v.t == 0.75 + EPS
    assert v.reason == "no valid mocap pose for 250 ms (limit 250 ms)"
    mon = SafetyMonitor(SafetyConfig(mocap_timeout_s=2.0), t_start=0.0)
    assert mon.check(3.0).reason == "no valid mocap pose for 3000 ms (limit 2000 ms)"


FENCE = SafetyConfig(
    fence_min=(-1.0, -2.0, -0.5),
    fence_max=(1.0, 2.0, 3.0),
    fence_frames=1,
    fence_stop_margin_m=0.25,
    mocap_timeout_s=1e9,
)


def _corner_cases() -> list[tuple[int, float, float]]:
    """(axis, bound, direction outward) for the six faces of FENCE."""
    return [(i, FENCE.fence_min[i], -1.0) for i in range(3)] + [
        (i, FENCE.fence_max[i], 1.0) for i in range(3)
    ]


@pytest.mark.parametrize(("axis", "bound", "out"), _corner_cases())
@pytest.mark.parametrize(
    ("depth", "event"),
    [
        (-EPS, SafetyEvent.NONE),  # just inside
        (0.0, SafetyEvent.NONE),  # on the face: inside, bounds included
        (EPS, SafetyEvent.GEOFENCE),  # just outside: lands
        (0.25, SafetyEvent.GEOFENCE),  # at the stop margin: still lands
        (0.25 + EPS, SafetyEvent.FLYAWAY),  # past the margin: stops
    ],
)
def test_every_face_of_the_geofence_at_its_boundary(
    axis: int, bound: float, out: float, depth: float, event: SafetyEvent
) -> None:
    p = [0.0, 0.0, 1.0]
    p[axis] = bound + out * depth
    assert FENCE.breach(p) == max(depth, 0.0)
    assert FENCE.inside(p) is (depth <= 0.0)
    mon = SafetyMonitor(FENCE)
    mon.observe_pose(5.0, p)
    v = mon.check(5.0)
    assert v.event is event and v.t == (None if event is SafetyEvent.NONE else 5.0)
    assert (
        v.action
        is {
            SafetyEvent.NONE: SafetyAction.CONTINUE,
            SafetyEvent.GEOFENCE: SafetyAction.LAND,
            SafetyEvent.FLYAWAY: SafetyAction.STOP,
        }[event]
    )


def test_the_breach_is_the_deepest_axis() -> None:
    column = np.array([[1.5], [-2.25], [3.125]])  # any shape of 3 numbers is one position
    assert FENCE.breach(column) == 0.5 and not FENCE.inside(column)
    mon = SafetyMonitor(FENCE)
    mon.observe_pose(0.0, column)
    assert mon.check(0.0).reason.startswith("position (1.50, -2.25, 3.12) m 0.50 m outside")
    assert FENCE.breach((1.5, -2.25, 3.125)) == 0.5
    assert FENCE.breach((-1.125, 0.0, -0.75)) == 0.25
    assert FENCE.breach((0.0, 0.0, 0.0)) == 0.0


@pytest.mark.parametrize("frames", [1, 2, 4])
def test_a_breach_needs_fence_frames_poses_in_a_row(frames: int) -> None:
    mon = SafetyMonitor(replace(FENCE, fence_frames=frames))
    outside = (1.125, 0.0, 1.0)
    for _ in range(3):  # an inside pose resets the count
        for _ in range(frames - 1):
            mon.observe_pose(0.0, outside)
        mon.observe_pose(0.0, INSIDE)
    assert mon.check(0.0).ok
    for _ in range(frames - 1):
        mon.observe_pose(0.0, outside)
        assert mon.check(0.0).ok
    mon.observe_pose(0.0, outside)
    v = mon.check(0.0)
    assert v.event is SafetyEvent.GEOFENCE and "1.12, 0.00, 1.00" in v.reason and "0.12 m outside" in v.reason
    mon.observe_pose(0.0, outside)  # still outside: still a breach, and only one event
    assert [e.event for e in mon.events] == [SafetyEvent.GEOFENCE]


def test_a_hidden_pose_does_not_reset_the_breach_count() -> None:
    mon = SafetyMonitor(replace(FENCE, fence_frames=2))
    mon.observe_pose(0.0, (1.125, 0.0, 1.0))
    mon.observe_pose(0.01, (float("nan"),) * 3)
    mon.observe_pose(0.02, (1.125, 0.0, 1.0))
    assert mon.check(0.02).event is SafetyEvent.GEOFENCE


@pytest.mark.parametrize(
    ("speed", "event"),
    [
        (2.0 - EPS, SafetyEvent.NONE),
        (2.0, SafetyEvent.NONE),
        (2.0 + EPS, SafetyEvent.FLYAWAY),
        (float("nan"), SafetyEvent.NONE),
        (float("inf"), SafetyEvent.NONE),
    ],
)
def test_the_speed_limit_is_strict_and_ignores_non_finite_estimates(speed: float, event: SafetyEvent) -> None:
    mon = SafetyMonitor(replace(FENCE, max_speed_mps=2.0))
    mon.observe_pose(0.0, INSIDE, speed_mps=speed)
    v = mon.check(0.0)
    assert v.event is event
    if event is SafetyEvent.FLYAWAY:
        assert v.action is SafetyAction.STOP and v.t == 0.0
        assert v.reason == "speed 2.00 m/s at (0.00, 0.00, 1.00) over 2.0 m/s"


def test_a_fast_pose_outside_is_one_flyaway_event() -> None:
    mon = SafetyMonitor(FENCE)
    mon.observe_pose(0.0, (1.125, 0.0, 1.0), speed_mps=9.0)
    assert [e.event for e in mon.events] == [SafetyEvent.GEOFENCE, SafetyEvent.FLYAWAY]
    assert mon.check(0.0).event is SafetyEvent.FLYAWAY


@pytest.mark.parametrize("limit", [1, 3])
def test_solver_failures_end_the_flight_at_exactly_the_limit(limit: int) -> None:
    mon = SafetyMonitor(replace(FENCE, max_solver_failures=limit))
    for _ in range(limit - 1):
        mon.observe_solver(0.0, SolveStatus.INFEASIBLE)
    assert mon.check(0.0).ok
    mon.observe_solver(0.0, SolveStatus.OPTIMAL)
    for _ in range(limit - 1):
        mon.observe_solver(0.0, SolveStatus.ITERATION_LIMIT)
    assert mon.check(0.0).ok
    mon.observe_solver(0.5, SolveStatus.NUMERICAL_FAILURE)
    v = mon.check(0.5)
    assert v.event is SafetyEvent.SOLVER_FAILURES and v.t == 0.5
    assert v.reason == f"{limit} solver failures in a row (last: NUMERICAL_FAILURE)"


@pytest.mark.parametrize("limit", [1, 3])
def test_overruns_count_only_steps_strictly_over_the_budget(limit: int) -> None:
    mon = SafetyMonitor(replace(FENCE, max_overruns=limit))
    for _ in range(2 * limit):
        mon.observe_step_time(0.0, 0.125, 0.125)  # at the budget: not an overrun
    for _ in range(limit - 1):
        mon.observe_step_time(0.0, 0.125 + EPS, 0.125)
    mon.observe_step_time(0.0, 0.0625, 0.125)  # on time: resets
    for _ in range(limit - 1):
        mon.observe_step_time(0.0, 0.125 + EPS, 0.125)
    assert mon.check(0.0).ok
    mon.observe_step_time(0.25, 4.0, 0.125)
    v = mon.check(0.25)
    assert v.event is SafetyEvent.CONTROL_STALL and v.action is SafetyAction.LAND and v.t == 0.25
    assert v.reason == f"{limit} control steps in a row over their 125 ms budget (last 4000 ms)"
    mon = SafetyMonitor(replace(FENCE, max_overruns=1))
    mon.observe_step_time(0.0, 3.0, 2.0)
    assert mon.verdict.reason == "1 control steps in a row over their 2000 ms budget (last 3000 ms)"


def test_a_stalled_step_lands_at_once() -> None:
    mon = SafetyMonitor(FENCE)
    mon.control_stalled(1.5, 3.0)
    v = mon.check(1.5)
    assert (v.event, v.action, v.t, v.reason) == (
        SafetyEvent.CONTROL_STALL,
        SafetyAction.LAND,
        1.5,
        "control step stalled for 3000 ms",
    )


def test_a_healthy_radio_report_is_no_event() -> None:
    mon = SafetyMonitor(FENCE)
    mon.observe_radio(0.0, None)
    assert mon.check(0.0).ok and mon.events == []
    mon.observe_radio(0.25, "")  # an empty message is still an error
    v = mon.check(0.25)
    assert v.event is SafetyEvent.RADIO_ERROR and v.t == 0.25 and v.reason == "radio error: "


@pytest.mark.parametrize(("vbat", "low"), [(3.25 - EPS, True), (3.25, False), (3.25 + EPS, False)])
def test_the_battery_threshold_is_strict(vbat: float, low: bool) -> None:
    mon = SafetyMonitor(replace(FENCE, min_vbat=3.25, battery_hold_s=0.5))
    mon.observe_battery(10.0, vbat)
    mon.observe_battery(10.5, vbat)
    assert (mon.check(10.5).event is SafetyEvent.LOW_BATTERY) is low


@pytest.mark.parametrize(("held", "low"), [(0.5 - EPS, False), (0.5, True), (0.5 + EPS, True)])
def test_the_battery_must_stay_low_for_the_hold_time(held: float, low: bool) -> None:
    mon = SafetyMonitor(replace(FENCE, min_vbat=3.25, battery_hold_s=0.5))
    mon.observe_battery(10.0, 3.0)
    mon.observe_battery(10.25, 3.0)  # still low: the hold counts from the first low sample
    mon.observe_battery(10.0 + held, 3.0)
    v = mon.check(10.0 + held)
    assert (v.event is SafetyEvent.LOW_BATTERY) is low
    if low:
        assert v.action is SafetyAction.LAND and v.t == 10.0 + held
        assert v.reason.startswith("battery 3.00 V under 3.25 V for 0.5 s")


def test_a_zero_battery_hold_lands_on_the_first_low_sample_and_nan_is_ignored() -> None:
    mon = SafetyMonitor(replace(FENCE, min_vbat=3.25, battery_hold_s=0.0))
    mon.observe_battery(0.0, float("nan"))
    assert mon.check(0.0).ok
    mon.observe_battery(1.0, 3.0)
    assert mon.check(1.0).event is SafetyEvent.LOW_BATTERY


def test_a_nan_battery_sample_neither_starts_nor_resets_the_hold() -> None:
    mon = SafetyMonitor(replace(FENCE, min_vbat=3.25, battery_hold_s=0.5))
    mon.observe_battery(0.0, 3.0)
    mon.observe_battery(0.25, float("nan"))
    mon.observe_battery(0.5, 3.0)
    assert mon.check(0.5).event is SafetyEvent.LOW_BATTERY


@pytest.mark.parametrize(
    ("count", "event"),
    [
        (0, SafetyEvent.NONE),
        (1, SafetyEvent.OPERATOR_LAND),
        (2, SafetyEvent.OPERATOR_STOP),
        (3, SafetyEvent.OPERATOR_STOP),
    ],
)
def test_operator_requests_by_count(count: int, event: SafetyEvent) -> None:
    mon = SafetyMonitor(FENCE)
    mon.operator_request(2.0, count, "SIGTERM")
    v = mon.check(2.0)
    assert v.event is event
    if count == 1:
        assert v.reason == "SIGTERM: landing (again to stop the motors)" and v.t == 2.0
    if count >= 2:
        assert v.reason == "SIGTERM: second request, motors off" and v.t == 2.0


def test_a_pose_without_a_speed_is_not_a_flyaway() -> None:
    mon = SafetyMonitor(replace(FENCE, max_speed_mps=0.5))
    mon.observe_pose(0.0, INSIDE)
    assert mon.check(0.0).ok


def test_operator_request_names_the_operator_by_default() -> None:
    mon = SafetyMonitor(FENCE)
    mon.operator_request(0.0, 1)
    assert mon.verdict.reason.startswith("operator: ")


def test_a_log_failure_lands() -> None:
    mon = SafetyMonitor(FENCE)
    mon.log_failed(3.0, "disk full")
    v = mon.check(3.0)
    assert (v.event, v.action, v.t, v.reason) == (
        SafetyEvent.LOG_FAILURE,
        SafetyAction.LAND,
        3.0,
        "flight log failed: disk full",
    )


# --- precedence of simultaneous verdicts -------------------------------------------------------
def _raise_each(mon: SafetyMonitor, event: SafetyEvent, t: float) -> None:
    """Make ``event`` happen at ``t``."""
    if event is SafetyEvent.MOCAP_LOST:
        mon.check(t + 2e9)
    elif event is SafetyEvent.GEOFENCE:
        mon.observe_pose(t, (1.125, 0.0, 1.0))
    elif event is SafetyEvent.FLYAWAY:
        mon.observe_pose(t, INSIDE, speed_mps=99.0)
    elif event is SafetyEvent.SOLVER_FAILURES:
        for _ in range(FENCE.max_solver_failures):
            mon.observe_solver(t, SolveStatus.INFEASIBLE)
    elif event is SafetyEvent.CONTROL_STALL:
        mon.control_stalled(t, 1.0)
    elif event is SafetyEvent.RADIO_ERROR:
        mon.observe_radio(t, "lost")
    elif event is SafetyEvent.LOW_BATTERY:
        mon.observe_battery(t, 2.5)
        mon.observe_battery(t + FENCE.battery_hold_s, 2.5)
    elif event is SafetyEvent.OPERATOR_LAND:
        mon.operator_request(t, 1)
    elif event is SafetyEvent.OPERATOR_STOP:
        mon.operator_request(t, 2)
    elif event is SafetyEvent.LOG_FAILURE:
        mon.log_failed(t, "disk")


EVENTS = [e for e in SafetyEvent if e is not SafetyEvent.NONE]


@pytest.mark.parametrize("first", EVENTS)
@pytest.mark.parametrize("second", EVENTS)
def test_the_verdict_is_the_first_of_the_most_drastic_events(first: SafetyEvent, second: SafetyEvent) -> None:
    mon = SafetyMonitor(FENCE)
    _raise_each(mon, first, 0.0)
    assert mon.verdict.event is first and mon.verdict.action is EVENT_ACTIONS[first]
    _raise_each(mon, second, 10.0)
    v = mon.verdict
    expected = second if EVENT_ACTIONS[second].value > EVENT_ACTIONS[first].value else first
    assert v.event is expected and v.action is EVENT_ACTIONS[expected]
    assert [e.event for e in mon.events] == ([first] if first is second else [first, second])
    assert mon.events[0].t is not None and mon.events[0].t <= 2e9


def test_an_event_is_recorded_once_with_its_first_time() -> None:
    mon = SafetyMonitor(FENCE)
    mon.observe_radio(1.0, "a")
    mon.observe_radio(2.0, "b")
    assert [(e.event, e.t, e.reason) for e in mon.events] == [
        (SafetyEvent.RADIO_ERROR, 1.0, "radio error: a")
    ]
    assert mon.verdict.t == 1.0


def test_the_verdict_property_does_not_check_the_timeout() -> None:
    mon = SafetyMonitor(SafetyConfig(mocap_timeout_s=0.25), t_start=0.0)
    assert mon.verdict.ok and mon.verdict is mon.check(0.25)
    mon.check(1.0)
    assert mon.verdict.event is SafetyEvent.MOCAP_LOST and not mon.verdict.ok


def test_severity_order() -> None:
    assert [a.value for a in (SafetyAction.CONTINUE, SafetyAction.LAND, SafetyAction.STOP)] == [0, 1, 2]
    assert {e: a.name for e, a in EVENT_ACTIONS.items()} == {
        SafetyEvent.NONE: "CONTINUE",
        SafetyEvent.MOCAP_LOST: "LAND",
        SafetyEvent.GEOFENCE: "LAND",
        SafetyEvent.FLYAWAY: "STOP",
        SafetyEvent.SOLVER_FAILURES: "LAND",
        SafetyEvent.CONTROL_STALL: "LAND",
        SafetyEvent.RADIO_ERROR: "STOP",
        SafetyEvent.LOW_BATTERY: "LAND",
        SafetyEvent.OPERATOR_LAND: "LAND",
        SafetyEvent.OPERATOR_STOP: "STOP",
        SafetyEvent.LOG_FAILURE: "LAND",
    }


def test_defaults_are_the_documented_thresholds() -> None:
    c = SafetyConfig()
    assert (c.mocap_timeout_s, c.fence_min, c.fence_max, c.fence_stop_margin_m, c.fence_frames) == (
        0.2,
        (-1.5, -1.5, -0.1),
        (1.5, 1.5, 2.0),
        0.25,
        3,
    )
    assert (c.max_speed_mps, c.max_solver_failures, c.max_overruns, c.min_vbat, c.battery_hold_s) == (
        3.0,
        5,
        5,
        3.2,
        1.0,
    )
    mon = SafetyMonitor()
    assert mon.config == c and mon.check(0.2).ok  # t_start defaults to 0


@pytest.mark.parametrize(
    "edge",
    [
        {"mocap_timeout_s": EPS},
        {"fence_min": (0.0, 0.0, 0.0), "fence_max": (EPS, EPS, EPS)},
        {"fence_stop_margin_m": 0.0},
        {"fence_frames": 1},
        {"max_speed_mps": EPS},
        {"max_solver_failures": 1},
        {"max_overruns": 1},
        {"battery_hold_s": 0.0},
    ],
)
def test_config_accepts_its_edges(edge: dict[str, object]) -> None:
    SafetyConfig(**edge)  # type: ignore[arg-type]


@pytest.mark.parametrize(
    "bad",
    [
        {"mocap_timeout_s": -EPS},
        {"mocap_timeout_s": float("nan")},
        {"fence_min": (0.0, 0.0, 0.0), "fence_max": (1.0, 1.0, -EPS)},
        {"fence_min": (0.0, 1.0, 0.0), "fence_max": (1.0, 1.0, 1.0)},
        {"fence_min": (0.0, 0.0), "fence_max": (1.0, 1.0)},
        {"fence_min": (0.0, 0.0, 0.0), "fence_max": (1.0, 1.0, 1.0, 1.0)},
        {"fence_min": (0.0, 0.0, 0.0, 0.0), "fence_max": (1.0, 1.0, 1.0)},
        {"fence_stop_margin_m": -EPS},
        {"max_speed_mps": 0.0},
        {"max_speed_mps": float("nan")},
        {"max_overruns": -1},
    ],
)
def test_config_rejects_past_its_edges(bad: dict[str, object]) -> None:
    field = next(iter(bad))
    words = {"fence_min": "fence_min < fence_max on x, y, z", "max_overruns": "must be at least 1"}
    with pytest.raises(SafetyConfigError, match=words.get(field, field)):
        SafetyConfig(**bad)  # type: ignore[arg-type]


@pytest.mark.parametrize(
    ("bad", "message"),
    [
        ({"mocap_timeout_s": 0.0}, "mocap_timeout_s must be > 0, got 0.0"),
        ({"fence_frames": 0}, "fence_stop_margin_m >= 0, fence_frames >= 1, max_speed_mps > 0 needed"),
        ({"max_solver_failures": 0}, "max_solver_failures and max_overruns must be at least 1"),
        ({"battery_hold_s": -1.0}, "battery_hold_s must be >= 0"),
    ],
)
def test_config_errors_say_what_is_wrong(bad: dict[str, object], message: str) -> None:
    with pytest.raises(SafetyConfigError) as info:
        SafetyConfig(**bad)  # type: ignore[arg-type]
    assert str(info.value) == message
