"""Figures of a flight log (``flatmpc log plot``): position, commands against ``U``, error and timing.

Each function takes a parsed :class:`~firmware_bridge.flightlog.FlightLog` and returns a
:class:`matplotlib.figure.Figure`; the phases of the flight are shaded and each safety event
(its first row in the log) is a vertical line.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from matplotlib.axes import Axes
from matplotlib.figure import Figure

from firmware_bridge.flightlog import FlightLog
from flatmpc.config import ModelConfig
from flatmpc.fileio import atomic_open

PHASE_COLORS = {"takeoff": "tab:orange", "track": "tab:green", "land": "tab:red", "blind_land": "tab:purple"}
AXES = "xyz"


def _shade_phases(ax: Axes, log: FlightLog) -> None:
    t = log["t"]
    for phase, color in PHASE_COLORS.items():
        on = log["phase"] == phase
        if on.any():
            ax.axvspan(t[on].min(), t[on].max(), color=color, alpha=0.12, lw=0, label=phase)


def safety_events(log: FlightLog) -> list[tuple[float, str, str]]:
    """``(t s, event, action)`` of each event's first row in the log, in time order."""
    seen: dict[str, tuple[float, str, str]] = {}
    for t, event, action in zip(log["t"], log["safety_event"], log["safety_action"], strict=True):
        if event != "none" and event not in seen:
            seen[event] = (float(t), str(event), str(action))
    return sorted(seen.values())


def _mark_events(ax: Axes, log: FlightLog) -> None:
    for t, event, action in safety_events(log):
        ax.axvline(t, color="k", lw=1, ls=":", label=f"{event} -> {action}")


def fig_position(log: FlightLog) -> Figure:
    """Mocap pose, estimate and reference per axis (cf. Fig. 5)."""
    fig = Figure(figsize=(8, 6.5))
    axes = fig.subplots(3, 1, sharex=True)
    t = log["t"]
    for ax, axis in zip(axes, AXES, strict=True):
        _shade_phases(ax, log)
        _mark_events(ax, log)
        ax.plot(t, log[f"ref_{axis}"], "k--", lw=1, label="reference")
        ax.plot(t, log[f"pose_{axis}"], ".", ms=2, label="mocap pose")
        ax.plot(t, log[f"est_{axis}"], lw=1, label="estimate")
        ax.set_ylabel(f"{axis} (m)")
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=7, ncol=4, loc="upper right")
    axes[0].set_title("Flight log: position")
    axes[-1].set_xlabel("t (s)")
    return fig


def fig_commands(log: FlightLog, model: ModelConfig) -> Figure:
    """``T, phi, theta`` against the bounds of ``U`` (eq. 3, cf. Fig. 8) and the thrust field sent."""
    fig = Figure(figsize=(8, 8))
    axes = fig.subplots(4, 1, sharex=True)
    t = log["t"]
    labels = ("T (m/s$^2$)", "$\\phi$ (rad)", "$\\theta$ (rad)")
    bounds = ((0.0, model.T_max), (-model.eps_max, model.eps_max), (-model.eps_max, model.eps_max))
    for ax, col, label, lim in zip(axes[:3], ("cmd_T", "cmd_phi", "cmd_theta"), labels, bounds, strict=True):
        _shade_phases(ax, log)
        ax.step(t, log[col], where="post", lw=1)
        for b in lim:
            ax.axhline(b, color="r", ls="--", lw=1)
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
    _shade_phases(axes[3], log)
    axes[3].step(t, log["sp_thrust"], where="post", lw=1, color="tab:gray")
    axes[3].set_ylabel("thrust field (u16)")
    axes[3].grid(alpha=0.3)
    axes[0].set_title("Flight log: commands (red: bounds of U) and the setpoint's thrust field")
    axes[-1].set_xlabel("t (s)")
    return fig


def tracking_error(log: FlightLog) -> np.ndarray:
    """Position error ``estimate - reference`` of the tracking steps, shape (steps, 3), m."""
    track = log["phase"] == "track"
    return np.column_stack([log[f"est_{a}"] - log[f"ref_{a}"] for a in AXES])[track]


def fig_tracking(log: FlightLog) -> Figure:
    """Tracking error and MPC solve time of the tracking steps (cf. Figs. 6-7)."""
    track = log["phase"] == "track"
    t = log["t"][track]
    err = tracking_error(log)
    fig = Figure(figsize=(8, 5))
    ax1, ax2 = fig.subplots(2, 1, sharex=True)
    for i, a in enumerate(AXES):
        ax1.plot(t, 100 * err[:, i], label=f"$\\tilde{{{a}}}$")
    ax1.set(ylabel="error (cm)", title="Tracking error (estimate - reference)")
    ax1.grid(alpha=0.3)
    ax1.legend(fontsize=8)
    solve_us = log["solve_us"][track]
    ax2.plot(t, solve_us, ".")
    ax2.set(xlabel="t (s)", ylabel="solve time (us)", title="MPC solve time")
    if np.any(solve_us > 0):
        ax2.set_yscale("log")
    ax2.grid(alpha=0.3)
    return fig


def write_log_figures(log: FlightLog, model: ModelConfig, out: str | Path) -> list[Path]:
    """Save the three figures of ``log`` as PNG files in ``out``; returns their paths."""
    folder = Path(out)
    folder.mkdir(parents=True, exist_ok=True)
    figures = {
        "log_position.png": fig_position(log),
        "log_commands.png": fig_commands(log, model),
        "log_tracking.png": fig_tracking(log),
    }
    paths = []
    for name, fig in figures.items():
        fig.tight_layout()
        with atomic_open(folder / name, "wb") as f:
            fig.savefig(f, format="png", dpi=110)
        paths.append(folder / name)
    return paths
