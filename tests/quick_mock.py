"""The mock drone of the real-time tests that do not look past the landing."""

from __future__ import annotations

from firmware_bridge.sim.mock_crazyflie import MockSettings

QUICK_MOCK = MockSettings(is_flying_hysteresis_s=0.2)
"""The default mock, but its supervisor stops counting the drone as flying 0.2 s after the motors
went idle (the firmware: 2 s), so the bridge's close (which waits for that) takes ~0.3 s, not ~2.5 s.
For tests whose assertions are all about the flight up to its stop; the 2 s itself is kept where
it is examined (``test_mock_crazyflie.py``, ``test_sim_firmware.py``, two flights in one power cycle
in ``test_flight.py``, the locked second flight in ``test_sim_flight.py``)."""
