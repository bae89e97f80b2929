"""The Crazyflie bridge: fly a :class:`flatmpc.TubeController` with Qualisys poses over cflib.

To fly: choose the thrust map (:class:`ThrustMap`, e.g. ``ThrustMap.for_firmware`` of a
:class:`FirmwareThrust` and :class:`Propellers`) in a :class:`RadioConfig`, the flight and safety
thresholds in a :class:`FlightConfig` with its :class:`SafetyConfig`, then
:func:`check_hardware` (the pre-flight :class:`Check` list, no take-off) and
:func:`fly_hardware`, which returns a :class:`FlightResult` and writes a log that
:func:`read_flight_log` reads back as a :class:`FlightLog`. :func:`fly_in_simulation` flies the
same code path against the mock firmware and a fake QTM. Errors are :class:`flatmpc.FlatmpcError`:
:class:`RadioError` (the link), :class:`MocapError` (QTM), :class:`FlightError` (a failed
pre-flight check); bad settings are :class:`flatmpc.ConfigError`.

The names load on first use (PEP 562), so ``import firmware_bridge`` does not load cflib.
"""

from __future__ import annotations

from flatmpc.lazy import lazy_exports

TYPE_CHECKING = False  # typing.TYPE_CHECKING without importing typing (mypy and ruff know the name)

_HOMES = {
    "fly_hardware": "firmware_bridge.flight",
    "check_hardware": "firmware_bridge.flight",
    "FlightConfig": "firmware_bridge.flight",
    "FlightResult": "firmware_bridge.flight",
    "Check": "firmware_bridge.preflight",
    "RadioConfig": "firmware_bridge.radio",
    "SafetyConfig": "firmware_bridge.safety",
    "ThrustMap": "firmware_bridge.wire",
    "FirmwareThrust": "firmware_bridge.wire",
    "Propellers": "firmware_bridge.wire",
    "SignMap": "firmware_bridge.wire",
    "read_flight_log": "firmware_bridge.flightlog",
    "FlightLog": "firmware_bridge.flightlog",
    "fly_in_simulation": "firmware_bridge.sim",
    "RadioError": "firmware_bridge.errors",
    "MocapError": "firmware_bridge.errors",
    "FlightError": "firmware_bridge.errors",
}
"""Where each public name lives."""

__all__ = [
    "Check",
    "FirmwareThrust",
    "FlightConfig",
    "FlightError",
    "FlightLog",
    "FlightResult",
    "MocapError",
    "Propellers",
    "RadioConfig",
    "RadioError",
    "SafetyConfig",
    "SignMap",
    "ThrustMap",
    "check_hardware",
    "fly_hardware",
    "fly_in_simulation",
    "read_flight_log",
]

if TYPE_CHECKING:  # the same names for type checkers and editors
    from firmware_bridge.errors import FlightError, MocapError, RadioError
    from firmware_bridge.flight import FlightConfig, FlightResult, check_hardware, fly_hardware
    from firmware_bridge.flightlog import FlightLog, read_flight_log
    from firmware_bridge.preflight import Check
    from firmware_bridge.radio import RadioConfig
    from firmware_bridge.safety import SafetyConfig
    from firmware_bridge.sim import fly_in_simulation
    from firmware_bridge.wire import FirmwareThrust, Propellers, SignMap, ThrustMap


__getattr__, __dir__ = lazy_exports(__name__, _HOMES, globals())
