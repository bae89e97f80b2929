/*
 * flatmpc_solver.h -- stable C API of the generated nominal tube-MPC solver (eqs. 22-24).
 *
 * The condensed problem (states eliminated, z = [x*_0 (6), v*_0 (3), ..., v*_{N-1} (3)]):
 *
 *     min_z 0.5 z' H z   s.t.   A z <= b(x_tilde, vstar_rhs)     (eqs. 23b, 23c)
 *                               ||L z||^2 <= eps_f                 (terminal ellipsoid, eq. 12)
 *
 * solved exactly: the optimum is that of the QP with Hessian H + mu L'L for the multiplier
 * mu >= 0 of the ellipsoid, found by a search on mu over warm-started dual active-set QPs
 * (flatmpc_qp.h) with an exact rank-6 update of mu on a fixed active set. Every returned point is checked against the original
 * data (primal feasibility incl. the ellipsoid, stationarity, complementarity) before it is
 * reported optimal; INFEASIBLE comes from the search reaching the multiplier cap or, in a double
 * build, from a weak-duality certificate checked likewise (flatmpc_solver.c).
 *
 * Implemented by flatmpc_api.c (sizes, budget, input checks, timer: shared by both generated
 * solvers) over flatmpc_solver.c (this core) or flatmpc_casadi_solver.c (CasADi's solver).
 * Dimensions come from the generated flatmpc_dims.h. No function allocates memory; the
 * workspace is a plain struct owned by the caller (static storage is fine). Re-entrant: the
 * library has no mutable global state, so threads may solve at the same time, each with its
 * own workspace and solution (never share one workspace between concurrent calls).
 * Units: positions m, velocities m/s, inputs m/s^2 (the flat inputs v of eq. 19).
 */
#ifndef FLATMPC_SOLVER_H
#define FLATMPC_SOLVER_H

#include <stddef.h>

#include "flatmpc_dims.h"
#include "flatmpc_real.h"
#include "flatmpc_status.h"
#ifndef FLATMPC_SOLVER_CASADI
#include "flatmpc_qp.h"
#endif

#ifdef __cplusplus
extern "C" {
#endif

/* flatmpc_status and flatmpc_warm_start (FLATMPC_OPTIMAL..., FLATMPC_COLD, FLATMPC_WARM,
 * FLATMPC_WARM_SHIFTED) and FLATMPC_SOLUTION_BYTES are generated from flatmpc/status.py into
 * flatmpc_status.h: the Python enums are their only source. */

/* Indices for flatmpc_dim(). */
typedef enum {
    FLATMPC_DIM_NZ = 0,        /* decision variables n = 6 + 3 N        */
    FLATMPC_DIM_NC = 1,        /* linear constraint rows m              */
    FLATMPC_DIM_NX = 2,        /* state size (6)                        */
    FLATMPC_DIM_NU = 3,        /* input size (3)                        */
    FLATMPC_DIM_HORIZON = 4,   /* prediction horizon N                  */
    FLATMPC_DIM_NV_ROWS = 5,   /* len vstar_rhs: V* rows of a stage,    */
                               /* then the state box's rows per stage   */
    FLATMPC_DIM_PLAN_LEN = 6   /* 6 (N + 1): nominal state plan         */
} flatmpc_dim_index;

typedef struct {
    flatmpc_real x0[FLATMPC_NX];          /* x*_0, nominal initial state (6,)                   */
    flatmpc_real v0[FLATMPC_NU];          /* v*_0, first nominal input (3,), m/s^2              */
    flatmpc_real z[FLATMPC_NZ];           /* full decision vector (n,)                          */
    flatmpc_real plan[FLATMPC_PLAN_LEN];  /* x*_0..x*_N stacked, (6 (N + 1),)                   */
    int status;                     /* flatmpc_status                                     */
    int iterations;                 /* active-set steps summed over all QP solves         */
    int qp_solves;                  /* QPs solved in the search on mu                     */
    flatmpc_real mu;                      /* ellipsoid multiplier: Hessian H + mu L'L           */
    flatmpc_real objective;               /* 0.5 z' H z (eq. 22)                                */
    flatmpc_real primal_residual;         /* max violation: A z <= b (unit rows, distance), ||L z|| -   */
                                    /* sqrt(eps_f) for the ellipsoid                          */
    flatmpc_real dual_residual;           /* relative ||H z + A' lambda + mu L'L z||_inf        */
    double c_time_us;               /* wall time of this flatmpc_solve inside C, us       */
                                    /* (CLOCK_MONOTONIC; 0 when built with FLATMPC_NO_TIMER) */
} flatmpc_solution;

/* the layout the Python binding (flatmpc.codegen.solution_struct) was generated with */
typedef char flatmpc_solution_size_check[sizeof(flatmpc_solution) == FLATMPC_SOLUTION_BYTES ? 1 : -1];

/* the pre-check of infeasibility (flatmpc_solver.c): double builds with certificates, unless
 * -DFLATMPC_NO_CERTIFICATE or -DFLATMPC_NO_PRECHECK */
#if !defined(FLATMPC_SOLVER_CASADI) && !defined(FLATMPC_SINGLE) && !defined(FLATMPC_NO_CERTIFICATE) && \
    !defined(FLATMPC_NO_PRECHECK) && defined(FLATMPC_N_CERTS) && FLATMPC_N_CERTS > 0
#define FLATMPC_PRECHECK
#endif

#ifdef FLATMPC_SOLVER_CASADI
/* the workspace of `flatmpc codegen --solver casadi` (flatmpc_casadi_solver.c): the arguments and
 * results of the CasADi-generated functions; their own memory is static inside the generated code */
typedef struct {
    double p[FLATMPC_CASADI_NP];             /* [x_tilde, vstar_rhs, eps_f]                 */
    double guess[FLATMPC_NZ];                /* initial point of the SQP                    */
    double lam_guess[FLATMPC_NC + 1];        /* initial multipliers of the SQP              */
    double lbz[FLATMPC_NZ], ubz[FLATMPC_NZ]; /* -inf, +inf: z is free                       */
    double lbg[FLATMPC_NC + 1], ubg[FLATMPC_NC + 1]; /* -inf, 0: A z <= b, ellipsoid        */
    double z[FLATMPC_NZ];                    /* SQP solution and phase-1 point              */
    double lam_z[FLATMPC_NZ];
    double lam_g[FLATMPC_NC + 1];            /* multipliers of the linear rows, ellipsoid   */
    double g[FLATMPC_NC + 1];
    double f;
    double check[4];                         /* flatmpc_casadi_check / phase-1 certificate  */
    double warm_z[FLATMPC_NZ];               /* last optimal z and its plan (warm start)    */
    double warm_plan[FLATMPC_PLAN_LEN];
    double warm_lam[FLATMPC_NC + 1];
    int has_warm;
    const double *arg[FLATMPC_CASADI_SZ_ARG];
    double *res[FLATMPC_CASADI_SZ_RES];
    FLATMPC_CASADI_INT iw[FLATMPC_CASADI_SZ_IW];
    double w[FLATMPC_CASADI_SZ_W];
    int budget;                              /* steps per solve, 0 = none (limits below)    */
} flatmpc_workspace;
#else
typedef struct {
    flatmpc_qp qp;                          /* active-set state of the inner QP            */
    flatmpc_real b[FLATMPC_NC];                   /* constraint right-hand side for this solve   */
    flatmpc_real objective_bound;                 /* U >= 0.5 z'Hz on the polytope (double only) */
    flatmpc_real Lz[FLATMPC_NX];                  /* L z (6,)                                    */
    flatmpc_real g[FLATMPC_NZ];                   /* L' L z (n,)                                 */
    flatmpc_real M[FLATMPC_NX * FLATMPC_NZ];      /* J2 J2' L' (n, 6) by columns: z's sensitivity  */
    flatmpc_real Mu[FLATMPC_NX * FLATMPC_NZ];     /* R^{-1} J1' L' (q, 6) by columns: u's          */
    int search_active[FLATMPC_NZ];          /* active set carried between QPs of a search  */
    int n_search_active;
    int warm_active[FLATMPC_NZ];            /* active set of the last optimal solve        */
    int n_warm_active;
    flatmpc_real warm_mu;                         /* mu of the last optimal solve                */
    int has_warm;
    int budget;                             /* active-set steps per solve, 0 = no budget   */
    int spent;                              /* steps charged so far in this solve          */
    flatmpc_real casadi_w[FLATMPC_CASADI_SZ_W];   /* work of the CasADi-generated evaluations    */
    FLATMPC_CASADI_INT casadi_iw[FLATMPC_CASADI_SZ_IW];
#ifdef FLATMPC_PRECHECK
    flatmpc_real cert_h[FLATMPC_N_CERTS];         /* pre-check: the certificates' terms without x~ */
    flatmpc_real cert_rhs[FLATMPC_NV_ROWS];       /*   for this vstar_rhs and eps_f (cert_valid)  */
    flatmpc_real cert_eps;
    int cert_valid;
#endif
} flatmpc_workspace;
#endif


/* Prepare a workspace (clears the warm start; our core also fills the pre-check's cache for the
 * nominal vstar_rhs and eps_f). Not part of the solve path. */
void flatmpc_init(flatmpc_workspace *ws);

/* Steps charged per QP solve beyond its active-set iterations (-DFLATMPC_QP_SOLVE_COST=...;
 * measured in flatmpc_solver.c). */
#ifndef FLATMPC_QP_SOLVE_COST
#define FLATMPC_QP_SOLVE_COST 24
#endif

/* Budget of every following solve, in active-set steps, each QP solve charged as
 * FLATMPC_QP_SOLVE_COST steps; a solve that would exceed it stops with FLATMPC_ITERATION_LIMIT.
 * 0 (the default after flatmpc_init) means no budget. CasADi's solver: each SQP iteration is
 * one DAQP solve, charged likewise with DAQP's iterations (flatmpc_casadi_solver.c). */
void flatmpc_set_budget(flatmpc_workspace *ws, int steps);

/* Solve eqs. 22-23 for the measured error x_tilde (6,) and the runtime right-hand side
 * vstar_rhs (FLATMPC_NV_ROWS,): that of V* (eq. 23c), then, for a design with a state box, that
 * of each stage's box rows (flatmpc.mpc.CondensedQCQP.parameter); terminal level eps_f > 0. warm (flatmpc_warm_start) chooses
 * the start; without a previous optimal solve every start is cold. Returns sol->status. */
int flatmpc_solve(flatmpc_workspace *ws, const flatmpc_real *x_tilde, const flatmpc_real *vstar_rhs,
                  flatmpc_real eps_f, int warm, flatmpc_solution *sol);

/* sizeof(flatmpc_workspace), for bindings that allocate it themselves. */
size_t flatmpc_workspace_bytes(void);

/* sizeof(flatmpc_real): 8 (double) or 4 (float, -DFLATMPC_SINGLE), for bindings. */
size_t flatmpc_real_bytes(void);

/* sizeof(flatmpc_solution): bindings check it against their own layout at load. */
size_t flatmpc_solution_bytes(void);

/* "flatmpc" (this core) or "casadi" (the solver CasADi generates behind the same API). */
const char *flatmpc_solver_kind(void);

/* Problem dimensions (flatmpc_dim_index), for bindings. Returns -1 for an unknown index. */
int flatmpc_dim(int which);

/* SHA-256 (hex) of the problem data this library was generated for (flatmpc.codegen). */
const char *flatmpc_fingerprint(void);

#ifdef __cplusplus
}
#endif

#endif /* FLATMPC_SOLVER_H */
