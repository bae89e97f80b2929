/*
 * flatmpc_step.c -- Algorithm 1 around the generated solver, see flatmpc_step.h. C99, libm only.
 */
#include "flatmpc_step.h"

#include <string.h>

#include "flatmpc_step_data.h"

#define NX FLATMPC_NX
#define NU FLATMPC_NU

/* Budget of a step in active-set steps (flatmpc_set_budget); override with -D. 0: none. */
#ifndef FLATMPC_STEP_BUDGET
#define FLATMPC_STEP_BUDGET 0
#endif
/* rows of V~ whose K x~ component is below this count as not limiting lambda (as controller.py) */
#define FALLBACK_ROW_TOL FLATMPC_R(1e-12)
/* tolerance of the one-step tube check of the recovery trigger (flatmpc.tube.TUBE_TOL in double;
 * in float the rounding of x~ - x~*_{1|k-1}, |x~| <= 10, with a margin) */
#ifdef FLATMPC_SINGLE
#define TUBE_TOL FLATMPC_R(1e-5)
#else
#define TUBE_TOL FLATMPC_R(FLATMPC_STEP_TUBE_TOL)
#endif
/* c' x~ must exceed the outer bound h by this (m, m/s) before the step calls x~ infeasible
 * without a solve: the rounding of c' x~ (|x~| <= 10) with a wide margin, per precision */
#ifdef FLATMPC_SINGLE
#define OUTER_MARGIN FLATMPC_R(1e-4)
#else
#define OUTER_MARGIN FLATMPC_R(1e-9)
#endif

void flatmpc_controller_init(flatmpc_controller *c) {
    memset(c, 0, sizeof(*c));
    flatmpc_init(&c->ws);
    flatmpc_set_budget(&c->ws, FLATMPC_STEP_BUDGET);
}

size_t flatmpc_controller_bytes(void) { return sizeof(flatmpc_controller); }

const char *flatmpc_step_design(void) { return FLATMPC_STEP_DESIGN; }

double flatmpc_step_ts(void) { return FLATMPC_STEP_TS; }

/* 1 if c_i' x~ > h_i + margin for a row of the outer bound: no nominal plan exists (eq. 23 is
 * infeasible), known without a solve; the far states after a disturbance end here in a few
 * hundred instructions instead of a search on mu up to its cap or the budget. */
static int outside_feasible_set(const flatmpc_real *x_tilde) {
    for (int r = 0; r < FLATMPC_STEP_OUTER_ROWS; ++r) {
        const flatmpc_real *c = flatmpc_step_outer_C + r * NX;
        flatmpc_real s = FLATMPC_R(0.0);
        for (int j = 0; j < NX; ++j) s += c[j] * x_tilde[j];
        if (s > flatmpc_step_outer_h[r] + OUTER_MARGIN) return 1;
    }
    return 0;
}

/* K e (3,) for e (6,) */
static void gain(const flatmpc_real *e, flatmpc_real *out) {
    for (int i = 0; i < NU; ++i) {
        flatmpc_real s = FLATMPC_R(0.0);
        for (int j = 0; j < NX; ++j) s += flatmpc_step_K[i * NX + j] * e[j];
        out[i] = s;
    }
}

/* The largest lambda in [0, 1] with p + lambda d in {v : A v <= b} (rows of A (rows, 3)), p inside:
 * min(1, min over rows with a_i = A_i d > tol of (b_i - A_i p) / a_i), clipped at 0; as
 * controller.largest_step, the one law of the fallback and the recovery. */
static flatmpc_real largest_step(const flatmpc_real *p, const flatmpc_real *d, const flatmpc_real *A,
                                 const flatmpc_real *b, int rows) {
    flatmpc_real lam = FLATMPC_R(1.0);
    for (int r = 0; r < rows; ++r) {
        const flatmpc_real *a = A + r * NU;
        const flatmpc_real ar = a[0] * d[0] + a[1] * d[1] + a[2] * d[2];
        if (!(ar > FALLBACK_ROW_TOL)) continue;
        const flatmpc_real room = b[r] - (a[0] * p[0] + a[1] * p[1] + a[2] * p[2]);
        if (room / ar < lam) lam = room / ar;
    }
    return lam < FLATMPC_R(0.0) ? FLATMPC_R(0.0) : lam;
}

/* The fallback: lambda K x~ with the largest lambda in [0, 1] keeping it in V~ (eq. 21b). */
static void fallback(const flatmpc_real *x_tilde, flatmpc_real *v_tilde) {
    static const flatmpc_real origin[NU] = {FLATMPC_R(0.0), FLATMPC_R(0.0), FLATMPC_R(0.0)};
    flatmpc_real v[NU];
    gain(x_tilde, v);
    const flatmpc_real lam = largest_step(origin, v, flatmpc_step_Vt_A, flatmpc_step_Vt_b, FLATMPC_STEP_VT_ROWS);
    for (int i = 0; i < NU; ++i) v_tilde[i] = lam * v[i];
}

/* The recovery law: v = v_ref + K x~ saturated into the full V_c^in, height first
 * (controller.saturate_into): the vertical part by the largest step from v_ref, then the
 * horizontal part by the largest step from there. v_ref lies in V_c^ref, inside V_c^in. */
static void recovery(const flatmpc_real *x_tilde, const flatmpc_real *v_ref, flatmpc_real *v) {
    flatmpc_real k_x[NU];
    gain(x_tilde, k_x);
    const flatmpc_real vertical[NU] = {FLATMPC_R(0.0), FLATMPC_R(0.0), k_x[2]};
    const flatmpc_real lam_z = largest_step(v_ref, vertical, flatmpc_step_Vin_A, flatmpc_step_Vin_b,
                                            FLATMPC_STEP_VIN_ROWS);
    for (int i = 0; i < NU; ++i) v[i] = v_ref[i] + lam_z * vertical[i];
    const flatmpc_real horizontal[NU] = {k_x[0], k_x[1], FLATMPC_R(0.0)};
    const flatmpc_real lam_h = largest_step(v, horizontal, flatmpc_step_Vin_A, flatmpc_step_Vin_b,
                                            FLATMPC_STEP_VIN_ROWS);
    for (int i = 0; i < NU; ++i) v[i] += lam_h * horizontal[i];
}

/* 1 if e (6,) is in scale Z (+ tol on each unit row): Z_A e <= scale Z_b + tol, axis by axis */
static int in_scaled_z(const flatmpc_real *e, flatmpc_real scale, flatmpc_real tol) {
    for (int axis = 0; axis < 3; ++axis) {
        for (int r = flatmpc_step_Z_start[axis]; r < flatmpc_step_Z_start[axis + 1]; ++r) {
            const flatmpc_real *a = flatmpc_step_Z_A2 + 2 * r;
            const flatmpc_real s = a[0] * e[2 * axis] + a[1] * e[2 * axis + 1];
            if (s > scale * flatmpc_step_Z_b[r] + tol) return 0;
        }
    }
    return 1;
}

/* Enter recovery when x~ leaves the tube the last step predicted, x~ - x~*_{1|k-1} outside
 * rho Z (only after a step with a plan); leave it once x~ is back in Z. As
 * TubeController._recovery_mode; rho = FLATMPC_STEP_RECOVERY_LEVEL, 0: never. */
static int recovery_mode(flatmpc_controller *c, const flatmpc_real *x_tilde) {
    const flatmpc_real rho = FLATMPC_R(FLATMPC_STEP_RECOVERY_LEVEL);
    if (!(rho > FLATMPC_R(0.0))) return 0;
    if (c->recovering) {
        c->recovering = !in_scaled_z(x_tilde, FLATMPC_R(1.0), FLATMPC_R(0.0));
    } else if (c->has_tube) {
        flatmpc_real e[NX];
        for (int i = 0; i < NX; ++i) e[i] = x_tilde[i] - c->tube_center[i];
        c->recovering = !in_scaled_z(e, rho, TUBE_TOL);
    }
    return c->recovering;
}

/* u = phi_psi(v) of eq. 4: T = ||v + g e3||, phi = asin((v1 s - v2 c) / T) (clipped to
 * [-1, 1]), theta = atan((v1 c + v2 s) / (v3 + g)). Returns -1 outside v3 > -g. */
static int phi_psi(const flatmpc_real *v, flatmpc_real psi, flatmpc_command *cmd) {
    const flatmpc_real g = FLATMPC_R(FLATMPC_STEP_G);
    const flatmpc_real v3g = v[2] + g;
    if (!(isfinite(v[0]) && isfinite(v[1]) && isfinite(v3g)) || !(v3g > FLATMPC_R(0.0))) return -1;
    const flatmpc_real T = flatmpc_sqrt(v[0] * v[0] + v[1] * v[1] + v3g * v3g);
    const flatmpc_real s = flatmpc_sin(psi), c = flatmpc_cos(psi);
    flatmpc_real r = (v[0] * s - v[1] * c) / T;
    r = r > FLATMPC_R(1.0) ? FLATMPC_R(1.0) : r < FLATMPC_R(-1.0) ? FLATMPC_R(-1.0) : r;
    cmd->T = T;
    cmd->phi = flatmpc_asin(r);
    cmd->theta = flatmpc_atan((v[0] * c + v[1] * s) / v3g);
    return 0;
}

int flatmpc_controller_step(flatmpc_controller *c, const flatmpc_real *x, const flatmpc_real *x_ref,
                            const flatmpc_real *v_ref, flatmpc_real psi, flatmpc_command *cmd) {
    flatmpc_real x_tilde[NX], v_tilde[NU];
    for (int i = 0; i < NX; ++i) x_tilde[i] = x[i] - x_ref[i];
    int st;
    if (outside_feasible_set(x_tilde)) {
        memset(&c->sol, 0, sizeof(c->sol));
        c->sol.status = st = FLATMPC_INFEASIBLE;
        c->ws.has_warm = 0; /* as after an infeasible solve: the next one starts cold */
    } else {
        st = flatmpc_solve(&c->ws, x_tilde, flatmpc_step_vstar_rhs, FLATMPC_R(FLATMPC_STEP_EPS_F),
                           FLATMPC_WARM_SHIFTED, &c->sol);
    }
    const int recovering = recovery_mode(c, x_tilde);
    cmd->status = st;
    cmd->iterations = c->sol.iterations;
    cmd->fallback = st != FLATMPC_OPTIMAL;
    cmd->recovery = recovering;
    c->has_tube = st == FLATMPC_OPTIMAL && !recovering;
    if (c->has_tube) {
        flatmpc_real e[NX], k_e[NU];
        for (int i = 0; i < NX; ++i) e[i] = x_tilde[i] - c->sol.x0[i];
        gain(e, k_e);
        for (int i = 0; i < NU; ++i) v_tilde[i] = c->sol.v0[i] + k_e[i]; /* eq. 24 */
        memcpy(cmd->x_nominal, c->sol.x0, sizeof(cmd->x_nominal));
        memcpy(cmd->v_nominal, c->sol.v0, sizeof(cmd->v_nominal));
        for (int i = 0; i < NX; ++i) { /* x~*_{1|k} = A_d x~*_k + B_d v~*_k: the next step's tube */
            flatmpc_real s = FLATMPC_R(0.0);
            for (int j = 0; j < NX; ++j) s += flatmpc_step_Ad[i * NX + j] * c->sol.x0[j];
            for (int j = 0; j < NU; ++j) s += flatmpc_step_Bd[i * NU + j] * c->sol.v0[j];
            c->tube_center[i] = s;
        }
        for (int i = 0; i < NU; ++i) cmd->v[i] = v_ref[i] + v_tilde[i];
    } else {
        if (recovering) {
            recovery(x_tilde, v_ref, cmd->v);
        } else {
            fallback(x_tilde, v_tilde);
            for (int i = 0; i < NU; ++i) cmd->v[i] = v_ref[i] + v_tilde[i];
        }
        for (int i = 0; i < NX; ++i) cmd->x_nominal[i] = NAN;
        for (int i = 0; i < NU; ++i) cmd->v_nominal[i] = NAN;
    }
    if (phi_psi(cmd->v, psi, cmd) != 0) {
        cmd->T = cmd->phi = cmd->theta = FLATMPC_R(0.0);
        return -1;
    }
    return st;
}
