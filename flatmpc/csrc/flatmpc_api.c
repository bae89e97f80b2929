/*
 * flatmpc_api.c -- the part of flatmpc_solver.h that every generated solver shares: the sizes,
 * dimensions and fingerprint for bindings, the budget, and flatmpc_solve itself (input checks
 * and the C-side timer) around the solver's own flatmpc_solve_checked (flatmpc_backend.h):
 * flatmpc_solver.c (our core) or flatmpc_casadi_solver.c (CasADi's generated solver).
 */
#ifndef FLATMPC_NO_TIMER
#define _POSIX_C_SOURCE 199309L /* clock_gettime for the C-side timer (sol->c_time_us) */
#include <time.h>
#endif
#include <math.h>
#include <string.h>

#include "flatmpc_backend.h"

size_t flatmpc_workspace_bytes(void) { return sizeof(flatmpc_workspace); }

size_t flatmpc_real_bytes(void) { return sizeof(flatmpc_real); }

size_t flatmpc_solution_bytes(void) { return sizeof(flatmpc_solution); }

const char *flatmpc_solver_kind(void) { return FLATMPC_SOLVER_KIND; }

const char *flatmpc_fingerprint(void) { return FLATMPC_FINGERPRINT; }

int flatmpc_dim(int which) {
    switch (which) {
        case FLATMPC_DIM_NZ: return FLATMPC_NZ;
        case FLATMPC_DIM_NC: return FLATMPC_NC;
        case FLATMPC_DIM_NX: return FLATMPC_NX;
        case FLATMPC_DIM_NU: return FLATMPC_NU;
        case FLATMPC_DIM_HORIZON: return FLATMPC_HORIZON;
        case FLATMPC_DIM_NV_ROWS: return FLATMPC_NV_ROWS;
        case FLATMPC_DIM_PLAN_LEN: return FLATMPC_PLAN_LEN;
        default: return -1;
    }
}

void flatmpc_set_budget(flatmpc_workspace *ws, int steps) { ws->budget = steps > 0 ? steps : 0; }

/* 1 if eps_f > 0 and every input is finite (the solvers' precondition) */
static int inputs_valid(const flatmpc_real *x_tilde, const flatmpc_real *vstar_rhs, flatmpc_real eps_f) {
    if (!(eps_f > FLATMPC_R(0.0)) || !isfinite(eps_f)) return 0;
    for (int i = 0; i < FLATMPC_NX; ++i)
        if (!isfinite(x_tilde[i])) return 0;
    for (int i = 0; i < FLATMPC_NV_ROWS; ++i)
        if (!isfinite(vstar_rhs[i])) return 0;
    return 1;
}

int flatmpc_solve(flatmpc_workspace *ws, const flatmpc_real *x_tilde, const flatmpc_real *vstar_rhs,
                  flatmpc_real eps_f, int warm, flatmpc_solution *sol) {
    memset(sol, 0, sizeof(*sol));
#ifndef FLATMPC_NO_TIMER
    struct timespec t0, t1;
    clock_gettime(CLOCK_MONOTONIC, &t0);
#endif
    sol->status = FLATMPC_NUMERICAL_FAILURE;
    if (inputs_valid(x_tilde, vstar_rhs, eps_f)) flatmpc_solve_checked(ws, x_tilde, vstar_rhs, eps_f, warm, sol);
#ifndef FLATMPC_NO_TIMER
    clock_gettime(CLOCK_MONOTONIC, &t1);
    sol->c_time_us = 1e6 * (double)(t1.tv_sec - t0.tv_sec) + 1e-3 * (double)(t1.tv_nsec - t0.tv_nsec);
#endif
    return sol->status;
}
