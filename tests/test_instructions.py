"""codegen/tests/instructions.py: callgrind's instruction counts per solve on the bench's states."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

SCRIPT = Path(__file__).resolve().parents[1] / "codegen" / "tests" / "instructions.py"


def test_counts_one_number_per_solve() -> None:
    """Two trajectories of 5 states and 20 random errors: each row has one count per state (the
    harness's final dump at exit is not one), and a cold start from an error of the bench's size
    (each trajectory's first) is a search of more than 20 k instructions."""
    run = subprocess.run(
        [sys.executable, str(SCRIPT), "--json", "--trajectories", "2", "--steps", "5", "--random", "20"],
        capture_output=True,
        text=True,
        check=False,
    )
    assert run.returncode == 0, run.stderr
    result = json.loads(run.stdout)
    warm, cold = result["codegen_warm"], result["codegen_cold_random"]
    assert (warm["states"], cold["states"]) == (10, 20)
    assert 0 < warm["median"] <= warm["p99"] <= warm["max"]
    assert warm["max"] > 20_000  # a cold start from an error of the bench's size
    assert cold["median"] > 1_000


def test_missing_tools_are_one_line_and_exit_2() -> None:
    run = subprocess.run(
        [sys.executable, str(SCRIPT)], capture_output=True, text=True, env={"PATH": ""}, check=False
    )
    assert run.returncode == 2
    assert run.stdout.strip().splitlines() == [
        "instructions: gcc and valgrind not found; install them (apt-get install gcc valgrind)"
    ]
