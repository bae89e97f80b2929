"""Simulated hardware: the mock firmware, the fake QTM server, fault drills and the simulated flight."""

from firmware_bridge.sim.faults import (
    Disturbance,
    Fault,
    FaultError,
    FaultKind,
    parse_disturbance,
    parse_fault,
)
from firmware_bridge.sim.flight import SimulatedRig, fly_in_simulation

__all__ = [
    "Disturbance",
    "Fault",
    "FaultError",
    "FaultKind",
    "SimulatedRig",
    "fly_in_simulation",
    "parse_disturbance",
    "parse_fault",
]
