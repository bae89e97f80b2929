/*
 * flatmpc_backend.h -- what a generated solver implements beneath the shared API glue of
 * flatmpc_api.c (not part of the public flatmpc_solver.h).
 */
#ifndef FLATMPC_BACKEND_H
#define FLATMPC_BACKEND_H

#include "flatmpc_solver.h"

/* flatmpc_solve after its input checks (eps_f > 0 and finite, x_tilde and vstar_rhs finite),
 * on a zeroed sol whose status is FLATMPC_NUMERICAL_FAILURE: solve and set sol->status. */
void flatmpc_solve_checked(flatmpc_workspace *ws, const flatmpc_real *x_tilde,
                           const flatmpc_real *vstar_rhs, flatmpc_real eps_f, int warm,
                           flatmpc_solution *sol);

#endif /* FLATMPC_BACKEND_H */
