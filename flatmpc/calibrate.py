"""``W`` from data: the realized disturbance of a flight log or a simulation trace (eqs. 21, 29).

For consecutive control steps ``k, k+1`` the realized disturbance of the error dynamics is
``w_k = x~_{k+1} - A_d x~_k - B_d v~_k``. Because every reference satisfies eq. 20a exactly
(``x_ref_{k+1} = A_d x_ref_k + B_d v_ref_k``), it equals ``x_{k+1} - A_d x_k - B_d v_k`` in
absolute coordinates, so ``v_ref`` need not be logged: only the state ``x`` and the virtual input
``v`` (minus the offset-free compensation where the file has it, :mod:`flatmpc.offset_free`: the
residual the tube must absorb). A flight log of ``flatmpc fly`` has no compensation column; its
``w_k`` is the raw residual.

:func:`calibrate` reduces the ``w_k`` to per-component maxima and quantiles and the box
``w_max`` that covers the chosen quantile; :func:`write_w_max` writes it as ``[disturbance] w_max``
of a config file, atomically.
"""

from __future__ import annotations

import csv
import math
import tomllib
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from flatmpc.config import ModelConfig, merge
from flatmpc.errors import CalibrationError, ConfigError, FlatmpcError
from flatmpc.fileio import atomic_open, write_atomic
from flatmpc.flatness import Array, discrete_model

STATE = ("x", "vx", "y", "vy", "z", "vz")
TRACE_COLUMNS: tuple[str, ...] = (
    "t",
    "k",
    *(f"est_{s}" for s in STATE),
    *(f"ref_{s}" for s in STATE),
    "v1",
    "v2",
    "v3",
    "comp1",
    "comp2",
    "comp3",
)
"""Header of a ``flatmpc sim --trace`` file: time (s), step, state and reference (m, m/s), the applied
virtual input ``v`` (m/s^2) and the offset-free compensation inside it (m/s^2)."""

QUANTILES = (0.5, 0.9, 0.99, 0.999)


def residuals(x: ArrayLike, v: ArrayLike, A: Array, B: Array) -> Array:
    """``w_k = x_{k+1} - A x_k - B v_k`` for ``x (K+1, 6)``, ``v (K, 3)``: shape (K, 6)."""
    x, v = np.asarray(x, dtype=float), np.asarray(v, dtype=float)
    return x[1:] - x[:-1] @ A.T - v @ B.T


def _pairs(k: Array, start: Array, end: Array) -> Array:
    """Row indices ``i`` that may start a pair (``start``) whose next row is step ``k_i + 1`` and
    may end one (``end``)."""
    return np.flatnonzero((np.diff(k) == 1) & start[:-1] & end[1:])


def write_trace(path: str | Path, t: Array, x: Array, x_ref: Array, v: Array, comp: Array) -> Path:
    """Write a sim trace: ``t (K+1,)``, ``x, x_ref (K+1, 6)``, ``v, comp (K, 3)`` (last row: NaN)."""
    out = Path(path)
    pad = np.full((1, 3), math.nan)
    rows = np.column_stack([t, np.arange(len(t)), x, x_ref, np.vstack([v, pad]), np.vstack([comp, pad])])
    with atomic_open(out, "w", newline="") as f:
        writer = csv.writer(f)
        writer.writerow(TRACE_COLUMNS)
        for row in rows:
            writer.writerow([str(int(row[1])) if i == 1 else repr(float(c)) for i, c in enumerate(row)])
    return out


def _read_trace(path: Path) -> dict[str, Array]:
    try:
        with path.open(newline="", encoding="utf-8") as f:
            rows = list(csv.reader(f))
    except (UnicodeDecodeError, csv.Error) as exc:
        raise CalibrationError(f"cannot read {path}: {exc}") from None
    try:
        data = np.array([[float(c) for c in row] for row in rows[1:] if row], dtype=float)
    except ValueError:
        raise CalibrationError(f"{path}: a field of the trace is not a number") from None
    if data.ndim != 2 or data.shape[1] != len(TRACE_COLUMNS):
        raise CalibrationError(f"{path}: expected {len(TRACE_COLUMNS)} columns per row")
    return {name: data[:, i] for i, name in enumerate(TRACE_COLUMNS)}


def load_steps(path: str | Path) -> tuple[dict[str, Array], dict[str, Any]]:
    """The columns of a sim trace or (tracking rows of) a flight log, and the log's metadata.

    Returns columns ``k``, ``est_*``, ``v1..v3``, ``comp1..comp3`` (zero for a flight log),
    ``start`` (bool: the row's input counts, i.e. tracking phase and no fallback) and ``end`` (the
    row's state counts as a successor: tracking phase).
    """
    file = Path(path)
    try:
        with file.open(newline="", encoding="utf-8") as f:
            header = next(csv.reader(f), [])
    except OSError as exc:
        raise CalibrationError(f"cannot read {file}: {exc.strerror}") from None
    except (UnicodeDecodeError, csv.Error) as exc:
        raise CalibrationError(f"cannot read {file}: {exc}") from None
    if header == list(TRACE_COLUMNS):
        cols = _read_trace(file)
        cols["start"] = np.isfinite(cols["v1"])
        cols["end"] = np.ones(len(cols["k"]), dtype=bool)
        return cols, {}
    from firmware_bridge.flightlog import read_flight_log

    try:
        log = read_flight_log(file)
    except FlatmpcError as exc:
        raise CalibrationError(f"{file} is neither a sim trace nor a flight log: {exc}") from None
    cols = {name: np.asarray(log[name], dtype=float) for name in ("k", *(f"est_{s}" for s in STATE))}
    cols |= {f"v{i}": np.asarray(log[f"v{i}"], dtype=float) for i in (1, 2, 3)}
    cols |= {f"comp{i}": np.zeros(log.rows) for i in (1, 2, 3)}
    cols["end"] = log["phase"] == "track"
    cols["start"] = cols["end"] & (np.asarray(log["fallback"], dtype=float) == 0)
    return cols, dict(log.meta)


def realized_w(cols: dict[str, Array], model: ModelConfig) -> Array:
    """``w_k (n, 6)`` over the consecutive kept steps of :func:`load_steps`' columns."""
    A, B = discrete_model(model.ts, model.drag)
    x = np.column_stack([cols[f"est_{s}"] for s in STATE])
    v = np.column_stack([cols[f"v{i}"] - cols[f"comp{i}"] for i in (1, 2, 3)])
    finite = np.all(np.isfinite(x), axis=1)
    i = _pairs(cols["k"], cols["start"] & finite, cols["end"] & finite)
    w = x[i + 1] - x[i] @ A.T - v[i] @ B.T
    if len(w) < 2:
        raise CalibrationError(f"only {len(w)} consecutive tracking steps: too few to calibrate W")
    return w


def calibrate(w: ArrayLike, w_max: ArrayLike, quantile: float = 1.0, margin: float = 1.0) -> dict[str, Any]:
    """Per-component statistics of ``|w_k| (n, 6)`` and the box that covers ``quantile`` of them.

    ``w_max (6,)`` is the design's ``W``: ``covered`` says whether every ``|w_k,i| <= w_max,i``,
    ``covered_fraction`` the share of steps inside ``W``. ``w_max_needed (6,)`` is the
    ``quantile`` of ``|w_k,i|`` per component (1: the maximum) times ``margin``, rounded up to 4
    significant digits.
    """
    if not 0.0 < quantile <= 1.0:
        raise CalibrationError(f"--quantile {quantile}: expected 0 < Q <= 1")
    if not 1.0 <= margin < math.inf:
        raise CalibrationError(f"--margin {margin}: expected a finite M >= 1")
    a = np.abs(np.asarray(w, dtype=float))
    design = np.broadcast_to(np.asarray(w_max, dtype=float), (6,))
    need = margin * np.quantile(a, quantile, axis=0)
    scale = 10.0 ** (np.floor(np.log10(np.maximum(need, 1e-300))) - 3)
    need = np.array([float(f"{v:.4g}") for v in np.ceil(need / scale) * scale])
    inside = np.all(a <= design, axis=1)
    return {
        "steps": int(a.shape[0]),
        "components": list(STATE),
        "max": a.max(axis=0).tolist(),
        "quantiles": {str(q): np.quantile(a, q, axis=0).tolist() for q in QUANTILES},
        "design_w_max": design.tolist(),
        "ratio_to_design": (a.max(axis=0) / design).tolist(),
        "covered": bool(np.all(inside)),
        "covered_fraction": float(np.mean(inside)),
        "quantile": quantile,
        "margin": margin,
        "w_max_needed": need.tolist(),
    }


def _toml_value(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int | float):
        return repr(float(value)) if isinstance(value, float) else str(value)
    if isinstance(value, list | tuple):
        return "[" + ", ".join(_toml_value(v) for v in value) + "]"
    raise ConfigError(f"cannot write {value!r} to TOML")


def write_w_max(path: str | Path, w_max: ArrayLike) -> Path:
    """Set ``[disturbance] w_max`` (one or six values) in the config file ``path``, atomically.

    The file is created if missing.

    The file's other keys are kept (comments are not); the result is validated as a config first.
    """
    out = Path(path)
    data: dict[str, Any] = {}
    if out.exists():
        try:
            data = tomllib.loads(out.read_text(encoding="utf-8"))
        except (OSError, tomllib.TOMLDecodeError) as exc:
            raise ConfigError(f"cannot update {out}: {exc}") from None
    values = [float(v) for v in np.asarray(w_max, dtype=float).ravel()]
    data.setdefault("disturbance", {})["w_max"] = values[0] if len(values) == 1 else values
    merge(data)  # validate before writing
    text = "# flatmpc config; [disturbance] w_max written by flatmpc calibrate\n"
    for section, values in data.items():
        text += f"\n[{section}]\n" + "".join(f"{k} = {_toml_value(v)}\n" for k, v in values.items())
    return write_atomic(out, text)
