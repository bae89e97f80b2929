"""A user's reference from a CSV file (time, positions and optional derivatives), resampled at ``ts``."""

from __future__ import annotations

import csv
import itertools
import math
from dataclasses import replace
from pathlib import Path

import numpy as np
from scipy.interpolate import BSpline, make_interp_spline

from flatmpc.config import Config
from flatmpc.errors import ReferenceTrajectoryError
from flatmpc.flatness import Array
from flatmpc.reference.base import Reference, for_model, from_velocities

_CSV_GROUPS = {
    "position": ("x", "y", "z"),
    "velocity": ("vx", "vy", "vz"),
    "acceleration": ("ax", "ay", "az"),
}


def _read_csv(path: Path) -> dict[str, Array]:
    try:
        with path.open(newline="", encoding="utf-8") as f:
            reader = csv.reader(f)  # (file line, fields) of the non-blank lines
            rows = [(reader.line_num, row) for row in reader if any(cell.strip() for cell in row)]
    except OSError as exc:
        raise ReferenceTrajectoryError(f"cannot read reference {path}: {exc.strerror}") from None
    except (UnicodeDecodeError, csv.Error) as exc:
        raise ReferenceTrajectoryError(f"cannot read reference {path}: {exc}") from None
    if len(rows) < 3:
        raise ReferenceTrajectoryError(f"{path}: expected a header row and at least two data rows")
    header = [cell.strip().lower() for cell in rows[0][1]]
    known = {"time", *itertools.chain(*_CSV_GROUPS.values())}
    unknown = [c for c in header if c not in known]
    if unknown or len(set(header)) != len(header):
        raise ReferenceTrajectoryError(
            f"{path}: header {header} has unknown or repeated columns; allowed: {', '.join(sorted(known))}"
        )
    for group, cols in {"time": ("time",), "position": _CSV_GROUPS["position"]}.items():
        if not set(cols) <= set(header):
            raise ReferenceTrajectoryError(
                f"{path}: missing {group} column(s) {[c for c in cols if c not in header]}"
            )
    for group, cols in _CSV_GROUPS.items():
        if 0 < len(set(cols) & set(header)) < 3:
            raise ReferenceTrajectoryError(f"{path}: give all three {group} columns {cols} or none")
    data = np.empty((len(rows) - 1, len(header)))
    for i, (line, row) in enumerate(rows[1:]):
        if len(row) != len(header):
            raise ReferenceTrajectoryError(f"{path}:{line}: {len(row)} fields, the header has {len(header)}")
        try:
            data[i] = [float(cell) for cell in row]
        except ValueError:
            raise ReferenceTrajectoryError(f"{path}:{line}: not a number in {row}") from None
        if not np.all(np.isfinite(data[i])):
            raise ReferenceTrajectoryError(f"{path}:{line}: NaN or infinite value in {row}")
    columns = {name: data[:, i] for i, name in enumerate(header)}
    increasing = np.diff(columns["time"]) > 0
    if not np.all(increasing):
        line = rows[2 + int(np.argmin(increasing))][0]
        raise ReferenceTrajectoryError(f"{path}:{line}: time must increase strictly")
    return columns


def load_csv(path: str | Path, config: Config, position_tol: float = 0.01) -> Reference:
    """A user's reference from a CSV file, resampled at ``ts`` and checked like Refs. 1-2.

    Format: a header row naming the columns (any order, case-insensitive), then one row per time:
    ``time`` (s), ``x, y, z`` (m), optionally ``vx, vy, vz`` (m/s) and ``ax, ay, az`` (m/s^2, the
    virtual acceleration without gravity, eq. 5). Times must increase strictly; they need not be
    spaced by ``ts``. The reference starts at the first time (shifted to t = 0) and ends at the last
    multiple of ``ts`` not after the last time.

    What is missing is derived consistently with the discrete model (eq. 20a): the velocity at the
    sample times ``k ts`` comes from the accelerations when given (each row's acceleration holds
    until the next row, as the model's input does; the start velocity from ``vx, vy, vz`` or else
    the least-squares fit of the positions), else from the velocity columns (linear interpolation),
    else from the derivative of the cubic B-spline interpolating the positions. Then ``v_ref[k]`` is
    the mean acceleration over the step and ``x_ref`` follows from eq. 20a; the result must stay
    within ``position_tol`` (m) of the file's (cubic-interpolated) positions. Blank lines are skipped.

    Raises:
        ReferenceTrajectoryError: unreadable or malformed file (missing, unknown or incomplete
            columns, non-numbers, NaN, non-increasing time, shorter than ``ts``), columns that
            disagree, or ``v_ref`` outside ``V_c^in`` (:func:`check_reference`).
    """
    file = Path(path)
    cols = _read_csv(file)
    t = cols["time"] - cols["time"][0]
    ts = config.model.ts
    K = math.floor(t[-1] / ts + 1e-9)
    if K < 1:
        raise ReferenceTrajectoryError(f"{file}: spans {t[-1]:.3g} s, shorter than one step ts = {ts} s")
    grid = ts * np.arange(K + 1)
    stack = {
        group: np.column_stack([cols[c] for c in names])
        for group, names in _CSV_GROUPS.items()
        if names[0] in cols
    }
    position = make_interp_spline(t, stack["position"], k=min(3, t.size - 1))
    if "acceleration" in stack:
        # degree 0: row i's acceleration on [t_i, t_{i+1}); the last row's on [t_end, t_end + 1)
        held = BSpline(np.concatenate([t, [t[-1] + 1.0]]), stack["acceleration"], 0)
        if "velocity" in stack:
            v0 = stack["velocity"][0]
        else:  # least squares on p(t_i) = p(0) + v0 t_i + (double integral of a)(t_i)
            rest = stack["position"] - stack["position"][0] - held.antiderivative(2)(t)
            v0 = t @ rest / (t @ t)
        vel = v0 + held.antiderivative()(grid)
    elif "velocity" in stack:
        vel = make_interp_spline(t, stack["velocity"], k=1)(grid)
    else:
        vel = position(grid, nu=1)
    ref = from_velocities(file.stem, ts, position(0.0), np.asarray(vel))
    deviation = np.linalg.norm(ref.positions - position(grid), axis=1)
    k = int(np.argmax(deviation))
    if deviation[k] > position_tol:
        given = [group for group in ("velocity", "acceleration") if group in stack]
        why = (
            f"the {' and '.join(given)} columns disagree with the positions: integrated, they put"
            if given
            else f"the positions change too fast for steps of ts = {ts} s: the discrete model (eq. 20a) puts"
        )
        raise ReferenceTrajectoryError(
            f"{file}: {why} the reference {deviation[k]:.3g} m away from (x, y, z) at t = {grid[k]:.2f} s "
            f"(tolerance {position_tol} m)"
        )
    ref = replace(ref, diagnostics={"position_deviation_m": float(deviation[k])})
    return for_model(ref, config)
