"""A non-editable install finds or builds its generated solver without --library (per-user folders)."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.slow
@pytest.mark.skipif(shutil.which("gcc") is None, reason="needs gcc")
def test_non_editable_install_codegen_then_sim(tmp_path: Path) -> None:
    """`pip install .` into a fresh venv; in an empty folder `flatmpc sim --ref circle` first builds
    the solver once for its design under $XDG_CACHE_HOME/flatmpc/designs/, then `flatmpc codegen`
    fills $XDG_CACHE_HOME/flatmpc/<fingerprint> and `flatmpc sim` finds it there; the working
    folder is never written."""
    venv = tmp_path / "venv"
    subprocess.check_call([sys.executable, "-m", "venv", str(venv)])
    subprocess.check_call([str(venv / "bin" / "pip"), "install", "-q", str(ROOT)])
    work, cache = tmp_path / "work", tmp_path / "cache"
    work.mkdir()
    env = {k: v for k, v in os.environ.items() if k != "FLATMPC_LIBRARY"} | {"XDG_CACHE_HOME": str(cache)}
    flatmpc = str(venv / "bin" / "flatmpc")
    before = subprocess.run(
        [flatmpc, "sim", "--ref", "circle", "--json"], cwd=work, env=env, capture_output=True, text=True
    )
    assert before.returncode == 0, before.stderr
    (built,) = (cache / "flatmpc" / "designs").iterdir()
    assert (built / "libflatmpc_solver.so").is_file()
    subprocess.check_call([flatmpc, "codegen"], cwd=work, env=env)
    (folder,) = (p for p in (cache / "flatmpc").iterdir() if p.name != "designs")
    assert (folder / "libflatmpc_solver.so").is_file() and not (work / "codegen").exists()
    run = subprocess.run(
        [flatmpc, "sim", "--ref", "circle", "--json"], cwd=work, env=env, capture_output=True, text=True
    )
    assert run.returncode == 0, run.stderr
    result = json.loads(run.stdout)
    assert result["backend"] == "codegen" and result["solver_failures"] == 0
    assert result["tube_violations"] == 0
