"""Algorithm 1 in C (``flatmpc_controller_step``, ``flatmpc/csrc/flatmpc_step.h``) for onboard use.

:func:`generate_step` writes the design's data of the step (``K``, ``V~`` of eq. 21b, the V*
right-hand side of eq. 23c, ``eps_f``, ``g``, ``ts``, and :func:`feasible_set_bounds`, an outer
bound of the feasible errors) as ``flatmpc_step_data.h`` next to the solver
sources of :func:`flatmpc.codegen.generate`, with the step's C sources; :func:`build_step` compiles
the solver and the step into one shared library per precision; :class:`CompiledStep` loads it with
ctypes, so that the host tests check the C step against :class:`~flatmpc.controller.TubeController`.
The same sources are cross-built for the Cortex-M4 by :mod:`flatmpc.embedded`.
"""

from __future__ import annotations

import argparse
import ctypes
import subprocess
import sys
from importlib import resources
from pathlib import Path

import clarabel
import numpy as np
from numpy.typing import ArrayLike
from scipy import sparse

from flatmpc import codegen
from flatmpc.codegen import NU, NX, PRECISIONS, CodegenError, _c_array
from flatmpc.command import Command
from flatmpc.config import load_config
from flatmpc.controller import check_compatible
from flatmpc.errors import FlatmpcError, SolverUnavailableError
from flatmpc.flatness import Array
from flatmpc.mpc import build_condensed
from flatmpc.reference import Reference, by_name
from flatmpc.status import SolveStatus
from flatmpc.synthesis import TubeDesign, load, synthesize
from flatmpc.tube import TUBE_TOL

STEP_SOURCE = "flatmpc_step.c"
STEP_HEADER = "flatmpc_step.h"
STEP_DATA = "flatmpc_step_data.h"
REFERENCE_HEADER = "flatmpc_reference.h"


def step_library(precision: str = "double") -> str:
    """File name of the shared library of solver plus step for one precision."""
    codegen.library_names(precision)  # validates the name
    return "libflatmpc_step.so" if precision == "double" else f"libflatmpc_step_{precision}.so"


BOUND_MARGIN = 1e-6
"""Added to each bound (relative, plus absolute): 100 times Clarabel's tolerance."""


def outer_directions() -> Array:
    """``C (24, 6)``: per axis, the 8 unit directions at 45 degree steps in the (position,
    velocity) plane of that axis."""
    rows = []
    for axis in range(3):
        for k in range(8):
            c = np.zeros(6)
            c[2 * axis], c[2 * axis + 1] = np.cos(k * np.pi / 4), np.sin(k * np.pi / 4)
            rows.append(c)
    return np.array(rows)


def feasible_set_bounds(design: TubeDesign, C: Array) -> Array:
    """``h (len(C),)`` with ``c_i' x~ <= h_i`` for every error ``x~`` at which eqs. 22-23 are feasible
    for the design's V* right-hand side and ``eps_f``: an outer bound of that set.

    ``h_i = max c_i' x~`` over ``(x~, z)`` with ``A z <= b0 + Bp [x~; vstar_rhs]`` and
    ``||L z|| <= sqrt(eps_f)``, an SOCP solved by Clarabel; the larger of its primal and dual
    objectives (the dual one bounds the maximum) plus :data:`BOUND_MARGIN`.
    """
    qp = build_condensed(design)
    Bx, Bv = qp.Bp[:, :NX], qp.Bp[:, NX:]
    n = NX + qp.n
    A = sparse.csc_matrix(
        np.vstack([np.hstack([-Bx, qp.A]), np.zeros((1, n)), np.hstack([np.zeros((NX, NX)), -qp.L])])
    )
    b = np.concatenate([qp.b0 + Bv @ design.V_star.b, [np.sqrt(design.eps_f)], np.zeros(NX)])
    cones = [clarabel.NonnegativeConeT(qp.m), clarabel.SecondOrderConeT(NX + 1)]
    settings = clarabel.DefaultSettings()
    settings.verbose = False
    settings.tol_gap_abs = settings.tol_gap_rel = settings.tol_feas = 1e-8
    P = sparse.csc_matrix((n, n))
    bounds = []
    for c in C:
        q = np.concatenate([-c, np.zeros(qp.n)])  # minimise -c'x~
        sol = clarabel.DefaultSolver(P, q, A, b, cones, settings).solve()
        if str(sol.status) != "Solved":
            raise CodegenError(f"the outer bound of the feasible set along {c.tolist()} failed: {sol.status}")
        h = max(-sol.obj_val, -sol.obj_val_dual)
        bounds.append(h + BOUND_MARGIN * (1.0 + abs(h)))
    return np.array(bounds)


def _z_rows_by_axis(design: TubeDesign) -> str:
    """``Z = {A e <= b}`` (unit rows) for the C step as the product of its axes (x, y, z): the rows
    of axis ``a`` touch only ``e[2a], e[2a+1]``, so each is stored as its 2 nonzero values (a third
    of the flash of the full rows)."""
    A, b = design.Z.A, design.Z.b
    axis = np.array([int(np.flatnonzero(row)[0]) // 2 for row in A])
    block = np.zeros_like(A)
    for a in range(3):
        block[axis == a, 2 * a : 2 * a + 2] = A[axis == a, 2 * a : 2 * a + 2]
    if not (np.array_equal(block, A) and np.all(np.diff(axis) >= 0)):
        raise CodegenError("Z is not a product of per-axis sets with its rows ordered by axis")
    start = np.searchsorted(axis, np.arange(4))
    pairs = np.array([A[r, 2 * axis[r] : 2 * axis[r] + 2] for r in range(len(A))])
    return "".join(
        [
            "/* Z = {A e <= b} (unit rows) by axis: rows Z_start[a]..Z_start[a+1] of axis a hold\n"
            " * the coefficients of e[2a], e[2a+1] (Z_A2 (rows, 2) row-major) */\n",
            f"#define FLATMPC_STEP_Z_ROWS {len(A)}\n",
            _c_array("int", "flatmpc_step_Z_start", start),
            _c_array("flatmpc_real", "flatmpc_step_Z_A2", pairs),
            _c_array("flatmpc_real", "flatmpc_step_Z_b", b),
        ]
    )


def _step_data_header(design: TubeDesign) -> str:
    g = design.config.model.g
    C = outer_directions()
    h = feasible_set_bounds(design, C)
    return "".join(
        [
            "/* flatmpc_step_data.h -- generated by flatmpc.onboard: the design data of Algorithm 1.\n"
            " * Included by flatmpc_step.c only. */\n"
            "#ifndef FLATMPC_STEP_DATA_H\n#define FLATMPC_STEP_DATA_H\n\n",
            f'#define FLATMPC_STEP_DESIGN "{design.content_hash}"\n',
            f"#define FLATMPC_STEP_TS {design.ts!r}   /* s */\n",
            f"#define FLATMPC_STEP_G {g!r}   /* m/s^2 */\n",
            f"#define FLATMPC_STEP_EPS_F {design.eps_f!r}   /* terminal level (Prop. 2) */\n",
            f"#define FLATMPC_STEP_VT_ROWS {design.V_tilde.A.shape[0]}\n",
            f"#define FLATMPC_STEP_VIN_ROWS {design.V_in.A.shape[0]}\n",
            f"#define FLATMPC_STEP_RECOVERY_LEVEL {design.config.tuning.recovery_level!r}   /* 0: off */\n",
            f"#define FLATMPC_STEP_TUBE_TOL {TUBE_TOL!r}   /* flatmpc.tube.TUBE_TOL */\n\n",
            "/* K (3, 6) row-major, the tube gain of eq. 24 */\n",
            _c_array("flatmpc_real", "flatmpc_step_K", design.K),
            "/* V~ = {v : A v <= b} (eq. 21b): A (rows, 3) row-major, b (rows,) */\n",
            _c_array("flatmpc_real", "flatmpc_step_Vt_A", design.V_tilde.A),
            _c_array("flatmpc_real", "flatmpc_step_Vt_b", design.V_tilde.b),
            "/* the recovery law: A_d (6, 6), B_d (6, 3) row-major (eq. 2); V_c^in = {A v <= b} (eq. 7) */\n",
            _c_array("flatmpc_real", "flatmpc_step_Ad", design.A),
            _c_array("flatmpc_real", "flatmpc_step_Bd", design.B),
            _z_rows_by_axis(design),
            _c_array("flatmpc_real", "flatmpc_step_Vin_A", design.V_in.A),
            _c_array("flatmpc_real", "flatmpc_step_Vin_b", design.V_in.b),
            "/* right-hand side of V* (eq. 23c), the vstar_rhs argument of flatmpc_solve */\n",
            _c_array("flatmpc_real", "flatmpc_step_vstar_rhs", design.V_star.b),
            "/* outer bound of the errors x~ at which eqs. 22-23 are feasible (with this V* and eps_f):\n"
            " * C x~ <= h, C (rows, 6) row-major (flatmpc.onboard.feasible_set_bounds) */\n",
            f"#define FLATMPC_STEP_OUTER_ROWS {len(h)}\n",
            _c_array("flatmpc_real", "flatmpc_step_outer_C", C),
            _c_array("flatmpc_real", "flatmpc_step_outer_h", h),
            "\n#endif /* FLATMPC_STEP_DATA_H */\n",
        ]
    )


def generate_step(design: TubeDesign, out_dir: str | Path) -> Path:
    """Write the solver (:func:`flatmpc.codegen.generate`) and the step sources for ``design``.

    A design with a state box (``[tuning] state_box``) is refused: the step gets only the current
    reference sample, and the box's right-hand side needs the reference over the horizon."""
    qp = build_condensed(design)
    if qp.m_s:
        raise CodegenError(
            "the onboard step does not support [tuning] state_box (its right-hand side needs the "
            "reference over the horizon); remove it for flatmpc.onboard / make embedded"
        )
    out = codegen.generate(qp, out_dir)
    (out / STEP_DATA).write_text(_step_data_header(design))
    core = resources.files("flatmpc") / "csrc"
    for name in (STEP_SOURCE, STEP_HEADER):
        (out / name).write_text((core / name).read_text())
    return out


def build_step(out_dir: str | Path, precision: str = "double", cc: str = "gcc") -> Path:
    """Compile the solver (:func:`flatmpc.codegen.build`) and the step into :func:`step_library`."""
    out = Path(out_dir)
    codegen.build(out, cc=cc, precision=precision)
    flags = [*codegen.BASE_CFLAGS, *PRECISIONS[precision][1]]
    suffix = "" if precision == "double" else f"_{precision}"
    objects = [out / (Path(src).stem + suffix + ".o") for src in (*codegen.CORE_SOURCES, codegen.CASADI_FILE)]
    step_obj = out / f"flatmpc_step{suffix}.o"
    lib = out / step_library(precision)
    try:
        subprocess.check_call([cc, *flags, "-I", str(out), "-c", str(out / STEP_SOURCE), "-o", str(step_obj)])
        tmp = lib.with_suffix(".tmp.so")
        subprocess.check_call([cc, "-shared", "-o", str(tmp), str(step_obj), *map(str, objects), "-lm"])
        tmp.replace(lib)
    except (OSError, subprocess.CalledProcessError) as exc:
        raise CodegenError(f"building the controller step in {out} failed: {exc}") from exc
    return lib


def _command_struct(real: type[ctypes.c_double] | type[ctypes.c_float]) -> type[ctypes.Structure]:
    """ctypes mirror of ``flatmpc_command`` (flatmpc_step.h)."""
    fields = [
        ("T", real),
        ("phi", real),
        ("theta", real),
        ("v", real * NU),
        ("x_nominal", real * NX),
        ("v_nominal", real * NU),
        ("status", ctypes.c_int),
        ("fallback", ctypes.c_int),
        ("iterations", ctypes.c_int),
        ("recovery", ctypes.c_int),
    ]
    return type("FlatmpcCommand", (ctypes.Structure,), {"_fields_": fields})


class CompiledStep:
    """``flatmpc_controller_step`` from :func:`build_step`'s library (a file or its folder).

    ``design`` must be the one the library was generated for (its content hash is checked).
    """

    def __init__(self, lib_path: str | Path, design: TubeDesign, precision: str = "double") -> None:
        path = Path(lib_path)
        if path.is_dir():
            path = path / step_library(precision)
        if not path.is_file():
            raise SolverUnavailableError(
                f"compiled controller step not found at {path}; run build_step first"
            )
        lib = ctypes.CDLL(str(path.resolve()))
        lib.flatmpc_step_design.restype = ctypes.c_char_p
        if lib.flatmpc_step_design().decode() != design.content_hash:
            raise SolverUnavailableError(
                f"the controller step in {path} was generated for a different design"
            )
        lib.flatmpc_real_bytes.restype = ctypes.c_size_t
        real = PRECISIONS[precision][0]
        if lib.flatmpc_real_bytes() != ctypes.sizeof(real):
            raise SolverUnavailableError(f"the controller step in {path} is not {precision}")
        lib.flatmpc_controller_bytes.restype = ctypes.c_size_t
        lib.flatmpc_controller_init.argtypes = [ctypes.c_void_p]
        lib.flatmpc_controller_init.restype = None
        lib.flatmpc_set_budget.argtypes = [ctypes.c_void_p, ctypes.c_int]
        lib.flatmpc_set_budget.restype = None
        self._Command = _command_struct(real)
        rptr = ctypes.POINTER(real)
        lib.flatmpc_controller_step.argtypes = [
            ctypes.c_void_p,
            rptr,
            rptr,
            rptr,
            real,
            ctypes.POINTER(self._Command),
        ]
        lib.flatmpc_controller_step.restype = ctypes.c_int
        self._dtype = np.float32 if real is ctypes.c_float else np.float64
        self._rptr = rptr
        self._controller = (ctypes.c_double * ((lib.flatmpc_controller_bytes() + 7) // 8))()
        self._lib = lib
        self.precision = precision
        self.reset()

    def reset(self) -> None:
        """``flatmpc_controller_init``: no warm start, the compiled-in budget."""
        self._lib.flatmpc_controller_init(self._controller)

    def set_budget(self, steps: int) -> None:
        """Budget of every following solve in active-set steps (0: none), ``flatmpc_set_budget``.
        The workspace is the first member of ``flatmpc_controller``."""
        self._lib.flatmpc_set_budget(self._controller, max(0, int(steps)))

    def step(self, x: ArrayLike, x_ref: ArrayLike, v_ref: ArrayLike, psi: float) -> Command:
        """One step of Algorithm 1 (state ``x (6,)``, reference ``x_ref (6,)``, ``v_ref (3,)``, yaw rad)."""
        args = [
            np.ascontiguousarray(np.asarray(a, dtype=float).ravel(), dtype=self._dtype)
            for a in (x, x_ref, v_ref)
        ]
        cmd = self._Command()
        rc = self._lib.flatmpc_controller_step(
            self._controller, *(a.ctypes.data_as(self._rptr) for a in args), float(psi), ctypes.byref(cmd)
        )
        if rc < 0:
            raise CodegenError("flatmpc_controller_step: v left the domain of phi_psi (eq. 4)")
        return Command(
            T=float(cmd.T),
            phi=float(cmd.phi),
            theta=float(cmd.theta),
            v=np.array(cmd.v, dtype=float),
            x_nominal=np.array(cmd.x_nominal, dtype=float),
            v_nominal=np.array(cmd.v_nominal, dtype=float),
            status=SolveStatus(cmd.status),
            iterations=int(cmd.iterations),
            fallback=bool(cmd.fallback),
            recovery=bool(cmd.recovery),
        )


def reference_header(reference: Reference) -> str:
    """``flatmpc_reference.h``: ``x_ref (K+1, 6)`` and ``v_ref (K, 3)`` baked into the Crazyflie app."""
    return "".join(
        [
            f"/* flatmpc_reference.h -- generated by flatmpc.onboard: reference {reference.name!r} at\n"
            f" * ts = {reference.ts} s: x_ref (K+1, 6) [x, vx, y, vy, z, vz] m, m/s; v_ref (K, 3) m/s^2 */\n",
            "#ifndef FLATMPC_REFERENCE_H\n#define FLATMPC_REFERENCE_H\n\n",
            f"#define FLATMPC_REF_STEPS {len(reference)}\n",
            _c_array("float", "flatmpc_ref_x", reference.x_ref),
            _c_array("float", "flatmpc_ref_v", reference.v_ref),
            "\n#endif /* FLATMPC_REFERENCE_H */\n",
        ]
    )


def main(argv: list[str] | None = None) -> int:
    """``python -m flatmpc.onboard``: sources of the Crazyflie app (``embedded/crazyflie``, make gen)."""
    parser = argparse.ArgumentParser(prog="python -m flatmpc.onboard", description=main.__doc__)
    parser.add_argument("--ref", default="circle", help="waypoints, circle or a CSV file (default circle)")
    parser.add_argument("--design", help="design JSON (default: synthesized for the reference)")
    parser.add_argument("--config", help="configuration TOML")
    parser.add_argument("--out", required=True, help="folder for the generated sources")
    args = parser.parse_args(argv)
    try:
        config = load_config(args.config)
        reference = by_name(args.ref, config)
        design = load(args.design) if args.design else synthesize(config, V_ref=reference.vref_box())
        check_compatible(design, reference)
        out = generate_step(design, args.out)
        (out / REFERENCE_HEADER).write_text(reference_header(reference))
    except FlatmpcError as exc:
        print(f"flatmpc.onboard: {exc}", file=sys.stderr)
        return 2
    print(f"wrote the solver, the step and reference {reference.name!r} ({len(reference)} steps) to {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
