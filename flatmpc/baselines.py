"""Baselines beside the tube controller (``flatmpc sim --controller tube|nominal|pd``).

- **nominal**: the same MPC without a tube, ``Z = {0}`` and ``V* = V~`` (eqs. 21b, 23b-c with no
  disturbance margin): ``x~*_k = x~_k`` and ``v~_k = v~*_k``. Its inputs stay in ``U`` while it is
  feasible, but nothing bounds the error under ``w``; it shows what the tightening ``K Z`` costs.
- **pd**: the saturated PD law of the paper's reference [11] on the flat input,
  ``v = sat(v_ref + K x~)`` with ``K`` of eq. 31 (the same poles), saturated into ``V_c^in``
  (eq. 7) height first (:func:`flatmpc.controller.saturate_into`, the tube controller's recovery
  law), so ``u = phi_psi(v)`` is in ``U`` (eq. 3). No plan, no tube.

Both expose the controller interface :func:`flatmpc.simulate.run_episode` drives (``design``,
``reference``, ``reset()``, ``reference_at(k)``, ``step(x, psi, k) -> Command``, ``has_tube``).
"""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
from numpy.typing import ArrayLike

from flatmpc import terminal
from flatmpc.command import Command
from flatmpc.controller import TubeController, check_compatible, saturate_into, without_recovery
from flatmpc.flatness import Array, phi_psi
from flatmpc.reference import Reference
from flatmpc.sets import Polytope
from flatmpc.synthesis import TubeDesign

CONTROLLERS = ("tube", "nominal", "pd")


def nominal_design(design: TubeDesign) -> TubeDesign:
    """``design`` without its tube: ``Z = {0}``, ``V* = V~`` and ``eps_f`` for ``V~`` (Prop. 1).

    Its recovery law is off (it would take over at every step outside ``rho {0}``).
    """
    zero = tuple(Polytope.box(np.zeros(2), np.zeros(2)) for _ in design.Z_axes)
    eps_f = terminal.terminal_level(design.P, design.K, design.V_tilde)
    return replace(without_recovery(design), Z_axes=zero, V_star=design.V_tilde, eps_f=eps_f)


class PDController:
    """The saturated PD of [11] on the flat input (module docstring); gains ``K`` of eq. 31."""

    has_tube = False

    def __init__(self, design: TubeDesign, reference: Reference) -> None:
        check_compatible(design, reference)
        self.design = design
        self.reference = reference

    def reset(self) -> None:
        """As :meth:`flatmpc.controller.TubeController.reset`: the law has no state to forget."""

    def reference_at(self, k: int) -> tuple[Array, Array]:
        """As :meth:`flatmpc.controller.TubeController.reference_at`."""
        ref = self.reference
        if k < len(ref):
            return ref.x_ref[k], ref.v_ref[k]
        return ref.x_ref[-1], np.zeros(3)

    def step(self, x: ArrayLike, psi: float, k: int) -> Command:
        """``v = v_ref + lambda K x~`` saturated into ``V_c^in``; ``u = phi_psi(v)`` (eq. 4)."""
        x_ref, v_ref = self.reference_at(k)
        dv = self.design.K @ (np.asarray(x, dtype=float) - x_ref)
        v = saturate_into(v_ref, dv, self.design.V_in)
        T, phi, theta = phi_psi(v, psi, self.design.config.model.g)
        nan3 = np.full(3, np.nan)
        return Command(
            T=float(T), phi=float(phi), theta=float(theta), v=v, x_nominal=np.full(6, np.nan), v_nominal=nan3
        )


def make_controller(
    kind: str,
    design: TubeDesign,
    reference: Reference,
    backend: str = "codegen",
    library: str | Path | None = None,
) -> TubeController | PDController:
    """The controller called ``kind`` (one of :data:`CONTROLLERS`) for ``design`` and ``reference``."""
    if kind == "tube":
        return TubeController(design, reference, backend=backend, library=library)
    if kind == "nominal":
        ctrl = TubeController(nominal_design(design), reference, backend=backend, library=library)
        ctrl.has_tube = False
        return ctrl
    if kind == "pd":
        return PDController(design, reference)
    raise ValueError(f"unknown controller {kind!r}: expected one of {', '.join(CONTROLLERS)}")
