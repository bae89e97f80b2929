"""Closed-loop simulation of Algorithm 1 on the nonlinear plant (eq. 18) and its metrics.

The plant is ``x+ = A_d x + B_d h_psi(u) + w`` (eq. 18; optionally with a first-order inner loop),
``w`` drawn from the box ``S W`` (eq. 29, ``S`` the disturbance scale): "none", "uniform", or
"vertex" (a random vertex each step, the worst case for the tube).

Metrics follow the paper: the RMS of footnote 1 and the input set ``U`` (eq. 3). The tube is
checked honestly, one step ahead (:mod:`flatmpc.tube`: ``x~_{k+1} in x~*_{1|k} (+) Z``, which holds
whenever the realized ``w_k`` lies in ``W``); a step without a plan (fallback or recovery law)
counts as a tube violation.
"""

from __future__ import annotations

import math
import multiprocessing as mp
import signal
import sys
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

import numpy as np
from numpy.typing import ArrayLike
from rich.console import Console
from rich.progress import track

from flatmpc.baselines import make_controller, nominal_design
from flatmpc.command import Command
from flatmpc.flatness import Array, in_input_set
from flatmpc.mpc import build_condensed
from flatmpc.plant import Plant
from flatmpc.reference import Reference
from flatmpc.solvers.library import resolve_library
from flatmpc.status import SolveStatus
from flatmpc.synthesis import TubeDesign
from flatmpc.tube import applied_tilde, in_tube, outside_w, realized_w, w_ratio

DISTURBANCES = ("none", "uniform", "vertex")
YawProfile = Callable[[float], float]


@dataclass(frozen=True)
class ConstantYaw:
    """``psi(t) = psi`` (rad)."""

    psi: float = 0.0

    def __call__(self, t: float) -> float:
        return self.psi


@dataclass(frozen=True)
class SinusoidalYaw:
    """``psi(t) = amplitude sin(2 pi t / period)`` (rad, s)."""

    amplitude: float = 0.5
    period: float = 10.0

    def __call__(self, t: float) -> float:
        return self.amplitude * math.sin(2.0 * math.pi * t / self.period)


def draw_disturbance(kind: str, w_max: Array, rng: np.random.Generator) -> Array:
    """One ``w (6,)`` in the box ``|w_i| <= w_max_i`` (eq. 29): uniform in it, or one of its 64 vertices."""
    if kind == "none":
        return np.zeros(6)
    if kind == "uniform":
        return rng.uniform(-w_max, w_max)
    if kind == "vertex":
        return w_max * rng.choice([-1.0, 1.0], size=6)
    raise ValueError(f"unknown disturbance {kind!r}: expected one of {', '.join(DISTURBANCES)}")


@dataclass(frozen=True, eq=False)
class Episode:
    """One closed-loop run: ``t (K+1,)``, ``x``/``x_ref (K+1, 6)``, ``u (K, 3)`` = [T, phi, theta],
    ``v (K, 3)``, nominal ``x_nom (K, 6)``, ``status (K,)``, ``solve_us (K,)``, ``psi (K,)``;
    ``w (K, 6)`` the realized disturbance ``x~_{k+1} - A_d x~_k - B_d v~_k`` and ``w_max (6,)`` the
    design's ``W``; ``in_tube (K,)`` whether ``x~_{k+1} in x~*_{1|k} (+) Z`` (meaningful only when
    ``has_tube``); ``in_U (K,)`` eq. 3; ``compensation (K, 3)`` the offset-free part of ``v``."""

    reference: str
    t: Array
    x: Array
    x_ref: Array
    u: Array
    v: Array
    x_nom: Array
    status: Array
    solve_us: Array
    psi: Array
    in_tube: Array
    in_U: Array
    w: Array
    w_max: Array
    compensation: Array
    has_tube: bool = True

    def rms_axis_mean_m(self) -> float:
        """Footnote 1: the mean over x, y, z of each position's RMS error, metres."""
        err = self.x[:-1, 0::2] - self.x_ref[:-1, 0::2]
        return float(np.mean(np.sqrt(np.mean(err**2, axis=0))))

    def metrics(self) -> dict[str, Any]:
        """Per-episode metrics; ``solve_us`` keeps every step's time so that runs can be pooled."""
        err = np.linalg.norm(self.x[:, 0::2] - self.x_ref[:, 0::2], axis=1)
        ratio = w_ratio(self.w, self.w_max)
        return {
            "rms_axis_mean_m": self.rms_axis_mean_m(),
            "max_error_m": float(err.max()),
            "tube_violations": int(np.sum(~self.in_tube)) if self.has_tube else None,
            "floor_crash": bool(np.any(self.x[:, 4] < 0.0)),
            "w_max_ratio": float(ratio.max()),
            "w_outside_steps": int(np.sum(outside_w(ratio))),
            "steps": len(self.in_tube),
            "input_violations": int(np.sum(~self.in_U)),
            "solver_failures": int(np.sum(self.status != SolveStatus.OPTIMAL)),
            "solve_us": self.solve_us,
        }


class Controller(Protocol):
    """What :func:`run_episode` drives: :class:`~flatmpc.controller.TubeController` or a baseline."""

    design: TubeDesign
    reference: Reference
    has_tube: bool

    def reset(self) -> None: ...

    def reference_at(self, k: int) -> tuple[Array, Array]: ...

    def step(self, x: ArrayLike, psi: float, k: int) -> Command: ...


def run_episode(
    controller: Controller,
    *,
    disturbance: str = "none",
    seed: int = 0,
    yaw: YawProfile | None = None,
    inner_loop_tau: float | None = None,
    x0_offset: ArrayLike | None = None,
    extra_steps: int = 0,
    disturbance_scale: float = 1.0,
    plant_drag: ArrayLike | None = None,
    push: float = 0.0,
    w_inject: ArrayLike | None = None,
) -> Episode:
    """Fly the controller's reference once; ``extra_steps`` keep hovering at its end.

    The injected ``w`` is drawn in ``disturbance_scale * W``, or in the box of half-widths
    ``disturbance_scale * w_inject (6,)`` when given (independent of the design's ``W``); the
    guarantee covers the realized ``w_k`` (injection plus model mismatch) inside ``W``.
    ``plant_drag (3,)`` (1/s) is the plant's own drag (default: the design's model drag, so
    that model and plant agree); ``inner_loop_tau`` (s) its attitude and thrust lag. ``push``
    (m/s^2): a world-frame acceleration uniform in ``[-push, push]`` per axis, redrawn every
    ``ts`` and integrated by the plant (drawn from its own random stream, so the injected ``w``
    is the same with and without pushes).
    """
    design, ref = controller.design, controller.reference
    controller.reset()  # episodes are independent: Monte Carlo reuses one controller per process
    ts, g = design.ts, design.config.model.g
    w_max = np.asarray(design.config.disturbance.w_max)
    box = w_max if w_inject is None else np.broadcast_to(np.asarray(w_inject, dtype=float), (6,))
    w_draw = disturbance_scale * box
    T_max, eps_max = design.config.model.T_max, design.config.model.eps_max
    rng = np.random.default_rng(seed)
    push_rng = np.random.default_rng([seed, 1])
    yaw = yaw or ConstantYaw()
    offset = np.zeros(6) if x0_offset is None else np.asarray(x0_offset, dtype=float)
    drag = design.config.model.drag if plant_drag is None else plant_drag
    plant = Plant(ref.x_ref[0] + offset, g=g, tau=inner_loop_tau, drag=drag)
    steps = len(ref) + extra_steps
    Z = design.Z
    xs, xr, us, vs, xn, st, times, psis, tube, inU, ws, comps = ([] for _ in range(12))
    for k in range(steps):
        psi = yaw(k * ts)
        x_ref_k, _ = controller.reference_at(k)
        cmd = controller.step(plant.x, psi, k)
        x_tilde = plant.x - x_ref_k
        v_tilde = applied_tilde(cmd, controller.reference_at(k)[1])  # the tube law (eq. 24)
        xs.append(plant.x.copy())
        xr.append(x_ref_k)
        us.append([cmd.T, cmd.phi, cmd.theta])
        vs.append(cmd.v)
        xn.append(cmd.x_nominal)
        st.append(int(cmd.status))
        times.append(cmd.solve_us)
        psis.append(psi)
        inU.append(in_input_set([cmd.T, cmd.phi, cmd.theta], T_max, eps_max, tol=1e-9))
        comps.append(cmd.compensation)
        kick = push_rng.uniform(-push, push, 3) if push > 0 else None
        plant.step([cmd.T, cmd.phi, cmd.theta], psi, ts, draw_disturbance(disturbance, w_draw, rng), kick)
        x_tilde_next = plant.x - controller.reference_at(k + 1)[0]
        ws.append(realized_w(design, x_tilde, v_tilde, x_tilde_next))
        tube.append(in_tube(design, Z, cmd, x_tilde_next))
    xs.append(plant.x.copy())
    xr.append(controller.reference_at(steps)[0])
    return Episode(
        reference=ref.name,
        t=ts * np.arange(steps + 1),
        x=np.array(xs),
        x_ref=np.array(xr),
        u=np.array(us),
        v=np.array(vs),
        x_nom=np.array(xn),
        status=np.array(st),
        solve_us=np.array(times),
        psi=np.array(psis),
        in_tube=np.array(tube),
        in_U=np.array(inU),
        w=np.array(ws),
        w_max=w_max,
        compensation=np.array(comps),
        has_tube=controller.has_tube,
    )


# --- Monte Carlo --------------------------------------------------------------------------------

_worker: dict[str, Any] = {}


def _init_worker(
    kind: str, design: TubeDesign, reference: Reference, backend: str, library: str | None
) -> None:
    _worker["controller"] = make_controller(kind, design, reference, backend=backend, library=library)


def _init_pool_worker(
    kind: str, design: TubeDesign, reference: Reference, backend: str, library: str | None
) -> None:
    """A pool process: Ctrl-C is the parent's to handle (it terminates the pool), not ours."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    _init_worker(kind, design, reference, backend, library)


def _run_seed(args: tuple[int, dict[str, Any]]) -> dict[str, Any]:
    seed, options = args
    return run_episode(_worker["controller"], seed=seed, **options).metrics()


def summarize(metrics: Sequence[dict[str, Any]]) -> dict[str, Any]:
    """Aggregate per-episode metrics into the keys ``flatmpc sim --json`` prints.

    Solve times are pooled over every step of every episode.
    """
    rms = np.array([m["rms_axis_mean_m"] for m in metrics])
    times = np.concatenate([m["solve_us"] for m in metrics])
    steps = sum(m["steps"] for m in metrics)
    tube = [m["tube_violations"] for m in metrics]
    return {
        "episodes": len(metrics),
        "rms_axis_mean_m": float(rms.mean()),
        "rms_axis_mean_m_max": float(rms.max()),
        "max_error_m": float(max(m["max_error_m"] for m in metrics)),
        "tube_violations": None if None in tube else int(sum(tube)),
        "floor_crashes": int(sum(m["floor_crash"] for m in metrics)),
        "w_max_ratio": float(max(m["w_max_ratio"] for m in metrics)),
        "w_outside_fraction": sum(m["w_outside_steps"] for m in metrics) / steps,
        "input_violations": int(sum(m["input_violations"] for m in metrics)),
        "solver_failures": int(sum(m["solver_failures"] for m in metrics)),
        "solve_us_median": float(np.median(times)),
        "solve_us_p99": float(np.percentile(times, 99)),
        "solve_us_max": float(times.max()),
    }


def monte_carlo(
    design: TubeDesign,
    reference: Reference,
    runs: int,
    *,
    seed: int = 0,
    backend: str = "codegen",
    library: str | Path | None = None,
    processes: int | None = None,
    progress: bool | None = None,
    controller: str = "tube",
    **options: Any,
) -> dict[str, Any]:
    """``runs`` seeded episodes (seeds ``seed .. seed + runs - 1``) in parallel processes.

    ``controller``: "tube", "nominal" or "pd" (:mod:`flatmpc.baselines`). The jobs are generated
    as the processes take them (one episode each), so any ``runs`` needs no memory up front.
    Ctrl-C terminates the processes at once and raises :class:`KeyboardInterrupt` whose message
    summarizes the episodes that finished.
    """
    if isinstance(runs, bool) or not isinstance(runs, int) or runs < 1:
        raise ValueError(f"runs = {runs!r}: expected a positive integer")
    processes = processes or min(runs, mp.cpu_count())
    show = sys.stderr.isatty() if progress is None else progress
    lib = None if library is None else str(library)
    jobs = ((seed + i, options) for i in range(runs))
    results: list[dict[str, Any]] = []
    pool = None
    if processes == 1:
        _init_worker(controller, design, reference, backend, lib)
        iterator: Any = map(_run_seed, jobs)
    else:
        if controller != "pd" and backend == "codegen" and lib is None:  # build once, not per process
            solved = nominal_design(design) if controller == "nominal" else design
            lib = str(resolve_library(build_condensed(solved)))
        init = (controller, design, reference, backend, lib)
        pool = mp.get_context("fork").Pool(processes, _init_pool_worker, init)
        iterator = pool.imap(_run_seed, jobs)
    try:
        stderr = Console(stderr=True)
        results.extend(track(iterator, f"{reference.name}: episodes", runs, console=stderr, disable=not show))
    except KeyboardInterrupt:
        if pool is not None:
            pool.terminate()
        raise KeyboardInterrupt(_partial(results, runs)) from None
    finally:
        if pool is not None:
            pool.close()
            pool.join()
    return summarize(results)


def _partial(results: Sequence[dict[str, Any]], runs: int) -> str:
    """One line on the episodes that finished before an interruption."""
    if not results:
        return f"0 of {runs} episodes finished"
    s = summarize(results)
    tube = "n/a" if s["tube_violations"] is None else s["tube_violations"]
    return (
        f"{s['episodes']} of {runs} episodes finished: RMS error {100 * s['rms_axis_mean_m']:.2f} cm "
        f"(worst {100 * s['rms_axis_mean_m_max']:.2f} cm), tube violations {tube}, "
        f"solver failures {s['solver_failures']}, floor crashes {s['floor_crashes']}"
    )
