"""The offline tube synthesis of Section III-B and its result, the :class:`TubeDesign`.

Four steps: (1) weights ``Q, R`` (eq. 30); (2) the gain ``K`` (eq. 31); (3) the mRPI outer
approximation ``Z`` (eq. 23b); (4) the tightened inputs ``V~ = V_c^in (-) V_c^ref`` (eq. 21b;
with offset-free action ``V_c^in (-) (V_c^ref (+) D)``, :mod:`flatmpc.offset_free`),
``V* = V~ (-) K Z`` (eq. 23c) and the terminal ingredients ``P, eps_f`` (Proposition 2).
The design is a read-only artefact saved as versioned JSON with a content hash.
"""

from __future__ import annotations

import hashlib
import json
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from scipy.linalg import block_diag

from flatmpc import terminal
from flatmpc.config import Config, merge
from flatmpc.errors import ConfigError, DesignCheckError, DesignFileError, InfeasibleDesignError
from flatmpc.fileio import write_atomic
from flatmpc.flatness import Array, axis_model, discrete_model
from flatmpc.invariant import Progress, mrpi_outer_product, rpi_violation
from flatmpc.reference import Reference
from flatmpc.sets import Polytope, vc_inner, vc_volume

FORMAT = "flatmpc.TubeDesign"
FORMAT_VERSION = 1


@dataclass(frozen=True, eq=False)
class TubeDesign:
    """Everything the online controller needs, computed once (Section III-B).

    Matrices: ``A (6, 6)``, ``B (6, 3)`` (eq. 2, with the config's drag), ``K (3, 6)`` (eq. 31),
    ``Q (6, 6)``, ``R (3, 3)`` (eq. 30), ``M, P (6, 6)`` (eqs. 10-11). Sets: ``W`` (eq. 29),
    ``Z`` (product of ``Z_axes``, eq. 23b), ``V_in`` (eq. 7), ``V_ref`` (eq. 20b), ``V_tilde``
    (eq. 21b), ``V_star`` (eq. 23c).
    """

    config: Config
    A: Array
    B: Array
    K: Array
    Q: Array
    R: Array
    M: Array
    P: Array
    eps_f: float
    W: Polytope
    Z_axes: tuple[Polytope, ...]
    V_in: Polytope
    V_ref: Polytope
    V_tilde: Polytope
    V_star: Polytope
    mrpi_alpha: float
    mrpi_s: int
    volume_ratio: float
    checks: dict[str, bool]
    margins: dict[str, float]
    synthesis_seconds: float

    @property
    def Z(self) -> Polytope:
        """The tube cross-section ``Z = Z_x x Z_y x Z_z`` in the state order of eq. 2."""
        return Polytope.product(*self.Z_axes)

    @property
    def A_cl(self) -> Array:
        """``A_d + B_d K``."""
        return self.A + self.B @ self.K

    @property
    def horizon(self) -> int:
        return self.config.tuning.horizon

    @property
    def ts(self) -> float:
        return self.config.model.ts

    @property
    def Z_halfwidths(self) -> Array:
        """Support of ``Z`` along each state axis, shape (6,) (m, m/s)."""
        return self.Z.support(np.eye(6))

    @property
    def ok(self) -> bool:
        return all(self.checks.values())

    @property
    def content_hash(self) -> str:
        """SHA-256 of the design's canonical JSON content (without the hash itself)."""
        return _hash(_content(self))


def _box_from_halfwidths(half: Array) -> Polytope:
    return Polytope.box(-half, half)


def feedback(config: Config) -> tuple[Array, Array, Array, Array, Array, Array, Array]:
    """Steps 1-2 and the terminal cost: ``A, B`` (eq. 2), ``K`` (eq. 31), ``Q, R`` (eq. 30),
    ``M`` (eq. 10) and ``P`` (eq. 11) of ``config``, in closed form."""
    model = config.model
    A, B = discrete_model(model.ts, model.drag)
    poles = terminal.axis_poles(config.tuning)
    K = block_diag(*(terminal.place_axis(*axis_model(model.ts, d), poles, model.ts) for d in model.drag))
    Q, R = terminal.weights(config.tuning)
    M = terminal.stage_bound(Q, R, K)
    return A, B, K, Q, R, M, terminal.lyapunov(A + B @ K, M)


def synthesize(config: Config, V_ref: Polytope | None = None, progress: Progress | None = None) -> TubeDesign:
    """Run the four-step synthesis of Section III-B.

    ``V_ref`` is the box ``V_c^ref`` of the reference's ``v_ref`` (eq. 20b); without it the
    config's ``[reference] vref_box`` is used, and without that the hover reference ``{0}``.

    Raises:
        InfeasibleDesignError: ``V_c^ref`` not inside ``V_c^in``, ``V*`` empty, or no ``E_f``.
    """
    start = time.perf_counter()
    model, tuning = config.model, config.tuning
    A, B, K, Q, R, M, P = feedback(config)
    A_cl = A + B @ K

    w = np.asarray(config.disturbance.w_max)
    W_axes = [_box_from_halfwidths(w[2 * i : 2 * i + 2]) for i in range(3)]
    W = _box_from_halfwidths(w)
    if np.any(w < W_MIN):
        raise InfeasibleDesignError(
            f"disturbance.w_max = {list(w)}: every half-width must be >= {W_MIN:g} for the mRPI "
            "approximation (0 must lie in the interior of W, eq. 29); raise the small ones"
        )
    blocks = [A_cl[2 * i : 2 * i + 2, 2 * i : 2 * i + 2] for i in range(3)]
    for block, wi in zip(blocks, np.split(w, 3), strict=True):
        _check_mrpi_terms(block, float(wi.max()), config)
    tube, parts = mrpi_outer_product(blocks, W_axes, config.invariant.precision, progress)
    Z, Z_axes = tube.Z, tuple(p.Z for p in parts)

    V_in = vc_inner(model, config.approximation)
    if V_ref is None:
        box = config.reference.vref_box
        V_ref = _box_from_halfwidths(np.asarray(box if box is not None else np.zeros(3)))
    # the offset-free compensation's range D is reserved next to V_c^ref (flatmpc.offset_free)
    d_max = np.asarray(tuning.d_max) if tuning.offset_free else np.zeros(3)
    reserved = V_ref.support(V_in.A) + np.abs(V_in.A) @ d_max  # support of V_c^ref (+) D
    if np.any(reserved > V_in.b + 1e-9):
        raise InfeasibleDesignError(
            "V_c^ref (+) D is not inside V_c^in (eq. 20b): the reference (and the offset-free "
            "range tuning.d_max) ask for more thrust or tilt than the input limits allow"
        )
    V_tilde = Polytope(V_in.A, V_in.b - reserved)
    V_star = Polytope(V_tilde.A, V_tilde.b - Z.support(V_tilde.A @ K))
    _center, radius = V_star.chebyshev()
    if radius <= 0:
        raise InfeasibleDesignError(
            f"V* = (V_c^in - V_c^ref) - K Z is empty (Chebyshev radius {radius:.3g} m/s^2): "
            "W is too large or K too aggressive for these input limits"
        )
    V_tilde, V_star = V_tilde.with_vertices(), V_star.with_vertices()
    if np.any(V_star.b <= 0):
        raise InfeasibleDesignError(
            f"0 is not inside V* (min margin {V_star.b.min():.3g} m/s^2): the reference box and "
            "the tube leave no input to stabilize the error (Remark 3)"
        )
    eps_f = terminal.terminal_level(P, K, V_star)
    margins, checks = verify(A_cl, K, Q, R, M, P, eps_f, Z_axes, W, V_star)
    return TubeDesign(
        config=config,
        A=A,
        B=B,
        K=K,
        Q=Q,
        R=R,
        M=M,
        P=P,
        eps_f=eps_f,
        W=W,
        Z_axes=Z_axes,
        V_in=V_in,
        V_ref=V_ref,
        V_tilde=V_tilde,
        V_star=V_star,
        mrpi_alpha=tube.alpha,
        mrpi_s=tube.s,
        volume_ratio=V_in.volume() / vc_volume(model),
        checks=checks,
        margins=margins,
        synthesis_seconds=time.perf_counter() - start,
    )


MRPI_TERMS_MAX = 120
"""Refuse a synthesis whose mRPI search is estimated to need more terms than this: the search's
cost grows about as ``s^2.5`` (measured: s = 119 took 0.8 s per axis, s = 520 took 12 s, s = 849
38 s), and the estimate is about half the terms actually taken."""
W_MIN = 1e-6
"""Smallest half-width of ``W`` (m, m/s) the mRPI approximation is computed for."""


def _check_mrpi_terms(block: Array, w_max: float, config: Config) -> None:
    """Refuse, before the search, an axis whose mRPI needs more than :data:`MRPI_TERMS_MAX` terms.

    ``A^s W inside alpha W`` needs ``alpha`` of the order of ``rho^s`` (``rho`` the spectral radius
    of the axis' ``A_cl``) and the search of :func:`~flatmpc.invariant.mrpi_outer` stops at
    ``alpha <= eps / (eps + M(s))`` with ``M(s)`` near ``w_max / (1 - rho)``: about
    ``ln(eps / (eps + w_max / (1 - rho))) / ln(rho)`` terms.
    """
    rho = float(np.max(np.abs(np.linalg.eigvals(block))))
    eps = config.invariant.precision
    if rho >= 1.0:
        return  # mrpi_outer refuses a non-Schur A_cl at once
    terms = np.log(eps / (eps + w_max / (1 - rho))) / np.log(rho) if rho > 0 else 1.0
    if terms > MRPI_TERMS_MAX:
        model, tuning = config.model, config.tuning
        raise InfeasibleDesignError(
            f"tuning.mu_K = {tuning.mu_K} with model.ts = {model.ts} s: the closed-loop error shrinks "
            f"by only {100 * (1 - rho):.3g} % per step (|z| = {rho:.6f}), so the mRPI tube Z (eq. 23b) "
            f"needs about {terms:.0f} terms (limit {MRPI_TERMS_MAX}); raise tuning.mu_K "
            "(or invariant.precision)"
        )


def verify(
    A_cl: Array,
    K: Array,
    Q: Array,
    R: Array,
    M: Array,
    P: Array,
    eps_f: float,
    Z_axes: tuple[Polytope, ...],
    W: Polytope,
    V_star: Polytope,
) -> tuple[dict[str, float], dict[str, bool]]:
    """The margins and checks of a design (Propositions 1-2, eqs. 8-15, 23b-c), from its parts.

    Used by :func:`synthesize` and again by :func:`load`, so a file's ``checks`` are recomputed.
    """
    _center, radius = V_star.chebyshev()
    P_axes = [P[2 * i : 2 * i + 2, 2 * i : 2 * i + 2] for i in range(3)]
    z_level_axes = [
        float(np.max(np.einsum("ij,jk,ik->i", Zi.vertices, Pi, Zi.vertices)))  # type: ignore[arg-type]
        for Zi, Pi in zip(Z_axes, P_axes, strict=True)
    ]
    margins = {
        "spectral_radius_A_cl": float(np.max(np.abs(np.linalg.eigvals(A_cl)))),
        "V_star_chebyshev_radius": float(radius),
        "V_star_min_rhs": float(V_star.b.min()),
        "rpi_violation": rpi_violation(A_cl, Polytope.product(*Z_axes), W),
        "Z_max_level_6d": float(sum(z_level_axes)),
        "Z_max_level_axis": float(max(z_level_axes)),
        "eps_f": eps_f,
        "decrease_margin": terminal.decrease_margin(Q, R, K, M),
        "invariance_margin": terminal.invariance_margin(A_cl, P),
    }
    checks = {
        "A_cl_schur": margins["spectral_radius_A_cl"] < 1.0,
        "V_star_nonempty": radius > 0,
        "origin_in_interior_of_X_tilde": margins["V_star_min_rhs"] > 0,
        "Z_rpi": margins["rpi_violation"] <= 1e-9,
        "Z_in_E_f": margins["Z_max_level_6d"] <= eps_f,
        "Z_in_E_f_per_axis": margins["Z_max_level_axis"] <= eps_f,
        "terminal_decrease": margins["decrease_margin"] >= -1e-9,
        "E_f_invariant": margins["invariance_margin"] >= -1e-9,
    }
    return margins, checks


CHECK_MEANING = {
    "A_cl_schur": "A_d + B_d K is Schur (eq. 31)",
    "V_star_nonempty": "V* is not empty (eq. 23c)",
    "origin_in_interior_of_X_tilde": "0 inside V* (Remark 3)",
    "Z_rpi": "Z is robust positively invariant (eq. 23b)",
    "Z_in_E_f": "Z inside E_f (Proposition 2)",
    "Z_in_E_f_per_axis": "each axis' Z inside E_f (Proposition 2)",
    "terminal_decrease": "terminal cost decreases (eq. 10)",
    "E_f_invariant": "E_f is invariant (eq. 11)",
}


def require_ok(design: TubeDesign) -> None:
    """Refuse a design whose own checks fail (``sim`` and ``fly`` without ``--force``).

    Raises:
        DesignCheckError: naming each failed check and what it means.
    """
    failed = [name for name, ok in design.checks.items() if not ok]
    if failed:
        what = "; ".join(f"{name} ({CHECK_MEANING.get(name, 'own check')})" for name in failed)
        raise DesignCheckError(
            f"design {design.content_hash[:12]} fails its checks: {what}; its guarantee does not "
            "hold (change the config, or pass --force to run it anyway)"
        )


def design_for(reference: Reference, config: Config, progress: Progress | None = None) -> TubeDesign:
    """The design of ``config`` for ``reference``: ``V_c^ref`` is its ``v_ref`` box (eq. 20b).

    Raises:
        ConfigError: the reference was built for another drag than the config's model.
        InfeasibleDesignError: as :func:`synthesize`.
    """
    if not np.allclose(reference.drag, config.model.drag, rtol=0, atol=1e-12):
        raise ConfigError(
            f"reference {reference.name!r} is for drag {list(reference.drag)} 1/s, the config's model "
            f"for {list(config.model.drag)}: build the reference with this config"
        )
    return synthesize(config, V_ref=reference.vref_box(), progress=progress)


# --- JSON ---------------------------------------------------------------------------------------


def _poly_json(p: Polytope) -> dict[str, Any]:
    return {
        "A": p.A.tolist(),
        "b": p.b.tolist(),
        "vertices": None if p.vertices is None else p.vertices.tolist(),
    }


def _poly_load(d: dict[str, Any]) -> Polytope:
    V = d.get("vertices")
    return Polytope(
        np.asarray(d["A"], dtype=float).reshape(len(d["A"]), -1),
        np.asarray(d["b"], dtype=float),
        None if V is None else np.asarray(V, dtype=float),
    )


_MATRICES = ("A", "B", "K", "Q", "R", "M", "P")
_SETS = ("W", "V_in", "V_ref", "V_tilde", "V_star")


def _content(d: TubeDesign) -> dict[str, Any]:
    return {
        "config": d.config.to_dict(),
        "matrices": {name: getattr(d, name).tolist() for name in _MATRICES},
        "eps_f": d.eps_f,
        "sets": {name: _poly_json(getattr(d, name)) for name in _SETS}
        | {"Z": {"axes": [_poly_json(z) for z in d.Z_axes], "A": d.Z.A.tolist(), "b": d.Z.b.tolist()}},
        "mrpi": {"alpha": d.mrpi_alpha, "s": d.mrpi_s},
        "volume_ratio": d.volume_ratio,
        "checks": d.checks,
        "margins": d.margins,
        "synthesis_seconds": d.synthesis_seconds,
    }


def _hash(content: dict[str, Any]) -> str:
    """SHA-256 of the canonical JSON of everything but the (machine-dependent) timing."""
    hashed = {k: v for k, v in content.items() if k != "synthesis_seconds"}
    canonical = json.dumps(hashed, sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(canonical.encode()).hexdigest()


def to_json(design: TubeDesign) -> str:
    """Versioned, human-readable JSON (floats written round-trip exact)."""
    content = _content(design)
    doc = {"format": FORMAT, "version": FORMAT_VERSION, "sha256": _hash(content)} | content
    return json.dumps(doc, indent=1)


def save(design: TubeDesign, path: str | Path) -> Path:
    """Write ``design`` to ``path`` as JSON, atomically (:mod:`flatmpc.fileio`); returns the path."""
    return write_atomic(path, to_json(design))


def load(path: str | Path) -> TubeDesign:
    """Read a design written by :func:`save`, verifying it before any use.

    Verified: format, version and hash; every key present, finite and of its shape (``A, Q, M, P
    (6, 6)``, ``B (6, 3)``, ``K (3, 6)``, ``R (3, 3)``, each set's ``A (m, n)``, ``b (m,)``); ``Q, M,
    P`` symmetric and ``P`` positive definite; ``A, B, K, Q, R, M, P, W`` and ``eps_f`` equal to what
    the file's own config gives (eqs. 2, 12, 29-31: so a hand-scaled ``K`` with a fresh hash is
    refused); and the stored ``checks`` equal to the ones :func:`verify` recomputes.

    Raises:
        DesignFileError: unreadable or malformed file, or any of the above fails (one line, naming it).
    """
    file = Path(path)
    try:
        doc = json.loads(file.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError, RecursionError) as exc:
        raise DesignFileError(f"cannot read design {file}: {exc}") from None
    if not isinstance(doc, dict) or doc.get("format") != FORMAT:
        raise DesignFileError(f"{file} is not a flatmpc design file (format {FORMAT!r})")
    if doc.get("version") != FORMAT_VERSION:
        raise DesignFileError(f"{file}: design version {doc.get('version')!r}, expected {FORMAT_VERSION}")
    content = {k: v for k, v in doc.items() if k not in ("format", "version", "sha256")}
    if _hash(content) != doc.get("sha256"):
        raise DesignFileError(f"{file}: content hash mismatch (the file was edited or is corrupt)")
    try:
        design = _from_doc(doc)
        _validate(design)
    except ConfigError as exc:
        raise DesignFileError(f"{file}: {exc}") from None
    except KeyError as exc:
        raise DesignFileError(f"{file}: missing key {exc}") from None
    except (TypeError, ValueError, IndexError, AttributeError) as exc:
        raise DesignFileError(f"{file}: malformed design: {exc}") from None
    return design


def _from_doc(doc: dict[str, Any]) -> TubeDesign:
    mats: dict[str, Any] = {name: _finite(name, doc["matrices"][name]) for name in _MATRICES}
    sets: dict[str, Any] = {name: _poly_load(doc["sets"][name]) for name in _SETS}
    return TubeDesign(
        config=merge(doc["config"]),
        **mats,
        eps_f=float(_finite("eps_f", doc["eps_f"])),
        Z_axes=tuple(_poly_load(z) for z in doc["sets"]["Z"]["axes"]),
        **sets,
        mrpi_alpha=float(doc["mrpi"]["alpha"]),
        mrpi_s=int(doc["mrpi"]["s"]),
        volume_ratio=float(doc["volume_ratio"]),
        checks={str(k): bool(v) for k, v in doc["checks"].items()},
        margins={str(k): float(v) for k, v in doc["margins"].items()},
        synthesis_seconds=float(doc["synthesis_seconds"]),
    )


def _finite(name: str, value: Any) -> Array:
    if isinstance(value, str | bool | dict):
        raise DesignFileError(f"{name} is {type(value).__name__}, expected numbers")
    a = np.asarray(value, dtype=float)
    if not np.all(np.isfinite(a)):
        raise DesignFileError(f"{name} holds NaN or infinite values")
    return a


_SHAPES = {"A": (6, 6), "B": (6, 3), "K": (3, 6), "Q": (6, 6), "R": (3, 3), "M": (6, 6), "P": (6, 6)}
_SET_DIMS = {"W": 6, "V_in": 3, "V_ref": 3, "V_tilde": 3, "V_star": 3}


def _validate(d: TubeDesign) -> None:
    """Shapes, symmetry, definiteness, agreement with the config and the recomputed checks."""
    for name, shape in _SHAPES.items():
        if getattr(d, name).shape != shape:
            raise DesignFileError(f"{name} has shape {getattr(d, name).shape}, expected {shape}")
    for name in ("Q", "M", "P"):
        S = getattr(d, name)
        if not np.allclose(S, S.T, rtol=1e-9, atol=1e-12):
            raise DesignFileError(f"{name} is not symmetric")
    if np.linalg.eigvalsh(d.P).min() <= 0:
        raise DesignFileError("P is not positive definite (eq. 11)")
    polys = {name: getattr(d, name) for name in _SET_DIMS} | {
        f"Z axis {i}": z for i, z in enumerate(d.Z_axes)
    }
    dims = _SET_DIMS | {f"Z axis {i}": 2 for i in range(len(d.Z_axes))}
    if len(d.Z_axes) != 3:
        raise DesignFileError(f"Z has {len(d.Z_axes)} axes, expected 3")
    for name, poly in polys.items():
        rows = poly.A.shape[0]
        if poly.A.shape != (rows, dims[name]) or poly.b.shape != (rows,) or rows == 0:
            raise DesignFileError(
                f"set {name}: A {poly.A.shape} and b {poly.b.shape} do not fit dimension {dims[name]}"
            )
        V = poly.vertices
        if not (np.all(np.isfinite(poly.A)) and np.all(np.isfinite(poly.b))):
            raise DesignFileError(f"set {name} holds NaN or infinite values")
        if V is not None and (V.ndim != 2 or V.shape[1] != dims[name] or not np.all(np.isfinite(V))):
            raise DesignFileError(f"set {name}: vertices of shape {V.shape}, expected (k, {dims[name]})")
    for name in ("Z axis 0", "Z axis 1", "Z axis 2", "V_star"):
        if polys[name].vertices is None:
            raise DesignFileError(f"set {name} has no vertices")
    config = d.config
    for name, value in zip(_MATRICES, feedback(config), strict=True):
        if not np.allclose(getattr(d, name), value, rtol=1e-8, atol=1e-10):
            raise DesignFileError(
                f"{name} is not the one its config gives (eqs. 2, 10-11, 30-31): the file was edited"
            )
    if not np.allclose(
        d.W.b, _box_from_halfwidths(np.asarray(config.disturbance.w_max)).b, rtol=1e-12, atol=0
    ):
        raise DesignFileError("W is not the box of its config's disturbance.w_max (eq. 29)")
    if not np.isclose(d.eps_f, terminal.terminal_level(d.P, d.K, d.V_star), rtol=1e-8, atol=0):
        raise DesignFileError("eps_f is not the terminal level of its P, K and V* (eq. 12)")
    _margins, checks = verify(d.A_cl, d.K, d.Q, d.R, d.M, d.P, d.eps_f, d.Z_axes, d.W, d.V_star)
    if checks != d.checks:
        differ = [k for k in checks if checks[k] != d.checks.get(k)] + [
            k for k in d.checks if k not in checks
        ]
        raise DesignFileError(
            f"stored checks {differ} disagree with the recomputed ones: the file was edited"
        )


def summary(design: TubeDesign) -> dict[str, Any]:
    """The keys ``flatmpc synth --json`` prints."""
    return {
        "K": design.K.tolist(),
        "P": design.P.tolist(),
        "P_axis": design.P[:2, :2].tolist(),
        "P_axes": [design.P[2 * i : 2 * i + 2, 2 * i : 2 * i + 2].tolist() for i in range(3)],
        "eps_f": design.eps_f,
        "volume_ratio": design.volume_ratio,
        "Z_halfwidths": design.Z_halfwidths.tolist(),
        "mrpi": {"alpha": design.mrpi_alpha, "s": design.mrpi_s},
        "checks": design.checks,
        "margins": design.margins,
        "synthesis_seconds": design.synthesis_seconds,
        "sha256": design.content_hash,
    }
