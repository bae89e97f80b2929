"""The fake QTM sees the mock drone where it is at the frame's time, even when the OS starved the
mock's physics thread (a real camera watches a drone that never pauses): the observer integrates
the mock up to now before it reads the state (:meth:`~firmware_bridge.sim.crtp_server.CrtpServer.catch_up`).
Without it, a host stall froze the drone in the camera's frames and then made it jump, the
estimator's gate rejected the jump and then re-initialized the filter mid-flight."""

from __future__ import annotations

import math
import select
import time
from typing import Any

import pytest

from firmware_bridge.sim import crtp_server
from firmware_bridge.sim.airframe import AirframeSettings
from firmware_bridge.sim.flight import BODY, SimulatedRig
from firmware_bridge.sim.mock_crazyflie import MockCrazyflie, MockSettings

STARVE_S = 0.4  # the OS runs the mock's thread only this often
LOOK_AT_S = 0.15  # when the camera looks, inside the first starved wait
Z0, G = 2.0, 9.81
FALLING = MockSettings(x0=(0.0, 0.0, 0.0, 0.0, Z0, 0.0), airframe=AirframeSettings(drag_xy=0.0, drag_z=0.0))


class _Starved:
    """``select`` as the mock's loop meets it on a starved host: each wait lasts ``STARVE_S``."""

    @staticmethod
    def select(r: Any, w: Any, x: Any, timeout: float) -> Any:
        time.sleep(STARVE_S)
        return select.select(r, w, x, 0)


@pytest.fixture
def starved(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(crtp_server, "select", _Starved)


def _free_fall_z(t: float) -> float:
    return Z0 - 0.5 * G * t**2


def _between(z: float, t_before: float, t_after: float) -> bool:
    """``z`` is the free fall's height at some time in ``[t_before, t_after]`` (1 mm of slack)."""
    return _free_fall_z(t_after) - 1e-3 <= z <= _free_fall_z(t_before) + 1e-3


def test_catch_up_integrates_the_mock_to_the_present(starved: None) -> None:
    with MockCrazyflie(FALLING) as mock:
        time.sleep(LOOK_AT_S)
        stale = mock.state()
        mock.catch_up()
        now = mock.state()
    assert stale.x[4] == pytest.approx(Z0, abs=1e-6)  # the loop has not run: the drone is frozen
    assert _between(now.x[4], stale.t, now.t)
    assert -G * now.t - 1e-2 <= now.x[5] <= -G * stale.t + 1e-2


def test_the_simulated_camera_sees_the_drone_now(starved: None) -> None:
    rig = SimulatedRig(FALLING)
    with rig.mock:
        time.sleep(LOOK_AT_S)
        t_before = rig.mock.now()
        position, _ = rig.qtm._bodies[BODY]()  # what the next frame carries
        t_after = rig.mock.now()
    assert t_before > 0.1 and _between(position[2], t_before, t_after)


class _Ticks(MockCrazyflie):
    """The mock with its physics replaced by a record of the steps it is asked to take."""

    def __init__(self) -> None:
        super().__init__(FALLING)
        self.steps: list[float] = []

    def _tick(self, dt: float) -> None:
        self.steps.append(dt)


@pytest.mark.parametrize("below_cap", [-0.5, 0.0, 0.5, 15.0, 121.5])
def test_catch_up_never_steps_backwards(monkeypatch: pytest.MonkeyPatch, below_cap: float) -> None:
    """A starvation of ``cap - below_cap`` ticks (``cap``: the ticks the catch-up takes one by one):
    every step forward, and the drone up to now (within a tick). Half a tick under the cap the last
    tick passed the present, and the remainder used to be a step of -0.5 tick (at the cap, of the
    rounding of the ticks' sum)."""
    mock = _Ticks()
    try:
        dt = 1.0 / mock.rate_hz
        ticks_due = math.ceil(crtp_server.MAX_CATCH_UP_S * mock.rate_hz) - below_cap
        start = mock._next_tick
        monkeypatch.setattr(crtp_server.time, "monotonic", lambda: start + ticks_due * dt)
        mock._running = True  # as started, without the loop's thread
        mock.catch_up()
        mock._running = False
        assert mock.steps and min(mock.steps) > 0.0
        assert ticks_due * dt - 1e-9 <= sum(mock.steps) <= (ticks_due + 1) * dt
    finally:
        mock.close()
