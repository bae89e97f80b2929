"""Instructions per solve of our generated C solver, counted by callgrind on the bench's states.

    python codegen/tests/instructions.py [--config FILE] [--trajectories N] [--random N] [--json]
    (make instructions)

`flatmpc bench` times the solver, and on a machine whose speed changes between runs (a virtual
one: up to 2x here) its microseconds move with it; instruction counts do not. This counts them per
solve on the states of the bench's rows ``codegen_warm`` (each trajectory started cold, then
warm-shifted, as the bench's ``reset`` before each run) and ``codegen_cold_random`` (the same seeds,
:func:`flatmpc.bench.bench_states`), with the library built as the bench builds it
(:func:`flatmpc.bench.build_ours`, ``-march=native``), by the C harness ``test_solver.c`` beside
this file under ``valgrind --tool=callgrind`` (one dump per ``flatmpc_solve``). Needs gcc and valgrind.
"""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path
from typing import Any

import numpy as np

from flatmpc.bench import bench_states, build_ours
from flatmpc.codegen import STATIC_LIB
from flatmpc.config import load_config
from flatmpc.flatness import Array
from flatmpc.mpc import build_condensed
from flatmpc.solvers.clarabel import ClarabelSolver
from flatmpc.status import WarmStart
from flatmpc.synthesis import TubeDesign, synthesize

HARNESS = Path(__file__).resolve().parent / "test_solver.c"


def harness_lines(design: TubeDesign, runs: list[Array], warm: bool) -> list[str]:
    """The harness's input: one solve a line; a run starts cold, then (``warm``) shifts its start."""
    rhs = [repr(float(v)) for v in design.V_star.b]
    lines = []
    for run in runs:
        for k, x in enumerate(run):
            mode = WarmStart.WARM_SHIFTED if warm and k > 0 else WarmStart.COLD
            lines.append(
                " ".join([str(int(mode)), repr(float(design.eps_f)), *map(repr, map(float, x)), *rhs])
            )
    return lines


def count(library: Path, lines: list[str], work: Path) -> Array:
    """Instructions of each solve in ``lines`` (callgrind, inside ``flatmpc_solve`` only)."""
    exe, data, cg = work / "test_solver", work / "in.txt", work / "callgrind.out"
    flags = ["-std=c99", "-O2", "-Wall", "-Werror", "-I", str(library)]
    subprocess.run(
        ["gcc", *flags, str(HARNESS), str(library / STATIC_LIB), "-lm", "-o", str(exe)], check=True
    )
    data.write_text("\n".join(lines) + "\n")
    subprocess.run(
        [
            "valgrind",
            "--tool=callgrind",
            "--collect-atstart=no",
            "--toggle-collect=flatmpc_solve",
            "--dump-after=flatmpc_solve",
            "--combine-dumps=yes",
            f"--callgrind-out-file={cg}",
            str(exe),
            str(data),
            str(work / "out.txt"),
        ],
        check=True,
        capture_output=True,
    )
    totals = [int(line.split()[1]) for line in cg.read_text().splitlines() if line.startswith("totals:")]
    return np.array(totals[: len(lines)], dtype=float)  # the last part is the program's end


def summary(counts: Array) -> dict[str, float]:
    """Median, p99 (as the bench's: numpy's linear interpolation) and maximum, instructions."""
    return {
        "median": float(np.median(counts)),
        "p99": float(np.percentile(counts, 99)),
        "max": float(counts.max()),
        "states": len(counts),
    }


def run(
    design: TubeDesign, trajectories: int, steps: int, random_states: int, seed: int = 0
) -> dict[str, Any]:
    """``{"codegen_warm": summary, "codegen_cold_random": summary}`` on the bench's states."""
    qp = build_condensed(design)
    runs, hard = bench_states(design, ClarabelSolver(qp), trajectories, steps, seed, random_states)
    with tempfile.TemporaryDirectory() as tmp:
        library = Path(tmp) / "flatmpc"
        build_ours(design, qp, library)
        return {
            "codegen_warm": summary(count(library, harness_lines(design, runs, warm=True), Path(tmp))),
            "codegen_cold_random": summary(
                count(library, harness_lines(design, [hard], warm=False), Path(tmp))
            ),
        }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--config", default=None, help="TOML config (default: the package's)")
    parser.add_argument("--trajectories", type=int, default=20, help="closed-loop runs (the bench's 20)")
    parser.add_argument("--steps", type=int, default=30, help="states per run (the bench's 30)")
    parser.add_argument("--random", type=int, default=1000, help="random errors (the bench's 1000)")
    parser.add_argument("--json", action="store_true", help="print the result as JSON")
    args = parser.parse_args(argv)
    missing = [tool for tool in ("gcc", "valgrind") if shutil.which(tool) is None]
    if missing:
        print(f"instructions: {' and '.join(missing)} not found; install them (apt-get install gcc valgrind)")
        return 2
    result = run(synthesize(load_config(args.config)), args.trajectories, args.steps, args.random)
    if args.json:
        print(json.dumps(result, indent=2))
        return 0
    for name, row in result.items():
        print(
            f"{name:20s} median {row['median'] / 1e3:7.1f} k  p99 {row['p99'] / 1e3:7.1f} k  "
            f"max {row['max'] / 1e3:7.1f} k instructions ({row['states']} states)"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
