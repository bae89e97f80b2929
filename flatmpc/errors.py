"""Exceptions for user-facing errors; each names what is wrong and why.

They subclass the built-in exceptions so callers can catch either. The CLI turns every
``FlatmpcError`` into one line on stderr and exit code 2.
"""

from __future__ import annotations


class FlatmpcError(Exception):
    """Base class of every error a user can cause (bad config, infeasible design, ...)."""


class ConfigError(FlatmpcError, ValueError):
    """A configuration key has a wrong value, type or name."""


class DomainError(FlatmpcError, ValueError):
    """A virtual input lies outside the domain of ``phi_psi`` (eq. 4 needs v3 > -g)."""


class InfeasibleDesignError(FlatmpcError, ValueError):
    """The offline synthesis cannot produce a valid tube (e.g. ``V*`` is empty)."""


class ReferenceTrajectoryError(FlatmpcError, ValueError):
    """A reference trajectory is malformed or too aggressive for ``V_c^in`` (eq. 20b)."""


class SolverUnavailableError(FlatmpcError, RuntimeError):
    """The compiled C solver is missing; ``make codegen`` builds it."""


class SolverInputError(FlatmpcError, ValueError):
    """An argument of a solver's ``solve`` has the wrong shape or value."""


class CodegenError(FlatmpcError, RuntimeError):
    """Generation or compilation of the C solver failed (e.g. gcc missing or failing)."""


class EmbeddedToolchainError(FlatmpcError, RuntimeError):
    """The cross compiler or QEMU is missing, or the emulator run failed."""


class CalibrationError(FlatmpcError, ValueError):
    """A file that is neither a flight log nor a sim trace, or has too few consecutive steps."""


class NotebookError(FlatmpcError, RuntimeError):
    """The notebook folder is missing or a notebook cannot be read."""


class SimArgumentError(FlatmpcError, ValueError):
    """A ``flatmpc sim`` option combination that cannot work."""


class FlightArgumentError(FlatmpcError, ValueError):
    """A ``flatmpc fly`` option combination that cannot work."""


class DesignFileError(ConfigError):
    """A design file is unreadable, malformed, edited, or disagrees with its own config."""


class DesignCheckError(FlatmpcError, ValueError):
    """A design's own checks (Propositions 1-2) fail; ``sim`` and ``fly`` refuse it without ``--force``."""


class OutputPathError(FlatmpcError, OSError):
    """An output file or folder cannot be written (missing, not a folder, or read-only)."""
