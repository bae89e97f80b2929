"""The public face: ``flatmpc`` and ``firmware_bridge`` re-export what a user needs, cheaply; one error home.

Also runs the README's Python examples: every import in them comes from the two packages, and the
blocks that need no hardware run as written.
"""

from __future__ import annotations

import ast
import importlib
import importlib.metadata
import inspect
import pkgutil
import re
import subprocess
import sys
import tomllib
from pathlib import Path
from types import ModuleType
from typing import Any

import pytest

import firmware_bridge
import flatmpc
from firmware_bridge.estimator import KalmanSettings, MonitorSettings
from firmware_bridge.flight import FlightConfig
from firmware_bridge.mocap import QualisysSettings
from firmware_bridge.radio import RadioConfig
from firmware_bridge.safety import SafetyConfig
from firmware_bridge.sim.airframe import AirframeSettings
from firmware_bridge.wire import SignMap, ThrustMap
from flatmpc.errors import ConfigError, FlatmpcError

ROOT = Path(__file__).resolve().parent.parent
PACKAGES = (flatmpc, firmware_bridge)
HEAVY = ("numpy", "scipy", "casadi", "clarabel", "cflib", "qtm_rt", "matplotlib")
"""What ``import flatmpc, firmware_bridge`` must not load (each costs from tens of ms to seconds)."""


def test_version_and_controller_from_the_command_line() -> None:
    """The issue's own check: ``import flatmpc; print(flatmpc.__version__, flatmpc.TubeController)``."""
    out = subprocess.run(
        [sys.executable, "-c", "import flatmpc; print(flatmpc.__version__, flatmpc.TubeController)"],
        capture_output=True,
        text=True,
        check=True,
        cwd=ROOT,
    ).stdout.split()
    assert out == [flatmpc.__version__, "<class", "'flatmpc.controller.TubeController'>"]


def test_version_is_the_installed_one() -> None:
    """One source: pyproject reads ``flatmpc.__version__``; the installed metadata agrees."""
    pyproject = tomllib.loads((ROOT / "pyproject.toml").read_text(encoding="utf-8"))
    assert pyproject["tool"]["setuptools"]["dynamic"]["version"] == {"attr": "flatmpc.__version__"}
    assert "version" in pyproject["project"]["dynamic"] and "version" not in pyproject["project"]
    assert re.fullmatch(r"\d+\.\d+\.\d+", flatmpc.__version__)
    assert importlib.metadata.version("flatmpc") == flatmpc.__version__


@pytest.mark.parametrize("package", PACKAGES, ids=lambda p: p.__name__)
def test_every_public_name_is_importable_from_its_home(package: ModuleType) -> None:
    names = package.__all__
    assert len(set(names)) == len(names) and sorted(names) == sorted(package._HOMES)
    for name in names:
        home = importlib.import_module(package._HOMES[name])
        value = getattr(package, name)
        assert value is getattr(home, name), name
        assert name in dir(package)
        namespace: dict[str, Any] = {}
        exec(f"from {package.__name__} import {name}", namespace)
        assert namespace[name] is value


@pytest.mark.parametrize("package", PACKAGES, ids=lambda p: p.__name__)
def test_unknown_names_raise_attribute_error(package: ModuleType) -> None:
    with pytest.raises(AttributeError, match="no attribute 'TubeControler'"):
        _ = package.TubeControler
    assert not hasattr(package, "numpy")


def test_the_issue_names_are_public() -> None:
    issue = {"Config", "load_config", "synthesize", "design_for", "TubeDesign", "load", "save"}
    issue |= {"Reference", "TubeController", "Command", "SolveStatus", "FlatmpcError"}
    assert issue <= set(flatmpc.__all__)
    assert {"fly_hardware", "FlightConfig", "RadioConfig", "SafetyConfig", "ThrustMap"} <= set(
        firmware_bridge.__all__
    )


def test_import_is_cheap() -> None:
    """``import flatmpc, firmware_bridge`` loads none of the heavy dependencies; a name loads its own."""
    code = (
        "import sys, flatmpc, firmware_bridge\n"
        f"print(sorted(m for m in {HEAVY!r} if m in sys.modules))\n"
        "flatmpc.Config\n"
        "print(sorted(m for m in ('casadi', 'cflib') if m in sys.modules))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, cwd=ROOT)
    assert out.stdout.splitlines() == ["[]", "[]"]


# --- one error home -------------------------------------------------------------------------


def _modules() -> list[ModuleType]:
    """Every module of both packages (``__main__`` would run the command line)."""
    found = []
    for package in PACKAGES:
        found.append(package)
        for info in pkgutil.walk_packages(package.__path__, package.__name__ + "."):
            if not info.name.endswith("__main__"):
                found.append(importlib.import_module(info.name))
    return found


@pytest.mark.slow
def test_every_error_class_lives_in_an_errors_module_on_flatmpc_error() -> None:
    homes = {"flatmpc.errors", "firmware_bridge.errors"}
    errors: list[type[BaseException]] = []
    for module in _modules():
        for _, cls in inspect.getmembers(module, inspect.isclass):
            if issubclass(cls, BaseException) and cls.__module__ == module.__name__:
                assert module.__name__ in homes, f"{cls.__qualname__} is defined in {module.__name__}"
                errors.append(cls)
    assert len(errors) >= 20
    for cls in errors:
        assert issubclass(cls, FlatmpcError), cls
    assert cls is FlatmpcError or issubclass(cls, (ValueError, RuntimeError, OSError)), cls


@pytest.mark.parametrize(
    ("settings", "kwargs"),
    [
        (RadioConfig, {"rate_hz": 0.0}),
        (RadioConfig, {"unlock_count": 0}),
        (FlightConfig, {"takeoff_s": 0.0}),
        (FlightConfig, {"settle_s": -1.0}),
        (ThrustMap, {"mass_kg": -0.03, "newton_per_unit": 1e-5, "motor_off_below": 7000}),
        (SignMap, {"roll": 2.0}),
        (SafetyConfig, {"mocap_timeout_s": 0.0}),
        (QualisysSettings, {"host": "localhost", "body": ""}),
        (KalmanSettings, {"position_std_m": 0.0}),
        (MonitorSettings, {"stale_after_s": 0.0}),
        (AirframeSettings, {"drag_xy": -1.0}),
    ],
    ids=lambda v: v.__name__ if isinstance(v, type) else next(reversed(v)),
)
def test_settings_raise_config_error(settings: type, kwargs: dict[str, Any]) -> None:
    """Every settings class refuses a bad value with a :class:`ConfigError` (still a ``ValueError``)."""
    with pytest.raises(ConfigError) as caught:
        settings(**kwargs)
    assert isinstance(caught.value, ValueError) and "\n" not in str(caught.value)


def test_thrust_map_from_a_bad_hover_thrust_is_a_config_error() -> None:
    with pytest.raises(ConfigError, match="hover thrust"):
        ThrustMap.from_hover(0, mass_kg=0.032)


# --- the README's Python -------------------------------------------------------------------


def _readme_blocks() -> list[str]:
    text = (ROOT / "README.md").read_text(encoding="utf-8")
    return re.findall(r"^```python\n(.*?)^```", text, flags=re.S | re.M)


def _hardware(block: str) -> bool:
    """A block that talks to a real drone (a radio URI) cannot run offline."""
    return "radio://" in block


def test_readme_python_imports_only_the_public_face() -> None:
    blocks = _readme_blocks()
    assert len(blocks) >= 2 and any(_hardware(b) for b in blocks) and not all(_hardware(b) for b in blocks)
    public = {p.__name__: set(p.__all__) for p in PACKAGES}
    for block in blocks:
        for node in ast.walk(ast.parse(block)):
            if isinstance(node, ast.ImportFrom):
                assert node.module in public, f"README imports from {node.module}"
                names = {a.name for a in node.names}
                assert names <= public[node.module], names - public[node.module]
            elif isinstance(node, ast.Import):
                assert {a.name for a in node.names} <= set(public), ast.unparse(node)


@pytest.mark.slow
@pytest.mark.parametrize("index", range(len(_readme_blocks())))
def test_readme_python_runs(index: int, capsys: pytest.CaptureFixture[str]) -> None:
    """Each README block without hardware runs as written (from the checkout, like the README's commands)."""
    block = _readme_blocks()[index]
    if _hardware(block):
        compile(block, f"README.md block {index}", "exec")  # at least valid Python
        pytest.skip("flies a real Crazyflie")
    exec(compile(block, f"README.md block {index}", "exec"), {"__name__": "readme"})
    assert capsys.readouterr().out.strip()  # it printed its result
