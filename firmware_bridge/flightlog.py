"""The flight log: one CSV row per control step (Algorithm 1), flushed as written, plus a JSON sidecar.

A row holds the time, the mocap pose, the state estimate ``x_k (6,)``, the reference
``x_ref_k (6,)``, the head of the nominal plan (``x~*_k (6,)`` and ``v~*_k (3,)``, eqs. 23b-c),
the virtual input ``v (3,)`` (eq. 24 plus ``v_ref``), the command ``u = [T, phi, theta]`` (eq. 4)
and the setpoint sent for it, the solver's status, iterations and time, and the safety state.

The sidecar ``<name>.json`` is written when the log opens (design hash, config, versions, URIs)
and rewritten atomically (a temporary file, fsync, rename) when it closes (rows, end time, final
safety state); a flight that ends abnormally leaves a sidecar without ``"closed"`` and a CSV whose
every flushed row is intact. :func:`read_flight_log` parses such a log, dropping only a partial
last line.

Log I/O never blocks or kills the control loop: :meth:`FlightLogWriter.write` only puts the row
on a bounded queue, and a writer thread writes and flushes it. A write that fails (a full disk)
or a queue that overflows stops the writing, calls ``on_failure`` once (the flight then lands),
and the sidecar's ``cut_short`` says why the CSV ends early. File names are unique: two flights
started in the same second get different stems (microseconds, then a counter; the CSV is created
exclusively).
"""

from __future__ import annotations

import csv
import datetime
import io
import json
import logging
import math
import os
import platform
import queue
import threading
from collections.abc import Callable
from dataclasses import dataclass, field
from importlib import metadata
from pathlib import Path
from types import TracebackType
from typing import Any

import numpy as np

from firmware_bridge.errors import FlightLogError
from firmware_bridge.wire import Setpoint
from flatmpc.command import Command
from flatmpc.fileio import write_atomic

logger = logging.getLogger(__name__)

_STATE = ("x", "vx", "y", "vy", "z", "vz")
_V = ("v1", "v2", "v3")
COLUMNS: tuple[str, ...] = (
    "t",
    "k",
    "phase",
    "pose_x",
    "pose_y",
    "pose_z",
    "pose_yaw",
    *(f"est_{s}" for s in _STATE),
    *(f"ref_{s}" for s in _STATE),
    *(f"plan_{s}" for s in _STATE),
    *(f"plan_{v}" for v in _V),
    *_V,
    "cmd_T",
    "cmd_phi",
    "cmd_theta",
    "sp_roll_deg",
    "sp_pitch_deg",
    "sp_yaw",
    "sp_thrust",
    "vbat",
    "drone_phi",
    "drone_theta",
    "drone_psi",
    "solver_status",
    "solver_iterations",
    "solve_us",
    "fallback",
    "safety_event",
    "safety_action",
)
"""CSV header. Units: s, m, rad, m/s, m/s^2; ``sp_*`` as sent to cflib; ``vbat`` V and
``drone_*`` rad from the drone's own log (paper convention); ``solve_us`` in us."""
TEXT_COLUMNS = frozenset({"phase", "solver_status", "safety_event", "safety_action"})
"""Columns stored as names; every other column is a number (NaN when not available)."""


@dataclass(frozen=True)
class StepRecord:
    """One control step.

    Attributes:
        t: time since the flight started, s.
        k: control step index.
        phase: flight phase (e.g. ``"track"``).
        pose: mocap ``[x, y, z, yaw]`` (m, rad), shape (4,); NaN when the body is lost.
        estimate: state estimate ``[x, vx, y, vy, z, vz]``, shape (6,).
        reference: ``x_ref_k``, shape (6,).
        command: the command of this step (carries the plan head and solver diagnostics).
        setpoint: what was sent to cflib, or None (nothing sent, e.g. during a stop).
        safety_event, safety_action: the safety monitor's latched state (enum values).
        telemetry: the drone's latest ``[vbat V, phi, theta, psi rad]``, shape (4,); NaN if none.
    """

    t: float
    k: int
    phase: str
    pose: np.ndarray
    estimate: np.ndarray
    reference: np.ndarray
    command: Command
    setpoint: Setpoint | None
    safety_event: str
    safety_action: str
    telemetry: np.ndarray = field(default_factory=lambda: np.full(4, np.nan))

    def row(self) -> list[str]:
        """The CSV fields, in ``COLUMNS`` order."""
        c, sp = self.command, self.setpoint
        sp_values = [sp.roll_deg, sp.pitch_deg, sp.yaw, sp.thrust] if sp is not None else [math.nan] * 4
        numbers = [
            *_vector(self.pose, 4),
            *_vector(self.estimate, 6),
            *_vector(self.reference, 6),
            *_vector(c.x_nominal, 6),
            *_vector(c.v_nominal, 3),
            *_vector(c.v, 3),
            c.T,
            c.phi,
            c.theta,
            *sp_values,
            *_vector(self.telemetry, 4),
        ]
        fields = [repr(float(v)) for v in numbers]
        return [
            repr(float(self.t)),
            str(self.k),
            self.phase,
            *fields,
            c.status.name,
            str(c.iterations),
            repr(float(c.solve_us)),
            str(int(c.fallback)),
            self.safety_event,
            self.safety_action,
        ]


def _vector(values: Any, n: int) -> list[float]:
    a = np.asarray(values, dtype=float).reshape(-1)
    if a.size != n:
        raise ValueError(f"expected {n} values, got shape {np.shape(values)}")
    return [float(v) for v in a]


def versions() -> dict[str, str]:
    """Versions of Python, the platform and the packages a flight depends on."""
    out = {"python": platform.python_version(), "platform": platform.platform()}
    for package in ("flatmpc", "numpy", "scipy", "casadi", "clarabel", "cflib", "qtm-rt"):
        try:
            out[package] = metadata.version(package)
        except metadata.PackageNotFoundError:
            out[package] = "not installed"
    return out


def _write_json_atomic(path: Path, data: dict[str, Any]) -> None:
    """Write ``data`` to a temporary file beside ``path``, fsync it, rename it over ``path``."""
    write_atomic(path, json.dumps(data, indent=2, sort_keys=True, default=str) + "\n")


def _create_exclusive(directory: Path, stem: str) -> tuple[Path, io.TextIOWrapper]:
    """Create ``<stem>.csv`` (or ``<stem>-2.csv``, ...) that did not exist; open for writing."""
    for n in range(1, 1000):
        path = directory / (f"{stem}.csv" if n == 1 else f"{stem}-{n}.csv")
        try:
            return path, open(path, "x", newline="", encoding="utf-8")
        except FileExistsError:
            continue
    raise FlightLogError(f"cannot find a free log name for {stem} in {directory}")


class FlightLogWriter:
    """Writes ``<directory>/<name>.csv`` and ``<name>.json``; a context manager.

    Args:
        directory: where the log goes (created if missing).
        meta: sidecar content, e.g. ``{"design_hash": ..., "config": ..., "uris": ...}``;
            ``versions`` and ``started`` are added.
        name: file stem; default ``flight-YYYYmmdd-HHMMSS-ffffff`` (UTC).
        fsync: also ``os.fsync`` each row (survives power loss, not only a crash).
        queue_rows: rows the queue holds before the log is cut short (a disk too slow).
        on_failure: called once, from the writer thread, with the reason the log was cut short.
    """

    def __init__(
        self,
        directory: str | os.PathLike[str],
        meta: dict[str, Any],
        name: str | None = None,
        fsync: bool = False,
        queue_rows: int = 10_000,
        on_failure: Callable[[str], None] | None = None,
    ) -> None:
        directory = Path(directory)
        directory.mkdir(parents=True, exist_ok=True)
        now = datetime.datetime.now(datetime.UTC)
        self.csv_path, file = _create_exclusive(directory, name or now.strftime("flight-%Y%m%d-%H%M%S-%f"))
        self.json_path = self.csv_path.with_suffix(".json")
        self._fsync = fsync
        self._meta = {**meta, "versions": versions(), "started": now.isoformat(), "csv": self.csv_path.name}
        self.rows = 0
        self.on_failure = on_failure
        self.failure: str | None = None
        """Why the CSV was cut short, or None."""
        self._file: io.TextIOWrapper | None = file
        self._csv = csv.writer(file)
        try:
            _write_json_atomic(self.json_path, self._meta)
            self._csv.writerow(COLUMNS)
            self._flush()
        except OSError as exc:
            file.close()
            raise FlightLogError(f"cannot write the flight log in {directory}: {exc}") from None
        self._queue: queue.Queue[list[str] | None] = queue.Queue(maxsize=queue_rows)
        self._thread = threading.Thread(target=self._drain, name="flight-log", daemon=True)
        self._thread.start()

    def _flush(self) -> None:
        assert self._file is not None
        self._file.flush()
        if self._fsync:
            os.fsync(self._file.fileno())

    def _fail(self, reason: str) -> None:
        if self.failure is not None:
            return
        self.failure = reason
        logger.error("flight log %s cut short: %s", self.csv_path, reason)
        if self.on_failure is not None:
            self.on_failure(reason)

    def _drain(self) -> None:
        while True:
            row = self._queue.get()
            try:
                if row is None:
                    return
                if self.failure is None and self._file is not None:
                    self._csv.writerow(row)
                    self._flush()
                    self.rows += 1
            except (OSError, ValueError) as exc:
                self._fail(f"write failed after {self.rows} rows: {exc}")
            finally:
                self._queue.task_done()

    def wait_written(self, timeout_s: float = 1.0) -> bool:
        """Wait until every queued row is written (or dropped after a failure); True if so."""
        done = threading.Event()

        def wait() -> None:
            self._queue.join()
            done.set()

        threading.Thread(target=wait, daemon=True).start()
        return done.wait(timeout_s)

    def write(self, record: StepRecord) -> None:
        """Queue one row (never blocks); the writer thread writes and flushes it."""
        if self._file is None:
            raise FlightLogError(f"{self.csv_path} is closed")
        if self.failure is not None:
            return
        try:
            self._queue.put_nowait(record.row())
        except queue.Full:
            self._fail(f"the writer fell {self._queue.maxsize} rows behind")

    def close(self, summary: dict[str, Any] | None = None, timeout_s: float = 5.0) -> None:
        """Write the queued rows, close the CSV and complete the sidecar with ``rows``, ``closed``,
        ``summary`` and, if the CSV ends early, ``cut_short``. Never raises for a failing disk."""
        if self._file is None:
            return
        self._queue.put(None)
        self._thread.join(timeout_s)
        if self._thread.is_alive():
            self._fail(f"the writer did not finish within {timeout_s:g} s")
        try:
            self._file.close()
        except OSError as exc:
            self._fail(f"closing the CSV failed: {exc}")
        self._file = None
        self._meta.update(
            rows=self.rows, closed=datetime.datetime.now(datetime.UTC).isoformat(), summary=summary or {}
        )
        if self.failure is not None:
            self._meta["cut_short"] = self.failure
        try:
            _write_json_atomic(self.json_path, self._meta)
        except OSError as exc:
            logger.error("sidecar %s not written: %s", self.json_path, exc)

    def __enter__(self) -> FlightLogWriter:
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.close({"aborted": repr(exc)} if exc is not None else None)


@dataclass(frozen=True)
class FlightLog:
    """A parsed log.

    Attributes:
        columns: one array per column of ``COLUMNS`` (float, or str for ``TEXT_COLUMNS``),
            each of shape (rows,).
        meta: the sidecar, or ``{}`` if it is missing.
        truncated: a partial last line was dropped.
        complete: the sidecar records a normal close.
    """

    columns: dict[str, np.ndarray]
    meta: dict[str, Any]
    truncated: bool

    @property
    def rows(self) -> int:
        """Number of parsed rows."""
        return int(self.columns["t"].size)

    @property
    def complete(self) -> bool:
        """True if the writer closed the log normally."""
        return "closed" in self.meta

    def __getitem__(self, column: str) -> np.ndarray:
        return self.columns[column]


def _is_number(text: str) -> bool:
    try:
        float(text)
    except ValueError:
        return False
    return True


def read_flight_log(path: str | os.PathLike[str]) -> FlightLog:
    """Parse a flight log CSV (and its sidecar), tolerating a partial last line.

    Raises:
        FlightLogError: the file cannot be read, does not start with the flight-log header or holds
            a non-number, or its sidecar is not readable JSON.
    """
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise FlightLogError(f"cannot read flight log {path}: {exc}") from None
    lines = text.split("\n")
    truncated = lines[-1] != ""  # a complete file ends with a newline
    lines = lines[:-1]
    if not lines or next(csv.reader([lines[0]])) != list(COLUMNS):
        raise FlightLogError(f"{path} is not a flatmpc flight log (header mismatch)")
    parsed: list[list[str]] = []
    for line in lines[1:]:
        fields = next(csv.reader([line.rstrip("\r")]), [])
        if len(fields) != len(COLUMNS):
            truncated = True
            break
        parsed.append(fields)
    columns: dict[str, np.ndarray] = {}
    for i, name in enumerate(COLUMNS):
        values = [row[i] for row in parsed]
        try:
            columns[name] = np.array(values, dtype=str if name in TEXT_COLUMNS else float)
        except ValueError:
            row = next(r for r, v in enumerate(values) if not _is_number(v))
            raise FlightLogError(
                f"{path}:{row + 2}: column {name} holds {values[row]!r}, not a number"
            ) from None
    sidecar = path.with_suffix(".json")
    try:
        meta = json.loads(sidecar.read_text(encoding="utf-8")) if sidecar.exists() else {}
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise FlightLogError(f"cannot read the log's sidecar {sidecar}: {exc}") from None
    if not isinstance(meta, dict):
        raise FlightLogError(f"{sidecar} is not a flight-log sidecar (a JSON object)")
    return FlightLog(columns=columns, meta=meta, truncated=truncated)
