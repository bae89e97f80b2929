"""Eqs. 22-23 stated in CasADi and generated whole by CasADi's code generator.

``flatmpc codegen --solver casadi`` writes a build folder with the same API
(``flatmpc_solver.h``) as our core (:mod:`flatmpc.codegen`), so the controller, the simulator,
the bridge and the C harness run either:

- the problem is stated from the design in CasADi: ``x*_{i+1} = A x*_i + B v*_i`` (eq. 23a,
  states eliminated symbolically), the cost of eq. 22, ``Z (x~ - x*_0)`` (eq. 23b),
  ``v*_i in V*`` (eq. 23c), the optional state box of :mod:`flatmpc.mpc` and the terminal
  ellipsoid ``x*_N' P x*_N <= eps_f`` (eq. 12) kept
  exact as a quadratic constraint;
- it is solved by CasADi's ``sqpmethod`` (exact Hessian) over the dual active-set QP solver DAQP
  (``qpsol`` "daqp", tolerances 1e-12), a codegen-capable pair: measured on random and
  closed-loop states it meets our core to about 1e-12, while ``qrqp`` and DAQP at its default
  tolerance (1e-6) stall on a third of the feasible states (see the bench);
- infeasibility is decided by a second generated problem (phase 1): ``min ||L z||^2`` over the
  linear constraints (DAQP with proximal iterations, as ``L'L`` is singular); the state is
  infeasible when its verified minimum exceeds ``eps_f``;
- CasADi also generates the checks (``flatmpc_casadi_check``: primal feasibility, stationarity,
  complementarity of the returned point; ``flatmpc_casadi_phase1_check``) and the nominal plan;
  the hand-written ``flatmpc_casadi_solver.c`` only moves arrays between them.

What CasADi generates and what this module changes in it:

- the SQP's iteration limit is a literal of the generated loop (``iter_count >= 30``) and DAQP's
  is its default setting (1000 per QP); :func:`generate` rewrites both into variables of the
  wrapper, so that ``flatmpc_set_budget`` bounds a solve as the C API states (each SQP
  iteration one QP charged ``FLATMPC_QP_SOLVE_COST`` steps plus DAQP's iterations);
- DAQP (``casadi/libdaqpstat.a``, headers in ``casadi/include``) calls ``malloc``/``free`` in
  every QP solve (``setup_daqp`` allocates its workspace, ``free_daqp_*`` releases it); :func:`build`
  links a copy whose ``malloc``/``calloc``/``realloc``/``free`` are renamed (``objcopy
  --redefine-sym``) to a static arena of the wrapper (``FLATMPC_CASADI_ARENA_BYTES``, a bound
  of DAQP's allocations for its ``n`` and ``m``), so no solve touches the heap;
- CasADi's and DAQP's memory stays in static storage: one solve at a time per process.
"""

from __future__ import annotations

import logging
import shutil
import subprocess
import tempfile
from importlib import resources
from pathlib import Path

import casadi as ca
import numpy as np

from flatmpc.codegen import (
    API_HEADERS,
    API_SOURCE,
    DIMS_HEADER,
    NU,
    NX,
    SHARED_LIB,
    STATIC_LIB,
    STATUS_HEADER,
    BuildArtifacts,
    CodegenError,
    fingerprint,
    status_header,
)
from flatmpc.fileio import write_atomic
from flatmpc.mpc import CondensedQCQP, build_condensed, state_box_rows
from flatmpc.synthesis import TubeDesign

log = logging.getLogger(__name__)

GENERATED = "flatmpc_casadi.c"
WRAPPER = "flatmpc_casadi_solver.c"
SQP_TOL_PR, SQP_TOL_DU, SQP_MAX_ITER = 1e-10, 1e-9, 30
DAQP_TOL = 1e-12
DAQP_MAX_ITER = 1000  # DAQP's DEFAULT_ITER_LIMIT (daqp/constants.h): the limit without a budget
DAQP_LIB = "libdaqp_flatmpc.a"  # DAQP with its heap calls renamed to the wrapper's arena
HEAP_SYMBOLS = ("malloc", "calloc", "realloc", "free")
# the generated text rewritten by _limits_from_wrapper: (pattern, replacement, occurrences)
LIMIT_PATCHES = (
    (f"if (iter_count >= {SQP_MAX_ITER}) break;", "if (iter_count >= flatmpc_casadi_sqp_max_iter) break;", 1),
    (
        "daqp_default_settings(&p.settings);",
        "daqp_default_settings(&p.settings);\n  p.settings.iter_limit = flatmpc_casadi_qp_iter_limit;",
        2,
    ),
)
PHASE1_PROX = 1e-3  # DAQP's proximal weight for the semidefinite phase-1 QP
CFLAGS = ("-std=c99", "-O2", "-fPIC", "-Wall", "-Wno-unused-variable", "-Wno-unused-but-set-variable")


def _statement(design: TubeDesign) -> dict[str, ca.SX]:
    """Eqs. 22-23 as CasADi expressions of ``z = [x*_0, v*_0..v*_{N-1}]`` and ``p = [x~, vstar_rhs, eps_f]``.

    ``vstar_rhs`` is the runtime right-hand side of :meth:`flatmpc.mpc.CondensedQCQP.parameter`
    (``V*``'s, then the state box's per stage). Returns ``z``, ``p``, ``f`` (cost, eq. 22), ``lin``
    (``A z - b``: Z rows, V* rows per stage, then state-box rows per stage, each divided by its
    norm), ``ell`` (``x*_N' P x*_N - eps_f``), ``Lz2``
    (``x*_N' P x*_N``) and ``plan`` (``x*_0..x*_N`` stacked, ``6 (N+1)``).
    """
    N = design.horizon
    G, Zs = design.V_star.A, design.Z
    z = ca.SX.sym("z", NX + NU * N)
    x_tilde = ca.SX.sym("x_tilde", NX)
    S, _ = state_box_rows(design)
    m_v, m_s = G.shape[0], S.shape[0]
    vstar_rhs = ca.SX.sym("vstar_rhs", m_v + m_s * (N + 1))
    eps_f = ca.SX.sym("eps_f")
    Q, R, P = (ca.DM(m) for m in (design.Q, design.R, design.P))
    A, B = ca.DM(design.A), ca.DM(design.B)
    x = z[:NX]
    states, cost, rows = [x], ca.SX(0), []
    z_norm, g_norm = np.linalg.norm(Zs.A, axis=1), np.linalg.norm(G, axis=1)
    rows.append((ca.DM(Zs.A) @ (x_tilde - x) - ca.DM(Zs.b)) / ca.DM(z_norm))  # (23b)
    for i in range(N):
        v = z[NX + NU * i : NX + NU * (i + 1)]
        cost += ca.bilin(Q, x, x) + ca.bilin(R, v, v)
        rows.append((ca.DM(G) @ v - vstar_rhs[:m_v]) / ca.DM(g_norm))  # (23c)
        x = A @ x + B @ v  # (23a)
        states.append(x)
    Sx = build_condensed(design).Sx if m_s else None
    for i, state in enumerate(states if Sx is not None else []):  # S x*_i <= box_rhs_i
        s_norm = np.linalg.norm(S @ Sx[NX * i : NX * (i + 1)], axis=1)  # type: ignore[index]
        rows.append((ca.DM(S) @ state - vstar_rhs[m_v + m_s * i : m_v + m_s * (i + 1)]) / ca.DM(s_norm))
    Lz2 = ca.bilin(P, x, x)
    return {
        "z": z,
        "p": ca.vertcat(x_tilde, vstar_rhs, eps_f),
        "f": cost + Lz2,
        "lin": ca.vertcat(*rows),
        "ell": Lz2 - eps_f,
        "Lz2": Lz2,
        "eps_f": eps_f,
        "plan": ca.vertcat(*states),
    }


def _functions(design: TubeDesign) -> list[ca.Function]:
    """The solver, phase 1, their checks and the plan, each a codegen-capable CasADi Function."""
    s = _statement(design)
    z, p, lin = s["z"], s["p"], s["lin"]
    g = ca.vertcat(lin, s["ell"])
    daqp = {"primal_tol": DAQP_TOL, "dual_tol": DAQP_TOL}
    nlp = ca.nlpsol(
        "flatmpc_casadi_nlp",
        "sqpmethod",
        {"x": z, "p": p, "f": s["f"], "g": g},
        {
            "qpsol": "daqp",
            "qpsol_options": {"error_on_fail": False, "daqp": daqp},
            "tol_pr": SQP_TOL_PR,
            "tol_du": SQP_TOL_DU,
            "max_iter": SQP_MAX_ITER,
            "error_on_fail": False,
            "print_header": False,
            "print_iteration": False,
            "print_status": False,
            "print_time": False,
        },
    )
    phase1 = ca.qpsol(
        "flatmpc_casadi_phase1",
        "daqp",
        {"x": z, "p": p, "f": s["Lz2"], "g": lin},
        {"error_on_fail": False, "daqp": daqp | {"eps_prox": PHASE1_PROX}},
    )
    lam = ca.SX.sym("lam_g", g.shape[0])
    grad = ca.gradient(s["f"], z)
    scale = ca.fmax(1.0, ca.mmax(ca.fabs(grad)))
    stationarity = ca.mmax(ca.fabs(grad + ca.jtimes(g, z, lam, True))) / scale
    primal = ca.fmax(ca.fmax(0.0, ca.mmax(lin)), ca.sqrt(s["Lz2"]) - ca.sqrt(s["eps_f"]))
    complementarity = ca.mmax(ca.fabs(lam * ca.vertcat(lin, s["ell"] / s["eps_f"]))) / scale
    dual_infeasibility = ca.fmax(0.0, -ca.mmin(lam))
    check = ca.Function(
        "flatmpc_casadi_check",
        [z, lam, p],
        [ca.vertcat(primal, ca.fmax(stationarity, dual_infeasibility), complementarity, s["f"])],
        ["z", "lam_g", "p"],
        ["residuals"],
    )
    # phase 1: f(z) + lam' (A z - b) <= min over the polytope whenever grad + A' lam = 0, lam >= 0
    lam1 = ca.SX.sym("lam_lin", lin.shape[0])
    grad1 = ca.gradient(s["Lz2"], z)
    scale1 = ca.fmax(1.0, ca.mmax(ca.fabs(grad1)))
    phase1_check = ca.Function(
        "flatmpc_casadi_phase1_check",
        [z, lam1, p],
        [
            ca.vertcat(
                s["Lz2"] + ca.dot(lam1, lin) - s["eps_f"],
                ca.mmax(ca.fabs(grad1 + ca.jtimes(lin, z, lam1, True))) / scale1,
                ca.fmax(ca.fmax(0.0, ca.mmax(lin)), -ca.mmin(lam1)),
            )
        ],
        ["z", "lam_lin", "p"],
        ["certificate"],
    )
    plan = ca.Function("flatmpc_problem_plan", [z], [s["plan"]], ["z"], ["plan"])
    return [nlp, phase1, check, phase1_check, plan]


def _limits_from_wrapper(code: str) -> str:
    """The generated C with the SQP's and DAQP's iteration limits read from the wrapper's
    ``flatmpc_casadi_sqp_max_iter`` and ``flatmpc_casadi_qp_iter_limit`` (set per solve from the
    budget); :class:`CodegenError` if CasADi's code no longer has the expected form."""
    for pattern, replacement, count in LIMIT_PATCHES:
        if code.count(pattern) != count:
            raise CodegenError(
                f"CasADi's generated solver has {code.count(pattern)} x {pattern!r}, expected {count}: "
                "this casadi version generates another SQP loop"
            )
        code = code.replace(pattern, replacement)
    return "extern int flatmpc_casadi_sqp_max_iter, flatmpc_casadi_qp_iter_limit;\n" + code


def _arena_bytes(n: int, m: int) -> int:
    """Twice DAQP's allocations for ``n`` variables and ``m`` constraints (bounds included):
    ``M`` (n m), ``Rinv`` (n (n+1)/2), the LDL factor ((n+3)(n+4)/2), vectors of length n and m;
    each allocation rounded up to 16 bytes (at most 32 of them)."""
    reals = n * m + n * (n + 1) // 2 + (n + 3) * (n + 4) // 2 + 8 * (n + 2) + 4 * m
    return 2 * (8 * reals + 4 * m + 32 * 16)


def _dims_header(qp: CondensedQCQP, functions: list[ca.Function]) -> str:
    defines = {
        "FLATMPC_NZ": qp.n,
        "FLATMPC_NC": qp.m,
        "FLATMPC_NX": NX,
        "FLATMPC_NU": NU,
        "FLATMPC_HORIZON": qp.N,
        "FLATMPC_NV_ROWS": qp.m_p,  # the runtime right-hand side: V*'s, then the state box's
        "FLATMPC_PLAN_LEN": NX * (qp.N + 1),
        "FLATMPC_CASADI_NP": NX + qp.m_p + 1,
        "FLATMPC_CASADI_SZ_ARG": max(int(f.sz_arg()) for f in functions),
        "FLATMPC_CASADI_SZ_RES": max(int(f.sz_res()) for f in functions),
        "FLATMPC_CASADI_SZ_IW": max(1, *(int(f.sz_iw()) for f in functions)),
        "FLATMPC_CASADI_SZ_W": max(1, *(int(f.sz_w()) for f in functions)),
        "FLATMPC_CASADI_SQP_MAX_ITER": SQP_MAX_ITER,
        "FLATMPC_CASADI_QP_MAX_ITER": DAQP_MAX_ITER,
        "FLATMPC_CASADI_ARENA_BYTES": _arena_bytes(qp.n, qp.n + qp.m + 1),
    }
    lines = [f"#define {k} {v}" for k, v in defines.items()]
    lines.append(f'#define FLATMPC_FINGERPRINT "{fingerprint(qp)}"')
    return (
        "/* flatmpc_dims.h -- generated by flatmpc.casadi_codegen: dimensions of eqs. 22-23. */\n"
        "#ifndef FLATMPC_DIMS_H\n#define FLATMPC_DIMS_H\n\n"
        + "\n".join(lines)
        + "\n#define FLATMPC_CASADI_INT int\n#define FLATMPC_SOLVER_CASADI 1\n\n#endif /* FLATMPC_DIMS_H */\n"
    )


def generate(design: TubeDesign, qp: CondensedQCQP, out_dir: str | Path) -> Path:
    """Write CasADi's complete solver for ``design`` behind ``flatmpc_solver.h`` into ``out_dir``.

    ``qp`` (the condensed problem of the same design) names the problem: the library reports
    its :func:`~flatmpc.codegen.fingerprint`. Deterministic: same design, same files.
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    functions = _functions(design)
    write_atomic(out / DIMS_HEADER, _dims_header(qp, functions))
    write_atomic(out / STATUS_HEADER, status_header(qp.n, NX * (qp.N + 1), solver="casadi"))
    cg = ca.CodeGenerator(GENERATED, {"with_header": True, "casadi_int": "int"})
    for f in functions:
        cg.add(f)
    cg.generate(f"{out}/")
    write_atomic(out / GENERATED, _limits_from_wrapper((out / GENERATED).read_text()))
    core = resources.files("flatmpc") / "csrc"
    for name in (WRAPPER, API_SOURCE, *API_HEADERS):
        write_atomic(out / name, (core / name).read_text())
    log.info("generated CasADi's solver for n=%d, m=%d in %s", qp.n, qp.m, out)
    return out


def _casadi_dir() -> Path:
    return Path(ca.__file__).resolve().parent


def _daqp_on_arena(daqp: Path, out: Path) -> Path:
    """``out/libdaqp_flatmpc.a``: DAQP with its heap calls renamed to the wrapper's arena
    (``flatmpc_casadi_malloc`` ...), checked to call the heap no more."""
    copy = out / DAQP_LIB
    renames = [f"--redefine-sym={name}=flatmpc_casadi_{name}" for name in HEAP_SYMBOLS]
    subprocess.check_call(["objcopy", *renames, str(daqp), str(copy)])
    undefined = subprocess.run(["nm", "-u", str(copy)], capture_output=True, text=True, check=True).stdout
    left = sorted(set(undefined.split()) & set(HEAP_SYMBOLS))
    if left:
        raise CodegenError(f"DAQP in {copy} still calls {', '.join(left)}")
    return copy


def build(out_dir: str | Path, native: bool = False, cc: str = "gcc") -> BuildArtifacts:
    """Compile what :func:`generate` wrote into ``libflatmpc_solver.{a,so}`` (DAQP linked statically,
    its heap calls on the wrapper's static arena).

    The static library needs ``libdaqp_flatmpc.a`` of the same folder at link time as well.
    """
    out = Path(out_dir)
    if shutil.which(cc) is None:
        raise CodegenError(f"C compiler {cc!r} not found; install gcc to build the solver")
    daqp = _casadi_dir() / "libdaqpstat.a"
    include = _casadi_dir() / "include"
    if not (daqp.is_file() and (include / "daqp" / "api.h").is_file()):
        raise CodegenError(
            f"DAQP (libdaqpstat.a, include/daqp) not found in the casadi package at {daqp.parent}"
        )
    flags = [*CFLAGS, *(["-march=native"] if native else []), "-I", str(out), "-I", str(include)]
    objects = []
    try:
        daqp_arena = _daqp_on_arena(daqp, out)
        for src in (GENERATED, WRAPPER, API_SOURCE):
            obj = out / (Path(src).stem + ".o")
            subprocess.check_call([cc, *flags, "-c", str(out / src), "-o", str(obj)])
            objects.append(str(obj))
        static, shared = out / STATIC_LIB, out / SHARED_LIB
        static.unlink(missing_ok=True)
        subprocess.check_call(["ar", "rcs", str(static), *objects])
        with tempfile.NamedTemporaryFile(dir=out, suffix=".so", delete=False) as tmp:
            subprocess.check_call([cc, "-shared", "-o", tmp.name, *objects, str(daqp_arena), "-lm"])
        Path(tmp.name).replace(shared)
    except (OSError, subprocess.CalledProcessError) as exc:
        raise CodegenError(f"building CasADi's solver in {out} failed: {exc}") from exc
    log.info("built %s and %s", static, shared)
    return BuildArtifacts(static=static, shared=shared)
