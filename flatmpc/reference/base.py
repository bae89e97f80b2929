"""The :class:`Reference` ``x_ref, v_ref`` (eq. 20a), its model for drag and the check of eq. 20b.

Every :class:`Reference` is sampled at ``ts`` and satisfies ``x_ref[k+1] = A_d x_ref[k] + B_d v_ref[k]``
(eq. 20a) to round-off. The discrete model of eq. 2 is the exact zero-order-hold discretization of
three double integrators, so the positions it produces between samples are the C^1 piecewise
quadratics with breakpoints at ``k ts``: quadratic B-splines on that knot grid, with ``v_ref[k]`` the
constant acceleration on ``[k ts, (k+1) ts)``. Every constructor (:mod:`~flatmpc.reference.waypoints`,
:mod:`~flatmpc.reference.circle`, :mod:`~flatmpc.reference.csv`) builds such a trajectory and
obtains ``x_ref`` by propagating eq. 20a (:func:`propagate`), so the consistency holds by construction.

- :func:`check_reference`: the bounding box ``V_c^ref`` of ``v_ref`` inside ``V_c^in`` (eqs. 7, 20b).
- :func:`with_drag`: the same flight for a model with drag (``[model] drag``): ``v_ref`` then also
  pays the drag, ``v_ref = a + d p'``. Every constructor returns the reference for its config's model
  (:func:`for_model`).

Units: s, m, m/s, m/s^2; ``v_ref`` is the virtual acceleration of eq. 5 (without gravity).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import ArrayLike

from flatmpc.config import Config
from flatmpc.errors import ReferenceTrajectoryError
from flatmpc.flatness import Array, discrete_model
from flatmpc.sets import Polytope, vc_inner

_CONSISTENCY_TOL = 1e-9

TS_REL_TOL = 1e-9
"""Relative tolerance within which two sampling times are the same ``ts`` (and a grid step is ``ts``)."""


@dataclass(frozen=True, eq=False)
class Reference:
    """A reference sampled at ``ts``: ``t (K+1,)`` s, ``x_ref (K+1, 6)``, ``v_ref (K, 3)`` m/s^2.

    The state order is ``[x, vx, y, vy, z, vz]`` (eq. 2); ``v_ref[k]`` is applied on
    ``[t[k], t[k+1])`` and ``x_ref[k+1] = A_d x_ref[k] + B_d v_ref[k]`` (eq. 20a) is verified at
    construction; the arrays are stored as read-only float copies. ``diagnostics`` holds what the
    constructor measured (e.g. the fine-grid check). ``drag (3,)`` (1/s) names the model of eq. 20a
    (:func:`flatmpc.flatness.discrete_model`); zero is the paper's double integrator.

    Raises:
        ReferenceTrajectoryError: wrong shapes, non-finite values, a time grid not spaced by
            ``ts``, or samples that violate eq. 20a.
    """

    name: str
    ts: float
    t: Array
    x_ref: Array
    v_ref: Array
    diagnostics: Mapping[str, float] = field(default_factory=dict)
    drag: tuple[float, float, float] = (0.0, 0.0, 0.0)

    def __post_init__(self) -> None:
        object.__setattr__(self, "drag", tuple(float(d) for d in np.broadcast_to(self.drag, (3,))))
        for name in ("t", "x_ref", "v_ref"):
            array = np.array(getattr(self, name), dtype=float)
            array.setflags(write=False)
            object.__setattr__(self, name, array)
        K = self.v_ref.shape[0] if self.v_ref.ndim == 2 else -1
        if K < 1 or self.v_ref.shape != (K, 3) or self.x_ref.shape != (K + 1, 6) or self.t.shape != (K + 1,):
            raise ReferenceTrajectoryError(
                f"reference '{self.name}': expected t (K+1,), x_ref (K+1, 6), v_ref (K, 3) with K >= 1, got "
                f"{self.t.shape}, {self.x_ref.shape}, {self.v_ref.shape}"
            )
        if not all(np.all(np.isfinite(a)) for a in (self.t, self.x_ref, self.v_ref)):
            raise ReferenceTrajectoryError(f"reference '{self.name}' contains NaN or infinite values")
        spacing = TS_REL_TOL * max(1.0, self.t[-1])
        if not (self.ts > 0 and np.allclose(np.diff(self.t), self.ts, rtol=0, atol=spacing)):
            raise ReferenceTrajectoryError(f"reference '{self.name}': t must be spaced by ts = {self.ts} s")
        residual = self.model_residual()
        if residual > _CONSISTENCY_TOL * (1.0 + float(np.abs(self.x_ref).max())):
            raise ReferenceTrajectoryError(
                f"reference '{self.name}' violates x_ref[k+1] = A_d x_ref[k] + B_d v_ref[k] (eq. 20a) "
                f"by {residual:.3g}"
            )

    def __len__(self) -> int:
        """Number of control steps ``K``."""
        return int(self.v_ref.shape[0])

    @property
    def positions(self) -> Array:
        """``(K+1, 3)`` positions (m)."""
        return self.x_ref[:, 0::2]

    @property
    def velocities(self) -> Array:
        """``(K+1, 3)`` velocities (m/s)."""
        return self.x_ref[:, 1::2]

    @property
    def duration(self) -> float:
        """``K ts`` (s)."""
        return len(self) * self.ts

    def model_residual(self) -> float:
        """``max |x_ref[k+1] - A_d x_ref[k] - B_d v_ref[k]|`` over all steps (eq. 20a), m or m/s."""
        A, B = discrete_model(self.ts, self.drag)
        return float(np.abs(self.x_ref[1:] - self.x_ref[:-1] @ A.T - self.v_ref @ B.T).max())

    def vref_box(self) -> Polytope:
        """``V_c^ref`` (eq. 20b): the bounding box ``min v_ref <= v <= max v_ref`` per axis (m/s^2)."""
        return Polytope.box(self.v_ref.min(axis=0), self.v_ref.max(axis=0))


def propagate(name: str, ts: float, x0: Array, v_ref: Array, diagnostics: Mapping[str, float]) -> Reference:
    """The :class:`Reference` of eq. 20a from ``x0 (6,)`` and ``v_ref (K, 3)``, starting at t = 0."""
    A, B = discrete_model(ts)
    x_ref = np.empty((v_ref.shape[0] + 1, 6))
    x_ref[0] = x0
    for k, v in enumerate(v_ref):
        x_ref[k + 1] = A @ x_ref[k] + B @ v
    t = ts * np.arange(v_ref.shape[0] + 1)
    return Reference(name, ts, t, x_ref, v_ref, dict(diagnostics))


def from_velocities(name: str, ts: float, p0: Array, vel: Array) -> Reference:
    """Reference through velocities ``vel (K+1, 3)`` at ``k ts`` from position ``p0 (3,)``.

    ``v_ref[k] = (vel[k+1] - vel[k]) / ts``, the mean acceleration over the step, so the velocity
    is exact at every sample and the position is its trapezoidal integral (eq. 20a).
    """
    x0 = np.empty(6)
    x0[0::2], x0[1::2] = p0, vel[0]
    return propagate(name, ts, x0, np.diff(vel, axis=0) / ts, {})


def with_drag(ref: Reference, drag: ArrayLike) -> Reference:
    """The reference for the model ``p'' = v - d p'`` (``drag`` ``d (3,)``, 1/s): same velocities.

    Per axis and step, ``v_ref[k]`` is the constant input of the drag model that carries the
    sampled velocity from ``p'[k]`` to ``p'[k+1]`` exactly (``p'[k+1] = e p'[k] + c v``,
    :func:`flatmpc.flatness.axis_model`), and ``x_ref`` follows from eq. 20a of that model from the
    same start. The positions move by at most ``diagnostics["drag_position_shift_m"]`` (of the
    order ``d ts^2 |delta p'| / 12``, well under a millimetre for the two references).
    """
    d = np.broadcast_to(np.asarray(drag, dtype=float), (3,))
    if np.array_equal(d, ref.drag):
        return ref
    A, B = discrete_model(ref.ts, d)
    vel = ref.velocities
    v_ref = (vel[1:] - vel[:-1] * np.diag(A)[1::2]) / B[1::2].diagonal()
    x_ref = np.empty_like(ref.x_ref)
    x_ref[0] = ref.x_ref[0]
    for k, v in enumerate(v_ref):
        x_ref[k + 1] = A @ x_ref[k] + B @ v
    shift = float(np.abs(x_ref[:, 0::2] - ref.positions).max())
    diagnostics = dict(ref.diagnostics) | {"drag_position_shift_m": shift}
    return Reference(ref.name, ref.ts, ref.t, x_ref, v_ref, diagnostics, drag=tuple(d))


def for_model(ref: Reference, config: Config) -> Reference:
    """``ref`` for the config's model (:func:`with_drag`), checked against ``V_c^in`` (eq. 20b)."""
    ref = with_drag(ref, config.model.drag)
    check_reference(ref, config)
    return ref


# --- eq. 20b ------------------------------------------------------------------------------------


def _limit_name(normal: Array, config: Config) -> str:
    axis = "xyz"[int(np.argmax(np.abs(normal)))]
    if abs(normal[2]) >= np.hypot(normal[0], normal[1]):
        return f"axis {axis}: thrust limit T_max = {config.model.T_max} m/s^2"
    return f"axis {axis}: tilt limit eps_max = {config.model.eps_max} rad"


def check_ts(ref: Reference, ts: float) -> None:
    """Raise :class:`ReferenceTrajectoryError` unless ``ref`` is sampled at the design's ``ts`` (s).

    The same sampling time within :data:`TS_REL_TOL` (relative): eq. 20a holds only for the
    ``A_d, B_d`` of that ``ts``.
    """
    if not math.isclose(ref.ts, ts, rel_tol=TS_REL_TOL):
        raise ReferenceTrajectoryError(
            f"reference {ref.name!r} is sampled at ts = {ref.ts} s but the design at ts = {ts} s"
        )


def check_reference(ref: Reference, config: Config, tol: float = 1e-7) -> float:
    """Check ``V_c^ref`` (the bounding box of ``v_ref``) inside ``V_c^in`` (eqs. 7, 20b).

    Returns:
        The margin ``min_i (b_i - h_{V_c^ref}(a_i))`` over the facets ``a_i v <= b_i`` of
        ``V_c^in`` (m/s^2): the radius of the ball around 0 that ``V~ = V_c^in (-) V_c^ref``
        (eq. 21b) keeps for the tube.

    Raises:
        ReferenceTrajectoryError: ``ref.ts`` differs from the config's, a sample of ``v_ref``
            lies outside ``V_c^in`` (naming the time, the value, the excess and the limit), or
            the samples lie inside but their bounding box does not.
    """
    check_ts(ref, config.model.ts)
    V_in = vc_inner(config.model, config.approximation)
    excess = ref.v_ref @ V_in.A.T - V_in.b
    k, i = np.unravel_index(int(np.argmax(excess)), excess.shape)
    if excess[k, i] > tol:
        raise ReferenceTrajectoryError(
            f"reference '{ref.name}' is too aggressive: v_ref = {np.round(ref.v_ref[k], 3).tolist()} m/s^2 "
            f"at t = {ref.t[k]:.2f} s lies {excess[k, i]:.3g} m/s^2 outside V_c^in "
            f"({_limit_name(V_in.A[i], config)}; eq. 20b); slow the reference down"
        )
    box = ref.vref_box()
    box_excess = box.support(V_in.A) - V_in.b
    j = int(np.argmax(box_excess))
    if box_excess[j] > tol:
        lo, hi = ref.v_ref.min(axis=0), ref.v_ref.max(axis=0)
        raise ReferenceTrajectoryError(
            f"reference '{ref.name}' is too aggressive: every v_ref lies in V_c^in but the box "
            f"V_c^ref = [{np.round(lo, 3).tolist()}, {np.round(hi, 3).tolist()}] m/s^2 sticks out of it "
            f"by {box_excess[j]:.3g} m/s^2 ({_limit_name(V_in.A[j], config)}; eq. 20b needs the whole "
            "box inside)"
        )
    return float(-box_excess.max())
