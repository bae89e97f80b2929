"""The bridge's exceptions, on :class:`flatmpc.errors.FlatmpcError`; each names what is wrong and why.

They subclass the built-in exceptions too (``ValueError`` for bad settings and input,
``RuntimeError`` for hardware and links), so callers can catch either. Settings errors are
:class:`flatmpc.errors.ConfigError`. The CLI turns every ``FlatmpcError`` into one line on stderr
and exit code 2.
"""

from __future__ import annotations

from flatmpc.errors import ConfigError, FlatmpcError


class RadioError(FlatmpcError, RuntimeError):
    """The Crazyflie did not answer, refused a setting, or the link broke."""


class MocapConfigError(ConfigError):
    """Invalid motion-capture settings."""


class MocapError(FlatmpcError, RuntimeError):
    """A motion-capture source could not do what was asked."""


class MocapConnectError(MocapError):
    """QTM was absent, refused the connection or did not answer in time."""


class UnknownBodyError(MocapError, ValueError):
    """The requested rigid body is not defined in QTM."""


class MalformedFrameError(MocapError, ValueError):
    """A data packet could not be decoded into a pose."""


class EstimatorError(FlatmpcError, ValueError):
    """Bad input to the estimator (e.g. time going backwards, wrong shape)."""


class EstimatorConfigError(EstimatorError, ConfigError):
    """An estimator or mocap-monitor setting is out of range."""


class LatencyError(FlatmpcError, ValueError):
    """Bad arguments, or too few samples to compute a statistic."""


class SafetyConfigError(ConfigError):
    """A safety setting is out of range."""


class FlightLogError(FlatmpcError, ValueError):
    """A file is not a flight log (no or wrong header)."""


class FlightError(FlatmpcError, RuntimeError):
    """A pre-flight check failed; nothing was flown."""


class FaultError(FlatmpcError, ValueError):
    """A fault or disturbance specification (simulated flights) that cannot be parsed."""


class MockQtmError(FlatmpcError, RuntimeError):
    """The fake QTM server could not start or was misused."""
