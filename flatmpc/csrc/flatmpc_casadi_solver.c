/*
 * flatmpc_casadi_solver.c -- flatmpc_solver.h implemented by the functions CasADi generates
 * (flatmpc.casadi_codegen): sqpmethod over DAQP for eqs. 22-23, a phase-1 QP for infeasibility,
 * and CasADi's own check of the returned point. This file only moves arrays between them;
 * the rest of the API (sizes, budget, input checks, timer) is flatmpc_api.c's.
 *
 * Status: OPTIMAL when flatmpc_casadi_check finds the SQP point primal feasible (incl. the
 * ellipsoid), stationary, dual feasible and complementary (tolerances below); otherwise
 * INFEASIBLE when phase 1 certifies min ||L z||^2 over the linear constraints > eps_f
 * (weak duality: f(z) + lam' (A z - b) bounds it from below), else NUMERICAL_FAILURE.
 * Warm start: the last optimal point (shifted one stage for FLATMPC_WARM_SHIFTED) and its
 * multipliers start the SQP. Not re-entrant: CasADi keeps its memory in static storage
 * (one solve at a time per process; the Python binding serialises them).
 *
 * Budget: the SQP's and DAQP's iteration limits are variables of this file (casadi_codegen
 * rewrites the generated literals into them). With a budget B each SQP iteration, one DAQP
 * solve, is charged FLATMPC_QP_SOLVE_COST steps plus DAQP's iterations: the SQP stops after
 * k = min(FLATMPC_CASADI_SQP_MAX_ITER, B / (FLATMPC_QP_SOLVE_COST + 1)) iterations and each QP
 * after B / k - FLATMPC_QP_SOLVE_COST, so a solve spends at most k (COST + B / k - COST) <= B;
 * a point that then fails the check is FLATMPC_ITERATION_LIMIT (phase 1 runs only when the
 * budget pays for the SQP at its generated limits and one more QP).
 * Heap: DAQP's malloc/calloc/realloc/free are renamed (casadi_codegen.build, objcopy) to the
 * static arena below, emptied whenever DAQP has freed everything (after each QP): no heap.
 */
#include <math.h>
#include <string.h>

#include "flatmpc_backend.h"
#include "flatmpc_casadi.h"

#define NZ FLATMPC_NZ
#define NG (FLATMPC_NC + 1)
#define NX FLATMPC_NX
#define NU FLATMPC_NU
#define CHECK_TOL 1e-8          /* primal, relative dual and complementarity residuals       */
#define PHASE1_STAT_TOL 1e-5    /* relative stationarity of the phase-1 certificate          */
#define PHASE1_MARGIN 1e-6      /* infeasible: lower bound > eps_f (1 + margin)              */

int flatmpc_casadi_sqp_max_iter = FLATMPC_CASADI_SQP_MAX_ITER;   /* read by the generated SQP */
int flatmpc_casadi_qp_iter_limit = FLATMPC_CASADI_QP_MAX_ITER;   /* read by its DAQP settings */

/* DAQP's heap: a bump allocator over static storage, reset when no block is live. An
 * exhausted arena returns NULL, which DAQP's setup reports as a failed QP (never the heap). */
static union {
    unsigned char bytes[FLATMPC_CASADI_ARENA_BYTES];
    double align;
} arena;
static size_t arena_used, arena_live;

void *flatmpc_casadi_malloc(size_t size) {
    const size_t rounded = (size + 15u) & ~(size_t)15u;
    if (rounded < size || rounded > sizeof(arena.bytes) - arena_used) return NULL;
    void *block = arena.bytes + arena_used;
    arena_used += rounded;
    arena_live += 1;
    return block;
}

void *flatmpc_casadi_calloc(size_t count, size_t size) {
    if (size != 0 && count > (size_t)-1 / size) return NULL;
    void *block = flatmpc_casadi_malloc(count * size);
    if (block != NULL) memset(block, 0, count * size);
    return block;
}

void flatmpc_casadi_free(void *block) {
    if (block != NULL && arena_live > 0 && --arena_live == 0) arena_used = 0;
}

void *flatmpc_casadi_realloc(void *block, size_t size) { /* DAQP does not call it today */
    if (block != NULL) return NULL;
    return flatmpc_casadi_malloc(size);
}

/* The SQP's and DAQP's limits for this solve (see the file comment). Returns 0 if the budget
 * cannot pay for one QP, 2 if it pays for the SQP only, 1 if also for phase 1 (the SQP at its
 * generated limits and one more QP). */
static int apply_budget(const flatmpc_workspace *ws) {
    flatmpc_casadi_sqp_max_iter = FLATMPC_CASADI_SQP_MAX_ITER;
    flatmpc_casadi_qp_iter_limit = FLATMPC_CASADI_QP_MAX_ITER;
    const long full = (FLATMPC_CASADI_SQP_MAX_ITER + 1L) * (FLATMPC_QP_SOLVE_COST + FLATMPC_CASADI_QP_MAX_ITER);
    if (ws->budget == 0 || ws->budget >= full) return 1;
    int k = ws->budget / (FLATMPC_QP_SOLVE_COST + 1);
    if (k == 0) return 0;
    if (k > FLATMPC_CASADI_SQP_MAX_ITER) k = FLATMPC_CASADI_SQP_MAX_ITER;
    const int per_qp = ws->budget / k - FLATMPC_QP_SOLVE_COST;
    flatmpc_casadi_sqp_max_iter = k;
    if (per_qp < flatmpc_casadi_qp_iter_limit) flatmpc_casadi_qp_iter_limit = per_qp;
    return 2;
}

void flatmpc_init(flatmpc_workspace *ws) {
    memset(ws, 0, sizeof(*ws));
    for (int i = 0; i < NZ; ++i) {
        ws->lbz[i] = -INFINITY;
        ws->ubz[i] = INFINITY;
    }
    for (int i = 0; i < NG; ++i) ws->lbg[i] = -INFINITY; /* ubg = 0 */
}

/* f(arg) -> res with one checked-out memory slot of the generated function */
#define CALL(fn, ws) call(fn##_checkout, fn##_release, fn, ws)
typedef int (*casadi_fn)(const double **, double **, FLATMPC_CASADI_INT *, double *, int);
static int call(int (*checkout)(void), void (*release)(int), casadi_fn fn, flatmpc_workspace *ws) {
    const int mem = checkout();
    if (mem < 0) return 1;
    const int flag = fn(ws->arg, ws->res, ws->iw, ws->w, mem);
    release(mem);
    return flag;
}

/* phase 1: 1 if min ||L z||^2 over the linear constraints is certified above eps_f */
static int certified_infeasible(flatmpc_workspace *ws) {
    double lam_lin[FLATMPC_NC], lbg[FLATMPC_NC], ubg[FLATMPC_NC], lam_z[NZ];
    for (int i = 0; i < FLATMPC_NC; ++i) lbg[i] = -INFINITY, ubg[i] = 0.0;
    memset(ws->arg, 0, sizeof(ws->arg));
    memset(ws->res, 0, sizeof(ws->res));
    /* qpsol (symbolic form) has the inputs and outputs of nlpsol, see solve() */
    ws->arg[1] = ws->p;
    ws->arg[2] = ws->lbz;
    ws->arg[3] = ws->ubz;
    ws->arg[4] = lbg;
    ws->arg[5] = ubg;
    ws->res[0] = ws->z;
    ws->res[4] = lam_lin;
    ws->res[3] = lam_z;
    if (CALL(flatmpc_casadi_phase1, ws)) return 0;
    ws->arg[0] = ws->z;
    ws->arg[1] = lam_lin;
    ws->arg[2] = ws->p;
    ws->res[0] = ws->check;
    if (CALL(flatmpc_casadi_phase1_check, ws)) return 0;
    const double eps_f = ws->p[FLATMPC_CASADI_NP - 1];
    return ws->check[0] > PHASE1_MARGIN * eps_f && ws->check[1] <= PHASE1_STAT_TOL &&
           ws->check[2] <= CHECK_TOL;
}

void flatmpc_solve_checked(flatmpc_workspace *ws, const double *x_tilde, const double *vstar_rhs,
                           double eps_f, int warm, flatmpc_solution *sol) {
    const int limits = apply_budget(ws);
    if (limits == 0) {
        sol->status = FLATMPC_ITERATION_LIMIT;
        return;
    }
    memcpy(ws->p, x_tilde, sizeof(double) * NX);
    memcpy(ws->p + NX, vstar_rhs, sizeof(double) * FLATMPC_NV_ROWS);
    ws->p[FLATMPC_CASADI_NP - 1] = eps_f;

    memset(ws->guess, 0, sizeof(ws->guess));
    memset(ws->lam_guess, 0, sizeof(ws->lam_guess));
    if (warm != FLATMPC_COLD && ws->has_warm) {
        if (warm == FLATMPC_WARM_SHIFTED) { /* [x*_1, v*_1..v*_{N-1}, 0] */
            memcpy(ws->guess, ws->warm_plan + NX, sizeof(double) * NX);
            memcpy(ws->guess + NX, ws->warm_z + NX + NU, sizeof(double) * (NZ - NX - NU));
        } else {
            memcpy(ws->guess, ws->warm_z, sizeof(ws->guess));
            memcpy(ws->lam_guess, ws->warm_lam, sizeof(ws->lam_guess));
        }
    }
    /* nlpsol inputs x0, p, lbx, ubx, lbg, ubg, lam_x0, lam_g0; outputs x, f, g, lam_x, lam_g, lam_p */
    memset(ws->arg, 0, sizeof(ws->arg));
    memset(ws->res, 0, sizeof(ws->res));
    ws->arg[0] = ws->guess;
    ws->arg[1] = ws->p;
    ws->arg[2] = ws->lbz;
    ws->arg[3] = ws->ubz;
    ws->arg[4] = ws->lbg;
    ws->arg[5] = ws->ubg;
    ws->arg[6] = 0;
    ws->arg[7] = ws->lam_guess;
    ws->res[0] = ws->z;
    ws->res[1] = &ws->f;
    ws->res[2] = ws->g;
    ws->res[3] = ws->lam_z;
    ws->res[4] = ws->lam_g;
    const int flag = CALL(flatmpc_casadi_nlp, ws);

    memset(ws->arg, 0, sizeof(ws->arg));
    memset(ws->res, 0, sizeof(ws->res));
    ws->arg[0] = ws->z;
    ws->arg[1] = ws->lam_g;
    ws->arg[2] = ws->p;
    ws->res[0] = ws->check;
    if (flag == 0 && CALL(flatmpc_casadi_check, ws) == 0) {
        sol->primal_residual = ws->check[0];
        sol->dual_residual = ws->check[1];
        sol->objective = ws->check[3];
        sol->mu = 2.0 * ws->lam_g[NG - 1]; /* Hessian H + mu L'L, as in our core */
        if (ws->check[0] <= CHECK_TOL && ws->check[1] <= CHECK_TOL && ws->check[2] <= CHECK_TOL &&
            isfinite(ws->check[3]))
            sol->status = FLATMPC_OPTIMAL;
    }
    if (sol->status != FLATMPC_OPTIMAL) {
        ws->has_warm = 0;
        if (limits == 2) sol->status = FLATMPC_ITERATION_LIMIT; /* no phase 1 beyond the budget */
        else if (certified_infeasible(ws)) sol->status = FLATMPC_INFEASIBLE;
        return;
    }
    memcpy(sol->z, ws->z, sizeof(sol->z));
    memcpy(sol->x0, ws->z, sizeof(sol->x0));
    memcpy(sol->v0, ws->z + NX, sizeof(sol->v0));
    memset(ws->arg, 0, sizeof(ws->arg));
    memset(ws->res, 0, sizeof(ws->res));
    ws->arg[0] = sol->z;
    ws->res[0] = sol->plan;
    if (CALL(flatmpc_problem_plan, ws) != 0) {
        sol->status = FLATMPC_NUMERICAL_FAILURE;
        return;
    }
    memcpy(ws->warm_z, ws->z, sizeof(ws->warm_z));
    memcpy(ws->warm_plan, sol->plan, sizeof(ws->warm_plan));
    memcpy(ws->warm_lam, ws->lam_g, sizeof(ws->warm_lam));
    ws->has_warm = 1;
}
