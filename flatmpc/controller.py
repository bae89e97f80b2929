"""Algorithm 1: the tube controller that turns a measured state into ``u = (T, phi, theta)``.

Each step: the error ``x~_k = x_k - x_k^ref``; the nominal MPC (eqs. 22-23) gives ``x~*_k`` and
``v~*_k``; the tube law ``v~_k = v~*_k + K (x~_k - x~*_k)`` (eq. 24); and the flat-output map
``u_k = phi_psi(v_k^ref + v~_k)`` (eq. 4). With ``[tuning] offset_free`` the estimate of a slowly
varying disturbance is subtracted, ``u_k = phi_psi(v_k^ref + v~_k - d^_k)`` (:mod:`flatmpc.offset_free`
says when the guarantees hold: for a W that covers the observer error, not the paper's W).

Recovery law (not in the paper), for errors outside the tube: when ``x~_k`` leaves the tube
predicted one step earlier by more than ``rho`` (``x~_k - x~*_{1|k-1}`` outside ``rho Z``,
:func:`flatmpc.tube.in_tube`; ``[tuning] recovery_level = rho >= 1``, default 1; 0 switches it
off) the controller applies ``v = v_ref + K x~`` saturated into the *full* set ``V_c^in``
(:func:`saturate_into`, height first), and returns to eq. 24 once ``x~_k`` is back in ``Z``. When
the solver reports anything but OPTIMAL outside recovery, the fallback is ``v~ = lambda K x~``
with the largest ``lambda in [0, 1]`` keeping it in ``V~`` (eq. 21b), so ``v`` stays in
``V_c^ref (+) V~``, inside ``V_c^in``; the C step (``flatmpc_controller_step``) applies the same
law, and the recovery law too. Each fallback is counted and logged.

Why it leaves the guarantees under ``W`` untouched: it can start only at a step whose
predecessor had a plan whose one-step tube (eq. 26) the error has left, and that tube holds
whenever the realized ``w_{k-1}`` lies in ``W`` (:mod:`flatmpc.tube`). So with ``w in W`` at every
step it never starts, whatever the initial error (the MPC steers an initial error outside ``Z``
back as in the paper), and the commands are those of Algorithm 1 exactly. The trade beyond ``W``:
``u`` stays in ``U`` (eq. 3) throughout, and the full input set gives up to the whole ``K x~`` of
correction where the MPC's plan, tightened by ``V_c^ref`` and ``K Z`` and weighted by ``R``, would
correct a large error much more softly; but while recovering there is no nominal plan, so no
tube and no recursive-feasibility argument. Inside ``Z`` the optimal plan is ``x~*_k = 0``
(feasible at zero cost), so eq. 24 is ``K x~`` there too and the hand-back is seamless.
"""

from __future__ import annotations

import logging
import time
from collections import Counter
from dataclasses import replace
from pathlib import Path

import numpy as np
from numpy.typing import ArrayLike

from flatmpc.command import Command
from flatmpc.errors import ReferenceTrajectoryError
from flatmpc.flatness import Array, phi_psi
from flatmpc.mpc import MpcSolution, build_condensed, terminal_fits_box
from flatmpc.offset_free import DisturbanceObserver
from flatmpc.reference import Reference, check_ts
from flatmpc.sets import Polytope
from flatmpc.solvers import make_backend
from flatmpc.status import SolveStatus
from flatmpc.synthesis import TubeDesign
from flatmpc.tube import has_plan, in_tube

log = logging.getLogger(__name__)


def largest_step(p: Array, d: Array, V: Polytope) -> float:
    """The largest ``lambda in [0, 1]`` with ``p + lambda d`` in ``V`` (``p (3,)`` in ``V``).

    The one such law: the fallback ``lambda K x~`` in ``V~`` (eq. 21b), :func:`saturate_into` and
    the bridge's local law (:mod:`firmware_bridge.flight`) all use it.
    """
    a = V.A @ d
    room = V.b - V.A @ p
    pos = a > 1e-12
    lam = min(1.0, float(np.min(room[pos] / a[pos]))) if np.any(pos) else 1.0
    return max(lam, 0.0)


def saturate_into(base: Array, dv: Array, V: Polytope) -> Array:
    """``base + [lambda_h dv_1, lambda_h dv_2, lambda_z dv_3]`` inside ``V``, height first (m/s^2).

    ``base (3,)`` must lie in ``V``. ``lambda_z`` is the largest value in [0, 1] that keeps
    ``base + lambda_z dv_3 e_3`` in ``V``; then ``lambda_h`` the largest that keeps the horizontal
    part in ``V`` too. With ``V = V_c^in`` the command stays in ``U`` (eq. 3) for any ``dv``.
    """
    vertical = np.array([0.0, 0.0, dv[2]])
    p = base + largest_step(base, vertical, V) * vertical
    horizontal = np.array([dv[0], dv[1], 0.0])
    return p + largest_step(p, horizontal, V) * horizontal


def without_recovery(design: TubeDesign) -> TubeDesign:
    """``design`` with the recovery law off (``recovery_level = 0``): Algorithm 1 and the fallback
    of eq. 21b only (the C step ``flatmpc_controller_step`` follows ``recovery_level`` likewise)."""
    tuning = replace(design.config.tuning, recovery_level=0.0)
    return replace(design, config=replace(design.config, tuning=tuning))


def check_compatible(design: TubeDesign, reference: Reference) -> None:
    """The reference must be sampled at ``ts``, for the design's drag, with ``V_c^ref`` inside the
    design's (eq. 20b)."""
    check_ts(reference, design.ts)
    if not np.allclose(reference.drag, design.config.model.drag, rtol=0, atol=1e-12):
        raise ReferenceTrajectoryError(
            f"reference {reference.name!r} is for drag {list(reference.drag)} 1/s but the design for "
            f"{list(design.config.model.drag)}: build the reference with the design's config"
        )
    box = reference.vref_box()
    if not box.is_subset_of(design.V_ref, tol=1e-9):
        raise ReferenceTrajectoryError(
            f"reference {reference.name!r} needs v_ref in {box.support(np.eye(3))} (upper) / "
            f"{-box.support(-np.eye(3))} (lower) m/s^2, outside the design's V_c^ref: "
            "synthesize the design for this reference"
        )


class TubeController:
    """Algorithm 1 for one design and one reference.

    Args:
        design: the offline :class:`TubeDesign`.
        reference: ``x_ref (K+1, 6)``, ``v_ref (K, 3)`` sampled at ``design.ts``.
        backend: "codegen" (the generated C solver, default), "clarabel" or "casadi".
        library: where the compiled solver lives (default: :func:`~flatmpc.solvers.resolve_library`).

    After the reference's last sample the controller holds its final state with ``v_ref = 0``: a
    hover for a reference that ends at rest, which a flight requires
    (:func:`firmware_bridge.preflight.handover_check`).
    ``has_tube`` says whether the one-step tube check applies (False for the nominal baseline).
    """

    has_tube = True

    def __init__(
        self,
        design: TubeDesign,
        reference: Reference,
        backend: str = "codegen",
        library: str | Path | None = None,
    ) -> None:
        check_compatible(design, reference)
        self.design = design
        self.reference = reference
        self.qp = build_condensed(design)
        if self.qp.m_s and not terminal_fits_box(design, reference.x_ref):
            log.warning(
                "reference %r: x_ref (+) E_f (+) Z leaves the state box, so the box may cost recursive "
                "feasibility (flatmpc.mpc)",
                reference.name,
            )
        self.solver = make_backend(backend, design, self.qp, library)
        self.backend = backend
        self._rhs = design.V_star.b.copy()
        self._tilde = design.V_tilde
        self.observer = DisturbanceObserver(design) if design.config.tuning.offset_free else None
        self._Z = design.Z
        self._recovery_set = self._Z.scale(max(design.config.tuning.recovery_level, 1.0))
        self._previous: tuple[int, Command] | None = None
        self.recovering = False
        self.recoveries = 0
        self.statuses: Counter[SolveStatus] = Counter()
        self.fallbacks = 0
        self.last: MpcSolution | None = None

    def reset(self) -> None:
        """Forget the last run (observer, recovery state, previous plan) before a new one; the
        counters and the solver's warm start stay."""
        if self.observer is not None:
            self.observer.reset()
        self.recovering = False
        self._previous = None

    def reference_at(self, k: int) -> tuple[Array, Array]:
        """``(x_ref_k (6,), v_ref_k (3,))``; past the end, the final state and zero input."""
        ref = self.reference
        if k < len(ref):
            return ref.x_ref[k], ref.v_ref[k]
        return ref.x_ref[-1], np.zeros(3)

    def _parameter(self, k: int) -> Array:
        """The solver's runtime right-hand side at step ``k``: ``V*``'s, and with a state box its
        rows for the reference ``x_ref_{k..k+N}`` (:meth:`flatmpc.mpc.CondensedQCQP.parameter`)."""
        if self.qp.m_s == 0:
            return self._rhs
        window = np.array([self.reference_at(k + i)[0] for i in range(self.qp.N + 1)])
        return self.qp.parameter(self._rhs, window)

    def step(self, x: ArrayLike, psi: float, k: int) -> Command:
        """Algorithm 1, lines 2-5: state ``x (6,)`` (m, m/s), yaw ``psi`` (rad), step index ``k``."""
        x = np.asarray(x, dtype=float)
        x_ref, v_ref = self.reference_at(k)
        x_tilde = x - x_ref
        compensation = np.zeros(3) if self.observer is None else self.observer.update(x_tilde)
        start = time.perf_counter()
        sol = self.solver.solve(x_tilde, self._parameter(k), self.design.eps_f)
        solve_us = 1e6 * (time.perf_counter() - start)
        self.statuses[sol.status] += 1
        self.last = sol
        recovering = self._recovery_mode(x_tilde, k)
        if sol.status.ok and not recovering:
            v = v_ref + sol.v0 + self.design.K @ (x_tilde - sol.x0) + compensation  # eq. 24
            x_nom, v_nom = sol.x0, sol.v0  # v in V_c^ref (+) V* (+) K Z (+) D, inside V_c^in
        else:
            if recovering:
                v = saturate_into(v_ref + compensation, self.design.K @ x_tilde, self.design.V_in)
            else:  # the documented fallback: lambda K x~, the largest lambda keeping it in V~ (eq. 21b)
                v_fb = self.design.K @ x_tilde
                v = v_ref + compensation + largest_step(np.zeros(3), v_fb, self._tilde) * v_fb
            if not sol.status.ok:
                self.fallbacks += 1
                law = "recovery law" if recovering else "fallback lambda K x~ in V~"
                log.warning("step %d: solver %s (%s); %s", k, sol.status.name, self.backend, law)
            x_nom, v_nom = np.full(6, np.nan), np.full(3, np.nan)
        if self.observer is not None:
            self.observer.applied(x_tilde, v - v_ref)
        T, phi, theta = phi_psi(v, psi, self.design.config.model.g)  # eq. 4
        command = Command(
            T=float(T),
            phi=float(phi),
            theta=float(theta),
            v=v,
            x_nominal=x_nom,
            v_nominal=v_nom,
            status=sol.status,
            iterations=sol.iterations,
            solve_us=solve_us,
            fallback=not sol.status.ok,
            compensation=compensation,
            recovery=recovering,
        )
        self._previous = (k, command)
        return command

    def _recovery_mode(self, x_tilde: Array, k: int) -> bool:
        """Enter recovery when ``x~_k`` is outside the previous step's tube scaled by ``rho``
        (``tuning.recovery_level``; the previous step must be ``k - 1`` and have a plan), leave it
        inside ``Z``."""
        if self.design.config.tuning.recovery_level <= 0.0:
            return False
        if self.recovering:
            self.recovering = not bool(self._Z.contains(x_tilde, tol=0.0)[0])
        elif self._previous is not None and self._previous[0] == k - 1 and has_plan(self._previous[1]):
            self.recovering = not in_tube(self.design, self._recovery_set, self._previous[1], x_tilde)
            self.recoveries += self.recovering
        return self.recovering
