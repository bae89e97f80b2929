"""Tube MPC via differential flatness for quadcopter trajectory tracking: the public face.

The data flow, one way: a :class:`Config` (:func:`load_config`) -> the offline synthesis
(:func:`synthesize` or :func:`design_for` a :class:`Reference`, e.g. :func:`by_name`) -> a
read-only :class:`TubeDesign` (:func:`save`, :func:`load`) -> Algorithm 1, the
:class:`TubeController`, whose ``step`` returns a :class:`Command` with its :class:`SolveStatus`
-> the simulator (:func:`run_episode`) or the bridge (:mod:`firmware_bridge`). Every error a
user can cause is a :class:`FlatmpcError`; bad settings are a :class:`ConfigError`.

The names load on first use (PEP 562), so ``import flatmpc`` stays cheap: numpy, SciPy, Clarabel
and CasADi come in only with the names that need them.
"""

from __future__ import annotations

from flatmpc.lazy import lazy_exports

TYPE_CHECKING = False  # typing.TYPE_CHECKING without importing typing (mypy and ruff know the name)

__version__ = "0.1.0"
"""The package version; ``pyproject.toml`` reads it from here (one source)."""

_HOMES = {
    "Config": "flatmpc.config",
    "load_config": "flatmpc.config",
    "synthesize": "flatmpc.synthesis",
    "design_for": "flatmpc.synthesis",
    "TubeDesign": "flatmpc.synthesis",
    "load": "flatmpc.synthesis",
    "save": "flatmpc.synthesis",
    "Reference": "flatmpc.reference",
    "by_name": "flatmpc.reference",
    "TubeController": "flatmpc.controller",
    "Command": "flatmpc.command",
    "SolveStatus": "flatmpc.status",
    "run_episode": "flatmpc.simulate",
    "FlatmpcError": "flatmpc.errors",
    "ConfigError": "flatmpc.errors",
}
"""Where each public name lives."""

__all__ = [
    "Command",
    "Config",
    "ConfigError",
    "FlatmpcError",
    "Reference",
    "SolveStatus",
    "TubeController",
    "TubeDesign",
    "by_name",
    "design_for",
    "load",
    "load_config",
    "run_episode",
    "save",
    "synthesize",
]

if TYPE_CHECKING:  # the same names for type checkers and editors
    from flatmpc.command import Command
    from flatmpc.config import Config, load_config
    from flatmpc.controller import TubeController
    from flatmpc.errors import ConfigError, FlatmpcError
    from flatmpc.reference import Reference, by_name
    from flatmpc.simulate import run_episode
    from flatmpc.status import SolveStatus
    from flatmpc.synthesis import TubeDesign, design_for, load, save, synthesize


__getattr__, __dir__ = lazy_exports(__name__, _HOMES, globals())
