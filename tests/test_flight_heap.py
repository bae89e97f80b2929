"""The flight keeps the garbage collector's full passes out of the air (firmware_bridge.flight).

A full pass holds the GIL for every thread while it scans the heap (50-130 ms measured with
CasADi, SciPy and cflib loaded): long enough to starve the 100 Hz setpoint stream and the mocap
timeout. ``frozen_heap`` moves the heap alive at take-off out of the collector's reach.
"""

from __future__ import annotations

import gc
import threading
import time

import pytest

from firmware_bridge.flight import frozen_heap
from flatmpc.command import Command
from flatmpc.config import Config
from flatmpc.synthesis import TubeDesign

from .test_flight_unit import rig


def test_the_heap_alive_at_take_off_is_frozen_then_released() -> None:
    keep = [[i] for i in range(50_000)]  # objects the collector would otherwise scan every pass
    with frozen_heap():
        assert gc.get_freeze_count() >= len(keep)
    assert gc.get_freeze_count() == 0


def test_the_heap_is_released_when_the_flight_raises() -> None:
    with pytest.raises(RuntimeError), frozen_heap():
        raise RuntimeError("in flight")
    assert gc.get_freeze_count() == 0


def _control_threads() -> list[threading.Thread]:
    return [t for t in threading.enumerate() if t.name == "control-step" and t.is_alive()]


def test_a_flight_flies_with_the_heap_frozen_and_leaves_no_control_thread(
    design: TubeDesign, config: Config
) -> None:
    before = len(_control_threads())
    r = rig(design, config, 0.0, ref_z=0.5, steps=5)
    frozen: list[int] = []

    def record(command: Command) -> Command:
        frozen.append(gc.get_freeze_count())
        return command

    r.stepped.fault = record
    assert r.flight.run().outcome == "done"
    assert frozen and min(frozen) > 1000  # every control step ran with the heap frozen
    assert gc.get_freeze_count() == 0
    deadline = time.monotonic() + 2.0
    while len(_control_threads()) > before and time.monotonic() < deadline:
        time.sleep(0.01)
    assert len(_control_threads()) == before  # the step worker of this flight has ended
