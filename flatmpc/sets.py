"""Convex polytopes and the input sets of the flat model (eqs. 6-7).

A :class:`Polytope` is kept in H-representation ``{x : A x <= b}`` with unit-norm rows, and
carries its vertices where they are known (low dimensions, products of low-dimensional sets).
Support functions, Pontryagin differences and inclusion tests work on either form.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike
from scipy.optimize import linprog
from scipy.spatial import ConvexHull, HalfspaceIntersection

from flatmpc.config import ApproximationConfig, ModelConfig
from flatmpc.errors import InfeasibleDesignError
from flatmpc.flatness import Array

_TOL = 1e-9


@dataclass(frozen=True, eq=False)
class Polytope:
    """``{x in R^n : A x <= b}``; ``A (m, n)`` with unit-norm rows, ``b (m,)``, ``vertices (k, n)`` or None.

    A Cartesian product keeps its ``factors``, whose vertices stand for the product's (which
    may be too many to list: three 76-gons have 76^3 vertices).
    """

    A: Array
    b: Array
    vertices: Array | None = None
    factors: tuple[Polytope, ...] = ()

    @property
    def dim(self) -> int:
        return int(self.A.shape[1])

    @staticmethod
    def from_halfspaces(A: ArrayLike, b: ArrayLike, vertices: ArrayLike | None = None) -> Polytope:
        """Normalize the rows of ``A x <= b``; zero rows must have ``b >= 0`` and are dropped."""
        A = np.atleast_2d(np.asarray(A, dtype=float))
        b = np.asarray(b, dtype=float).reshape(-1)
        norms = np.linalg.norm(A, axis=1)
        zero = norms < _TOL
        if np.any(b[zero] < -_TOL):
            raise InfeasibleDesignError("polytope is empty: a constraint 0 <= b has b < 0")
        keep = ~zero
        V = None if vertices is None else np.atleast_2d(np.asarray(vertices, dtype=float))
        return Polytope(A[keep] / norms[keep, None], b[keep] / norms[keep], V)

    @staticmethod
    def box(lower: ArrayLike, upper: ArrayLike) -> Polytope:
        """The box ``lower <= x <= upper`` with its ``2^n`` vertices."""
        lo = np.asarray(lower, dtype=float)
        hi = np.asarray(upper, dtype=float)
        n = lo.size
        eye = np.eye(n)
        corners = np.array(list(itertools.product(*zip(lo, hi, strict=True))))
        return Polytope.from_halfspaces(np.vstack([eye, -eye]), np.concatenate([hi, -lo]), corners)

    @staticmethod
    def from_vertices(points: ArrayLike, decimals: int = 9) -> Polytope:
        """Convex hull of ``points (k, n)``; coplanar facets of the triangulation are merged.

        Qhull returns one equation per simplex of the triangulation; simplices of one facet
        give the same equation up to rounding. Only the key that finds those duplicates is
        rounded (``decimals``); each facet keeps the exact equation of one of its simplices, so
        it passes through the hull's vertices to machine precision.
        """
        P = np.atleast_2d(np.asarray(points, dtype=float))
        if P.shape[1] == 1:
            lo, hi = P.min(axis=0), P.max(axis=0)
            return Polytope.box(lo, hi)
        hull = ConvexHull(P)
        eq = hull.equations  # rows [a, -b] with a unit-norm: a x - b <= 0 inside
        _, first = np.unique(np.round(eq, decimals), axis=0, return_index=True)
        merged = eq[np.sort(first)]
        return Polytope(merged[:, :-1], -merged[:, -1], P[hull.vertices])

    @staticmethod
    def product(*parts: Polytope) -> Polytope:
        """Cartesian product ``parts[0] x parts[1] x ...`` (block-diagonal H-rep, factors kept)."""
        n = sum(p.dim for p in parts)
        rows, rhs, offset = [], [], 0
        for p in parts:
            block = np.zeros((p.A.shape[0], n))
            block[:, offset : offset + p.dim] = p.A
            rows.append(block)
            rhs.append(p.b)
            offset += p.dim
        return Polytope(np.vstack(rows), np.concatenate(rhs), None, tuple(parts))

    def _factor_slices(self) -> list[slice]:
        bounds = np.cumsum([0] + [f.dim for f in self.factors])
        return [slice(int(a), int(b)) for a, b in itertools.pairwise(bounds)]

    def support(self, directions: ArrayLike) -> Array:
        """Support function ``h(d) = max_{x in P} d'x`` for each row of ``directions (k, n)``."""
        D = np.atleast_2d(np.asarray(directions, dtype=float))
        if self.vertices is not None:
            return np.max(D @ self.vertices.T, axis=1)
        if self.factors:
            slices = self._factor_slices()
            return sum(
                (f.support(D[:, sl]) for f, sl in zip(self.factors, slices, strict=True)),
                np.zeros(D.shape[0]),
            )
        out = np.empty(D.shape[0])
        for i, d in enumerate(D):
            res = linprog(-d, A_ub=self.A, b_ub=self.b, bounds=(None, None), method="highs")
            if res.status == 2:
                raise InfeasibleDesignError("support of an empty polytope")
            if res.status != 0:
                raise InfeasibleDesignError(f"support function LP failed: {res.message}")
            out[i] = -res.fun
        return out

    def contains(self, points: ArrayLike, tol: float = 1e-9) -> Array:
        """Boolean mask: which rows of ``points (k, n)`` satisfy ``A x <= b + tol``."""
        X = np.atleast_2d(np.asarray(points, dtype=float))
        return np.all(X @ self.A.T <= self.b + tol, axis=1)

    def is_subset_of(self, other: Polytope, tol: float = 1e-9) -> bool:
        """``self`` inside ``other``: ``h_self(a_i) <= b_i`` for every facet of ``other``."""
        return bool(np.all(self.support(other.A) <= other.b + tol))

    def pontryagin(self, other: Polytope) -> Polytope:
        """Pontryagin difference ``self (-) other = {x : x + y in self for all y in other}``.

        Same facet normals, right-hand side shrunk by the support of ``other``; the result
        carries vertices (enumerated) when it is non-empty and of dimension <= 3.
        """
        diff = Polytope(self.A, self.b - other.support(self.A))
        return diff.with_vertices() if diff.dim <= 3 and not diff.is_empty() else diff

    def scale(self, c: float) -> Polytope:
        """``c P`` for ``c > 0``."""
        V = None if self.vertices is None else c * self.vertices
        return Polytope(self.A, c * self.b, V)

    def linear_map(self, M: ArrayLike) -> Polytope:
        """Image ``M P`` (needs vertices); the hull of the mapped vertices."""
        if self.vertices is None:
            raise ValueError("linear_map needs the vertices of the polytope")
        return Polytope.from_vertices(self.vertices @ np.asarray(M, dtype=float).T)

    def minkowski_sum(self, other: Polytope) -> Polytope:
        """``self (+) other`` from the pairwise sums of the vertices (low dimensions)."""
        if self.vertices is None or other.vertices is None:
            raise ValueError("minkowski_sum needs the vertices of both polytopes")
        sums = (self.vertices[:, None, :] + other.vertices[None, :, :]).reshape(-1, self.dim)
        return Polytope.from_vertices(sums)

    def chebyshev(self) -> tuple[Array, float]:
        """Center and radius of the largest ball inside (radius < 0: empty)."""
        n = self.dim
        c = np.zeros(n + 1)
        c[-1] = -1.0
        A = np.hstack([self.A, np.ones((self.A.shape[0], 1))])
        res = linprog(c, A_ub=A, b_ub=self.b, bounds=[(None, None)] * n + [(None, 1e6)])
        if res.status != 0:
            return np.zeros(n), -math.inf
        return res.x[:n], float(res.x[-1])

    def is_empty(self) -> bool:
        """No interior point (a Chebyshev radius <= 0)."""
        return self.chebyshev()[1] <= _TOL

    def with_vertices(self) -> Polytope:
        """The same set with its vertices enumerated (needs a non-empty interior)."""
        center, radius = self.chebyshev()
        if radius <= _TOL:
            raise InfeasibleDesignError("cannot enumerate the vertices of an empty polytope")
        hs = HalfspaceIntersection(np.hstack([self.A, -self.b[:, None]]), center)
        V = np.unique(np.round(hs.intersections, 12), axis=0)
        return Polytope(self.A, self.b, V)

    def volume(self) -> float:
        """Lebesgue volume (from the vertices)."""
        V = self.vertices if self.vertices is not None else self.with_vertices().vertices
        return float(ConvexHull(V).volume)


def vc_contains(v: ArrayLike, model: ModelConfig, tol: float = 1e-9) -> Array:
    """Membership in ``V_c`` (eq. 6) for each row of ``v (k, 3)``: thrust ball and tilt cone."""
    V = np.atleast_2d(np.asarray(v, dtype=float))
    lift = V[:, 2] + model.g
    ball = V[:, 0] ** 2 + V[:, 1] ** 2 + lift**2 - model.T_max**2 <= tol
    cone = np.hypot(V[:, 0], V[:, 1]) - lift * math.tan(model.eps_max) <= tol
    return ball & cone


def vc_volume(model: ModelConfig) -> float:
    """Volume of ``V_c`` (eq. 6): a spherical sector of radius ``T_max`` and half-angle ``eps_max``."""
    return 2.0 * math.pi / 3.0 * model.T_max**3 * (1.0 - math.cos(model.eps_max))


def vc_inner_points(model: ModelConfig, approx: ApproximationConfig) -> Array:
    """The generating points of ``V_c^in`` (eq. 7), duplicates removed.

    ``alpha_i in N^s1(0, 2 pi)`` and ``r_j in N^s2(0, R*)`` include both ends (Notation), so
    ``alpha = 2 pi`` repeats ``alpha = 0`` and ``s1`` samples give ``s1 - 1`` distinct azimuths.
    """
    g, T = model.g, model.T_max
    R_star = T * math.sin(model.eps_max)
    v3_star = T * math.cos(model.eps_max) - g
    alphas = np.linspace(0.0, 2.0 * math.pi, approx.s1)
    radii = np.linspace(0.0, R_star, approx.s2)
    pts = [np.array([0.0, 0.0, -g])]
    pts += [np.array([R_star * math.cos(a), R_star * math.sin(a), v3_star]) for a in alphas]
    pts += [
        np.array([r * math.cos(a), r * math.sin(a), math.sqrt(T**2 - r**2) - g])
        for a in alphas
        for r in radii
    ]
    return np.unique(np.round(np.array(pts), 12), axis=0)


def vc_inner(model: ModelConfig, approx: ApproximationConfig) -> Polytope:
    """``V_c^in`` (eq. 7): the convex hull of :func:`vc_inner_points`, coplanar facets merged."""
    return Polytope.from_vertices(vc_inner_points(model, approx))


def volume_ratio(model: ModelConfig, approx: ApproximationConfig) -> float:
    """``vol(V_c^in) / vol(V_c)`` (the paper's 91.9 % for s1 = 10, s2 = 3)."""
    return vc_inner(model, approx).volume() / vc_volume(model)
