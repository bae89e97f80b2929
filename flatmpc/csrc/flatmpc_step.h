/*
 * flatmpc_step.h -- Algorithm 1 of the paper in C: one control step of the tube MPC around the
 * generated solver (flatmpc_solver.h), for onboard use (the Crazyflie app in embedded/).
 *
 * Each step, for the state x (6,) = [x, vx, y, vy, z, vz] (m, m/s), the reference sample
 * x_ref (6,), v_ref (3,) (m/s^2) and the yaw psi (rad):
 *     x~ = x - x_ref                                                 (Algorithm 1, line 2)
 *     (x~*, v~*) from eqs. 22-23 (flatmpc_solve, receding-horizon warm start), or INFEASIBLE
 *        at once when x~ lies outside a generated outer bound of the feasible set (C x~ <= h)
 *     v~ = v~*_0 + K (x~ - x~*_0)                                    (tube law, eq. 24)
 *        or, when the solve is not OPTIMAL (infeasible, budget hit, numerical failure), the
 *        fallback v~ = lambda K x~ with the largest lambda in [0, 1] keeping v~ in
 *        V~ = V_c^in (-) V_c^ref (eq. 21b), as flatmpc.controller.TubeController
 *     recovery law (not in the paper, as TubeController): when x~ has left the tube the last
 *        step predicted, x~ - x~*_{1|k-1} outside rho Z (rho = [tuning] recovery_level, 0: off;
 *        impossible for w in W), v = v_ref + K x~ saturated into the full V_c^in, height first,
 *        replaces both laws until x~ is back in Z (cmd->recovery = 1, no nominal plan)
 *     u = (T, phi, theta) = phi_psi(v)                               (eq. 4)
 * The design's K, V~, V* and eps_f come from the generated flatmpc_step_data.h
 * (flatmpc.onboard). No allocation; the controller is a plain struct owned by the caller.
 */
#ifndef FLATMPC_STEP_H
#define FLATMPC_STEP_H

#include "flatmpc_solver.h"

#ifdef __cplusplus
extern "C" {
#endif

typedef struct {
    flatmpc_real T;                      /* collective thrust, m/s^2 (eq. 3)                */
    flatmpc_real phi;                    /* roll, rad                                       */
    flatmpc_real theta;                  /* pitch, rad                                      */
    flatmpc_real v[FLATMPC_NU];          /* v_ref + v~ fed to phi_psi, m/s^2                */
    flatmpc_real x_nominal[FLATMPC_NX];  /* x~*_0 (NaN on a fallback)                       */
    flatmpc_real v_nominal[FLATMPC_NU];  /* v~*_0 (NaN on a fallback)                       */
    int status;                          /* flatmpc_status of the solve                     */
    int fallback;                        /* 1 when the fallback law produced the command    */
    int iterations;                      /* active-set steps of the solve                   */
    int recovery;                        /* 1 when the recovery law produced the command    */
} flatmpc_command;

typedef struct {
    flatmpc_workspace ws;   /* the solver's workspace (warm start between steps) */
    flatmpc_solution sol;   /* the last solve                                   */
    int recovering;         /* the recovery law is acting                       */
    int has_tube;           /* the last step had a plan: tube_center is its tube */
    flatmpc_real tube_center[FLATMPC_NX]; /* x~*_{1|k-1} = A_d x~*_{k-1} + B_d v~*_{k-1} */
} flatmpc_controller;

/* Prepare a controller: no warm start, no previous tube, not recovering, the budget FLATMPC_STEP_BUDGET (flatmpc_step.c; change
 * it afterwards with flatmpc_set_budget(&c->ws, steps)). */
void flatmpc_controller_init(flatmpc_controller *c);

/* One step of Algorithm 1 (see the file comment). Returns cmd->status, or -1 if v_ref + v~
 * leaves the domain of phi_psi (v3 <= -g, or not finite; cannot happen for a finite state, as
 * v stays in V_c^in); the command is then T = phi = theta = 0. */
int flatmpc_controller_step(flatmpc_controller *c, const flatmpc_real *x, const flatmpc_real *x_ref,
                            const flatmpc_real *v_ref, flatmpc_real psi, flatmpc_command *cmd);

/* sizeof(flatmpc_controller), for bindings. */
size_t flatmpc_controller_bytes(void);

/* The design's content hash (flatmpc.synthesis.TubeDesign.content_hash) and sampling time, s. */
const char *flatmpc_step_design(void);
double flatmpc_step_ts(void);

#ifdef __cplusplus
}
#endif

#endif /* FLATMPC_STEP_H */
