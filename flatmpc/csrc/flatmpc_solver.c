/*
 * flatmpc_solver.c -- the nominal tube-MPC QCQP of eqs. 22-23, solved exactly as a search over
 * the ellipsoid multiplier mu of warm-started QPs. C99, libm only, no allocation.
 *
 * KKT of  min 0.5 z'Hz  s.t.  A z <= b,  ||L z||^2 <= eps_f:
 *     (H + mu L'L) z + A' lambda = 0,  lambda >= 0,  mu >= 0,  mu (||L z||^2 - eps_f) = 0,
 * so z(mu), the minimiser of the QP with Hessian H + mu L'L, is the QCQP optimum for the mu at
 * which mu = 0 and ||L z(0)||^2 <= eps_f, or ||L z(mu)||^2 = eps_f; y(mu) = ||L z(mu)||^2 is
 * continuous and non-increasing.
 *
 * Each round solves the QP at the current mu (dual active set, flatmpc_qp.h, on the factor
 * J(mu) = J0 (I + mu E'E)^{-1/2}, E = L J0: a rank-6 update of the offline J0), then, keeping its
 * active set, moves mu exactly: on a fixed active set the rank-6 change mu -> mu + delta gives
 *     L z(delta) = (I + delta S)^{-1} L z,   S = L J2 J2' L'   (6, 6)
 * so with S = V diag(lam) V', c = V' L z:  y(delta) = sum_i c_i^2 / (1 + delta lam_i)^2, a
 * secular equation solved to machine precision in 6 dimensions. If the moved point is still
 * primal and dual feasible it is the optimum (usually after one or two QPs); otherwise the next
 * QP is solved at that mu, inside a bracket [lo, hi] with bisection as the safeguard.
 * If y stays above eps_f up to mu_max the ellipsoid cannot be reached: infeasible.
 *
 * Low-rank mode (double builds, flatmpc_qp.h; -DFLATMPC_NO_LOWRANK leaves it out): after the
 * first QP the search keeps its active set and factor of H, and each next QP, and each move on
 * a fixed active set, works at the new mu through 6 x 6 systems; only a QP that fails there is
 * solved again as above (a rank-6 factor of H + mu L'L and the active set re-added).
 *
 * Pre-check (double builds with certificates from codegen, -DFLATMPC_NO_PRECHECK leaves it
 * out): before any QP of a cold start, stored Farkas certificates (precheck_infeasible) refuse
 * most infeasible states in a few hundred flops.
 *
 * Infeasibility certificate (double build; -DFLATMPC_NO_CERTIFICATE leaves it out): weak duality of the QCQP gives, for every mu >= 0,
 *     min { 0.5 z'Hz : A z <= b, ||L z||^2 <= eps_f } >= f(mu) - 0.5 mu eps_f,
 * f(mu) the QP optimum at mu, while a feasible QCQP has its optimum below U, a bound on 0.5 z'Hz
 * over the polytope (objective_bound). So a dual lower bound on f(mu) above U + 0.5 mu eps_f
 * proves infeasibility. The dual QP's objective is such a bound at every added constraint, so the
 * QP stops there (its cutoff) long before its optimum, where the search at mu_max used to walk
 * 100-280 active-set steps; the stop is then checked from the data (dual_bound) before it counts.
 *
 * Warm start (along a trajectory): the last optimal active set, shifted one stage, is put on
 * the offline mu = 0 factor and moved exactly to its mu as above, with no QP iteration and no
 * factorisation; if that point passes the KKT test it is the answer, otherwise the search
 * resumes from it at mu = 0. A cold start begins on the active set of the Z rows alone
 * (z_guess: the QP reduced to x*_0, one nearest point of a polygon per axis), which spares the
 * full QP the walk along the many facets of Z. Whatever path is taken, verify() checks the
 * returned point against the problem data before it is reported optimal.
 */
#include "flatmpc_backend.h"

#include <math.h>
#include <string.h>

#include "flatmpc_casadi.h"
#include "flatmpc_data.h"

#define NZ FLATMPC_NZ
#define NC FLATMPC_NC
#define NX FLATMPC_NX

/* Iteration limits; override with -DFLATMPC_QP_MAX_ITER=... / -DFLATMPC_MU_MAX_EVALS=... */
#ifndef FLATMPC_QP_MAX_ITER
#define FLATMPC_QP_MAX_ITER (4 * (NZ + NC)) /* active-set steps per QP                  */
#endif
#ifndef FLATMPC_MU_MAX_EVALS
#define FLATMPC_MU_MAX_EVALS 40             /* QPs per solve in the search on mu        */
#endif
/* The caller's budget (flatmpc_set_budget) is counted in active-set steps; each QP solve (the
 * rank-6 factor of H + mu L'L, the warm re-start on the carried active set, the rank-6 move and
 * the KKT test) is charged as FLATMPC_QP_SOLVE_COST steps (flatmpc_solver.h): on the Cortex-M4
 * (make embedded, float, -O3) a step costs about 19 k instructions and a QP solve beyond them
 * about 420 k, and with 24 no solve of the embedded report spent more than 20 k instructions
 * per charged step. */
#define SECULAR_MAX_ITER 100 /* Newton steps of the 6-dimensional secular eq.              */
#define JACOBI_SWEEPS 30     /* sweeps of the 6 x 6 eigen-decomposition                    */
/* Tolerances per precision (eps = 2.2e-16 double, 1.2e-7 float).
 * MU_MAX_FACTOR: mu_max = MU_MAX_FACTOR * FLATMPC_MU_SCALE, beyond which the ellipsoid counts
 *   as unreachable (infeasible). H + mu L'L has a condition number growing like mu / scale;
 *   in float a factor of it keeps about -log10(eps * mu / scale) digits, none left
 *   at 1e7, so the float cap is 1e5 (2 digits at worst, refined by the final check); double
 *   keeps 8 digits at 1e8.
 * ELLIPSOID_TOL: |y - eps_f| <= tol eps_f ends the search (y = ||L z||^2: ~100 eps).
 * SECULAR_TOL, SECULAR_STEP_TOL: the 6-dimensional root of y(delta) = eps_f, a few eps.
 * JACOBI_OFF_TOL: off-diagonal mass (squared) relative to the diagonal, (~10 eps)^2.
 * Final check (override with -DFLATMPC_CHECK_PRIMAL_TOL=... / -DFLATMPC_CHECK_DUAL_TOL=...):
 *   primal violation as a distance (m, m/s, m/s^2) and relative dual residuals; in float the
 *   rounding of A z - b alone is ~1e-6 for |z| ~ 10, the rank-6 move of z loses a further
 *   digit or two, so 1e-4 (0.1 mm) against 1e-8 in double. */
#ifdef FLATMPC_SINGLE
#define Z_GUESS_TOL FLATMPC_R(1e-6)
#define MU_MAX_FACTOR FLATMPC_R(1e5)
#define ELLIPSOID_TOL FLATMPC_R(1e-5)
#define SECULAR_TOL FLATMPC_R(1e-6)
#define SECULAR_STEP_TOL FLATMPC_R(1e-7)
#define JACOBI_OFF_TOL FLATMPC_R(1e-12)
#ifndef FLATMPC_CHECK_PRIMAL_TOL
#define FLATMPC_CHECK_PRIMAL_TOL 1e-4
#endif
#ifndef FLATMPC_CHECK_DUAL_TOL
#define FLATMPC_CHECK_DUAL_TOL 1e-4
#endif
#else
#define Z_GUESS_TOL FLATMPC_R(1e-11)
#define MU_MAX_FACTOR FLATMPC_R(1e8)
#define ELLIPSOID_TOL FLATMPC_R(1e-11)
#define SECULAR_TOL FLATMPC_R(1e-14)
#define SECULAR_STEP_TOL FLATMPC_R(1e-15)
#define JACOBI_OFF_TOL FLATMPC_R(1e-28)
#define CERTIFICATE_TOL 1e-12 /* relative margin of the infeasibility certificate (rounding of a sum) */
#ifndef FLATMPC_CHECK_PRIMAL_TOL
#define FLATMPC_CHECK_PRIMAL_TOL 1e-8
#endif
#ifndef FLATMPC_CHECK_DUAL_TOL
#define FLATMPC_CHECK_DUAL_TOL 1e-8
#endif
#endif

#if !defined(FLATMPC_NO_COLD_GUESS) && FLATMPC_Z_POLYGONS
#define COLD_GUESS /* the cold-start guess, z_guess (left out on a flash-limited target) */
#endif

static const flatmpc_rows A_ROWS = {flatmpc_A_start, flatmpc_A_col, flatmpc_A_val, flatmpc_A_group};
#ifdef FLATMPC_LOWRANK
static const flatmpc_ellipsoid ELLIPSOID = {flatmpc_L, flatmpc_L_M0, flatmpc_L_S0};
#endif

void flatmpc_init(flatmpc_workspace *ws) {
    memset(ws, 0, sizeof(*ws));
#ifdef FLATMPC_PRECHECK
    /* the pre-check's cache at the nominal vstar_rhs and eps_f (flatmpc_data.h): a solve with
     * them after an init does not compute it again (125 products of 27 terms; it is only a
     * filter, every certificate it passes is evaluated again from the data) */
    memcpy(ws->cert_h, flatmpc_cert_h0, sizeof(ws->cert_h));
    memcpy(ws->cert_rhs, flatmpc_cert_rhs0, sizeof(ws->cert_rhs));
    ws->cert_eps = flatmpc_cert_eps0;
    ws->cert_valid = 1;
#endif
}

/* Active-set steps the next QP may take within the budget, or 0 if the budget cannot pay for
 * another QP solve. */
static int qp_allowance(const flatmpc_workspace *ws) {
    if (ws->budget == 0) return FLATMPC_QP_MAX_ITER;
    const int left = ws->budget - ws->spent - FLATMPC_QP_SOLVE_COST;
    if (left <= 0) return 0;
    return left < FLATMPC_QP_MAX_ITER ? left : FLATMPC_QP_MAX_ITER;
}

/* Lz <- L z (6,), g <- L' L z (n,) */
static void ellipsoid_terms(flatmpc_workspace *ws, const flatmpc_real *z) {
    for (int k = 0; k < NX; ++k) ws->Lz[k] = flatmpc_dot(flatmpc_L + k * NZ, z, NZ);
    for (int i = 0; i < NZ; ++i) {
        flatmpc_real s = FLATMPC_R(0.0);
        for (int k = 0; k < NX; ++k) s += flatmpc_L[k * NZ + i] * ws->Lz[k];
        ws->g[i] = s;
    }
}

/* J <- a factor of H + mu L'L (J' (H + mu L'L) J = I, column-major): J0 (I + mu E'E)^{-1/2}
 * for E = L J0, the rank-6 update of the offline J0 in flatmpc_data.h (6 n^2 multiply-adds,
 * no Cholesky). d_k = ((1 + mu s_k)^{-1/2} - 1) / s_k = -mu / (r (1 + r)), r = sqrt(1 + mu s_k),
 * has no cancellation. */
static void factor_at(flatmpc_real *J, flatmpc_real mu) {
    flatmpc_real d[NX];
    for (int k = 0; k < NX; ++k) {
        const flatmpc_real r = flatmpc_sqrt(FLATMPC_R(1.0) + mu * flatmpc_J_s[k]);
        d[k] = -mu / (r * (FLATMPC_R(1.0) + r));
    }
    for (int j = 0; j < NZ; ++j) {
        flatmpc_real c[NX], *Jj = J + (size_t)j * NZ;
        const flatmpc_real *J0j = flatmpc_J0 + (size_t)j * NZ;
        for (int k = 0; k < NX; ++k) c[k] = d[k] * flatmpc_J_G[k * NZ + j];
        for (int i = 0; i < NZ; ++i) {
            flatmpc_real v = J0j[i];
            for (int k = 0; k < NX; ++k) v += c[k] * flatmpc_J_F[k * NZ + i];
            Jj[i] = v;
        }
    }
}

/* grad += A_W' u: the active rows of ws->qp weighted by their multipliers */
static void add_active_normals(const flatmpc_qp *qp, flatmpc_real *grad) {
    for (int k = 0; k < qp->q; ++k) {
        const int idx = qp->active[k], g = flatmpc_A_group[idx], r0 = flatmpc_A_start[g];
        const int rows = flatmpc_A_start[g + 1] - r0;
        for (int e = 0; e < FLATMPC_ROW_NNZ; ++e)
            grad[flatmpc_A_col[g * FLATMPC_ROW_NNZ + e]] +=
                qp->u[k] * flatmpc_A_val[FLATMPC_ROW_NNZ * r0 + e * rows + (idx - r0)];
    }
}

#ifdef FLATMPC_CERTIFICATE
/* A bound on ||z||^2 for every z of the polytope (eq. 23): ||x*_0|| <= ||x~|| + r_Z and |v_k|
 * bounded by LP duality from vstar_rhs, for each of the N inputs (codegen.objective_bound_data;
 * the state box only shrinks the polytope). U = 0.5 eig_max(H) times it bounds 0.5 z'Hz. */
static flatmpc_real z_norm2_bound(const flatmpc_real *x_tilde, const flatmpc_real *vstar_rhs) {
    const flatmpc_real x0 = flatmpc_sqrt(flatmpc_dot(x_tilde, x_tilde, NX)) + FLATMPC_Z_RADIUS;
    flatmpc_real v2 = FLATMPC_R(0.0);
    for (int k = 0; k < FLATMPC_NU; ++k) {
        flatmpc_real vk = FLATMPC_R(0.0);
        for (int s = 2 * k; s < 2 * k + 2; ++s)
            vk = flatmpc_max(vk, flatmpc_dot(flatmpc_bound_C + s * FLATMPC_NV_ROWS, vstar_rhs, FLATMPC_NV_ROWS) +
                                     flatmpc_bound_c0[s]);
        v2 += vk * vk;
    }
    return x0 * x0 + FLATMPC_HORIZON * v2; /* >= ||z||^2 */
}

#ifdef FLATMPC_PRECHECK
/* The pre-check: 1 if a stored Farkas certificate (codegen.infeasibility_certificates) proves
 * the QCQP infeasible: lam >= 0 and c with ||A' lam - L' c|| <= cert_r give, for every feasible
 * z, lam' b + ||c|| sqrt(eps_f) + cert_r ||z|| >= 0, with lam' b = cert_0 + cert_x . x~ +
 * cert_p . vstar_rhs. A certificate counts only below minus its margin: cert_r times the bound
 * on ||z|| over the polytope, the rounding of the stored sums (cert_a) and of this sum. */
static int precheck_infeasible(flatmpc_workspace *ws, const flatmpc_real *x_tilde, const flatmpc_real *vstar_rhs,
                               flatmpc_real eps_f, flatmpc_real z_norm2) {
    const flatmpc_real se = flatmpc_sqrt(eps_f);
    /* the terms without x~, kept in the workspace while vstar_rhs and eps_f stay the same */
    int same = ws->cert_valid && ws->cert_eps == eps_f;
    for (int k = 0; same && k < FLATMPC_NV_ROWS; ++k) same = ws->cert_rhs[k] == vstar_rhs[k];
    if (!same) {
        for (int i = 0; i < FLATMPC_N_CERTS; ++i)
            ws->cert_h[i] = flatmpc_cert_0[i] + flatmpc_dot(flatmpc_cert_p + i * FLATMPC_NV_ROWS, vstar_rhs, FLATMPC_NV_ROWS) +
                            flatmpc_cert_c[i] * se;
        memcpy(ws->cert_rhs, vstar_rhs, sizeof(ws->cert_rhs));
        ws->cert_eps = eps_f;
        ws->cert_valid = 1;
    }
    for (int i = 0; i < FLATMPC_N_CERTS; ++i) {
        const flatmpc_real *cx = flatmpc_cert_x + i * NX, *cp = flatmpc_cert_p + i * FLATMPC_NV_ROWS;
        flatmpc_real v = ws->cert_h[i];
        for (int k = 0; k < NX; ++k) v += cx[k] * x_tilde[k];
        if (!(v < FLATMPC_R(0.0))) continue;
        v = flatmpc_cert_0[i] + flatmpc_dot(cx, x_tilde, NX) + flatmpc_dot(cp, vstar_rhs, FLATMPC_NV_ROWS) +
            flatmpc_cert_c[i] * se; /* from the data again, as the margin below */
        flatmpc_real abs_sum = flatmpc_fabs(flatmpc_cert_0[i]) + flatmpc_cert_c[i] * se, xn = FLATMPC_R(0.0),
                     pn = FLATMPC_R(0.0);
        for (int k = 0; k < NX; ++k) {
            abs_sum += flatmpc_fabs(cx[k] * x_tilde[k]);
            xn = flatmpc_max(xn, flatmpc_fabs(x_tilde[k]));
        }
        for (int k = 0; k < FLATMPC_NV_ROWS; ++k) {
            abs_sum += flatmpc_fabs(cp[k] * vstar_rhs[k]);
            pn = flatmpc_max(pn, flatmpc_fabs(vstar_rhs[k]));
        }
        const flatmpc_real margin = flatmpc_cert_r[i] * flatmpc_sqrt(z_norm2) +
                                    flatmpc_cert_a[i] * (FLATMPC_R(1.0) + xn + pn + se) + CERTIFICATE_TOL * abs_sum;
        if (v + margin < FLATMPC_R(0.0)) return 1;
    }
    return 0;
}
#endif

/* A lower bound on the QP optimum at mu from the point and multipliers in ws->qp, from the data:
 * the Lagrangian l(z) = 0.5 z'(H + mu L'L) z + u'(A_W z - b_W) with u >= 0 has its minimum above
 * l(z) - 0.5 ||r||^2 / eig_min(H), r = grad l(z); -INFINITY if some u < 0. */
static flatmpc_real dual_bound(flatmpc_workspace *ws, flatmpc_real mu) {
    const flatmpc_qp *qp = &ws->qp;
    flatmpc_real r[NZ], l = FLATMPC_R(0.0);
    ellipsoid_terms(ws, qp->z);
    for (int i = 0; i < NZ; ++i) {
        const flatmpc_real hz = flatmpc_dot(flatmpc_H + i * NZ, qp->z, NZ);
        l += FLATMPC_R(0.5) * qp->z[i] * hz;
        r[i] = hz + mu * ws->g[i];
    }
    l += FLATMPC_R(0.5) * mu * flatmpc_dot(ws->Lz, ws->Lz, NX);
    for (int k = 0; k < qp->q; ++k) {
        if (qp->u[k] < FLATMPC_R(0.0)) return -INFINITY;
        l += qp->u[k] * (flatmpc_row_dot(&A_ROWS, qp->active[k], qp->z) - ws->b[qp->active[k]]);
    }
    add_active_normals(qp, r);
    return l - FLATMPC_R(0.5) * flatmpc_dot(r, r, NZ) / FLATMPC_H_EIG_MIN;
}
#endif

/* the QP on H: range-space mode on the stored H^{-1} (flatmpc_qp.h), or qp->J <- J0, the
 * offline factor of H */
static void use_offline_factor(flatmpc_qp *qp) {
#ifdef FLATMPC_LOWRANK
    qp->Hinv = flatmpc_Hinv;
#else
    memcpy(qp->J, flatmpc_J0, sizeof(flatmpc_J0));
#endif
}

/* Estimates (double builds; -DFLATMPC_NO_ESTIMATES leaves them out): the first
 * FLATMPC_ESTIMATE_QPS QPs of a search stop once no violation exceeds FLATMPC_ESTIMATE_TOL (m, m/s,
 * m/s^2: unit rows) instead of walking the last facets of Z down to 1e-11 (violations from 1e-2
 * to 1e-6: a fifth of the active-set steps of the hardest cold starts). An estimate only places
 * the next mu: it neither ends the search nor moves the bracket (its y was off by up to 6.5 % at
 * 2e-2), so a poor one costs QPs, never the answer. It is finished to the QP tolerance where it
 * may be the answer (y within FLATMPC_ESTIMATE_BAND of eps_f, or y <= eps_f at mu = 0) and at
 * mu_max. Callgrind on the bench's states (-march=native): cold-random p99 701 k -> 587 k
 * instructions, max 1.18 M -> 0.98 M; tolerances 3e-3 and 2e-2 were slower, the unlimited
 * count could cycle between estimates. */
#if !defined(FLATMPC_SINGLE) && !defined(FLATMPC_NO_ESTIMATES)
#ifndef FLATMPC_ESTIMATE_TOL
#define FLATMPC_ESTIMATE_TOL FLATMPC_R(1e-2)
#endif
#ifndef FLATMPC_ESTIMATE_BAND
#define FLATMPC_ESTIMATE_BAND FLATMPC_R(0.05)
#endif
#ifndef FLATMPC_ESTIMATE_QPS
#define FLATMPC_ESTIMATE_QPS 4
#endif
#else
#define FLATMPC_ESTIMATE_TOL FLATMPC_QP_TOL
#define FLATMPC_ESTIMATE_QPS 0
#endif

/* Solve the QP at mu, warm-started from ws->search_active (or, with resume, from the active
 * set and factor already in ws->qp); on success store the new active set in
 * ws->search_active and set ws->Lz, ws->g and y = ||L z||^2. FLATMPC_QP_CUTOFF: the QP's dual
 * bound proved the QCQP infeasible (file comment). estimate: the QP may stop early (above);
 * ws->qp.pending >= 0 after it says it did. */
static flatmpc_qp_status solve_at(flatmpc_workspace *ws, flatmpc_real mu, flatmpc_real eps_f, int resume,
                                  int estimate, flatmpc_real *y) {
    flatmpc_qp *qp = &ws->qp;
    const int max_iter = qp_allowance(ws);
    qp->iterations = 0;
    if (max_iter == 0) return FLATMPC_QP_ITERATION_LIMIT;
#ifdef FLATMPC_CERTIFICATE
    const flatmpc_real cutoff = (ws->objective_bound + FLATMPC_R(0.5) * mu * eps_f) * (FLATMPC_R(1.0) + CERTIFICATE_TOL);
#else /* no certificate (float: at its mu cap U would be most of the cutoff) */
    const flatmpc_real cutoff = INFINITY;
#endif
    ws->spent += FLATMPC_QP_SOLVE_COST;
    if (resume) {
        /* the factor and active set left by predict() at mu = 0 or, in low-rank mode, by the
         * last QP or move of the search: the factor of H, solved at mu through 6 x 6 systems */
#ifdef FLATMPC_LOWRANK
        flatmpc_qp_set_mu(qp, &ELLIPSOID, mu);
#endif
    } else if (mu == FLATMPC_R(0.0)) {
        use_offline_factor(qp);
    } else {
#ifdef FLATMPC_LOWRANK
        qp->Hinv = NULL; /* a factor of H + mu L'L: the null-space steps */
#endif
        factor_at(qp->J, mu);
    }
    flatmpc_real tol = estimate ? FLATMPC_ESTIMATE_TOL : FLATMPC_QP_TOL;
    flatmpc_qp_status st =
        resume ? flatmpc_qp_resume(qp, &A_ROWS, ws->b, max_iter, cutoff, tol)
               : flatmpc_qp_solve(qp, &A_ROWS, ws->b, ws->search_active, ws->n_search_active,
                                  max_iter, cutoff, tol);
    int steps = 0; /* of the passes before the last */
    for (;;) {
#ifdef FLATMPC_CERTIFICATE
        if (st == FLATMPC_QP_CUTOFF && !(dual_bound(ws, mu) > cutoff)) { /* not proved: finish the QP */
            steps += qp->iterations;
            st = flatmpc_qp_resume(qp, &A_ROWS, ws->b, max_iter - steps, INFINITY, tol);
        }
#endif
        if (st != FLATMPC_QP_OPTIMAL) break;
        ellipsoid_terms(ws, qp->z);
        *y = flatmpc_dot(ws->Lz, ws->Lz, NX);
#if FLATMPC_ESTIMATE_QPS > 0
        const int settled = flatmpc_fabs(*y - eps_f) > FLATMPC_ESTIMATE_BAND * eps_f &&
                            !(mu == FLATMPC_R(0.0) && *y <= eps_f) && mu < MU_MAX_FACTOR * FLATMPC_MU_SCALE;
        if (qp->pending < 0 || settled) break; /* optimal, or an estimate kept as one */
        tol = FLATMPC_QP_TOL; /* an estimate that may be the answer: finish it */
        st = flatmpc_qp_continue(qp, &A_ROWS, ws->b, max_iter - steps, cutoff, tol);
#else
        break;
#endif
    }
    qp->iterations += steps;
    ws->spent += qp->iterations;
    if (st != FLATMPC_QP_OPTIMAL) return st;
    memcpy(ws->search_active, qp->active, sizeof(int) * (size_t)qp->q);
    ws->n_search_active = qp->q;
    return FLATMPC_QP_OPTIMAL;
}

/* S = V diag(lam) V' for the symmetric (6, 6) S (destroyed), cyclic Jacobi; V row-major. */
static void eig_sym(flatmpc_real S[NX][NX], flatmpc_real V[NX][NX], flatmpc_real lam[NX]) {
    for (int i = 0; i < NX; ++i)
        for (int j = 0; j < NX; ++j) V[i][j] = i == j ? FLATMPC_R(1.0) : FLATMPC_R(0.0);
    for (int sweep = 0; sweep < JACOBI_SWEEPS; ++sweep) {
        flatmpc_real off = FLATMPC_R(0.0), diag = FLATMPC_R(0.0);
        for (int p = 0; p < NX; ++p) {
            diag += S[p][p] * S[p][p];
            for (int q = p + 1; q < NX; ++q) off += S[p][q] * S[p][q];
        }
        if (off <= JACOBI_OFF_TOL * diag) break;
        for (int p = 0; p < NX; ++p) {
            for (int q = p + 1; q < NX; ++q) {
                if (S[p][q] == FLATMPC_R(0.0)) continue;
                const flatmpc_real theta = (S[q][q] - S[p][p]) / (FLATMPC_R(2.0) * S[p][q]);
                const flatmpc_real t = (theta >= FLATMPC_R(0.0) ? FLATMPC_R(1.0) : -FLATMPC_R(1.0)) / (flatmpc_fabs(theta) + flatmpc_sqrt(theta * theta + FLATMPC_R(1.0)));
                const flatmpc_real c = FLATMPC_R(1.0) / flatmpc_sqrt(t * t + FLATMPC_R(1.0)), s = t * c;
                for (int k = 0; k < NX; ++k) { /* S <- S G, then G' S */
                    const flatmpc_real skp = S[k][p], skq = S[k][q];
                    S[k][p] = c * skp - s * skq;
                    S[k][q] = s * skp + c * skq;
                }
                for (int k = 0; k < NX; ++k) {
                    const flatmpc_real spk = S[p][k], sqk = S[q][k];
                    S[p][k] = c * spk - s * sqk;
                    S[q][k] = s * spk + c * sqk;
                }
                for (int k = 0; k < NX; ++k) {
                    const flatmpc_real vkp = V[k][p], vkq = V[k][q];
                    V[k][p] = c * vkp - s * vkq;
                    V[k][q] = s * vkp + c * vkq;
                }
            }
        }
    }
    for (int i = 0; i < NX; ++i) lam[i] = flatmpc_max(FLATMPC_R(0.0), S[i][i]);
}

/* y(delta) = sum_i a_i / (1 + delta lam_i)^2 and its derivative */
static flatmpc_real secular(const flatmpc_real a[NX], const flatmpc_real lam[NX], flatmpc_real delta, flatmpc_real *dy) {
    flatmpc_real y = FLATMPC_R(0.0);
    *dy = FLATMPC_R(0.0);
    for (int i = 0; i < NX; ++i) {
        const flatmpc_real r = FLATMPC_R(1.0) / (FLATMPC_R(1.0) + delta * lam[i]);
        y += a[i] * r * r;
        *dy -= FLATMPC_R(2.0) * a[i] * lam[i] * r * r * r;
    }
    return y;
}

/* Root delta >= -mu0 of y(delta) = eps_f, or delta = -mu0 if y(-mu0) <= eps_f already (the
 * ellipsoid is inactive on this active set). Returns -1 if y cannot reach eps_f here. */
static int secular_root(const flatmpc_real a[NX], const flatmpc_real lam[NX], flatmpc_real eps_f, flatmpc_real mu0,
                        flatmpc_real *delta) {
    flatmpc_real lam_max = FLATMPC_R(0.0), y_inf = FLATMPC_R(0.0), dy;
    for (int i = 0; i < NX; ++i) lam_max = flatmpc_max(lam_max, lam[i]);
    for (int i = 0; i < NX; ++i)
        if (lam[i] <= SECULAR_TOL * lam_max) y_inf += a[i];
    if (y_inf >= eps_f || lam_max <= FLATMPC_R(0.0)) return -1;
    flatmpc_real lo = -mu0, hi = INFINITY; /* y(lo) > eps_f > y(hi) */
    if (secular(a, lam, lo, &dy) <= eps_f) {
        *delta = lo;
        return 0;
    }
    flatmpc_real d = FLATMPC_R(0.0);
    if (secular(a, lam, FLATMPC_R(0.0), &dy) <= eps_f) d = lo;
    for (int it = 0; it < SECULAR_MAX_ITER; ++it) {
        const flatmpc_real y = secular(a, lam, d, &dy);
        if (flatmpc_fabs(y - eps_f) <= SECULAR_TOL * eps_f) break;
        if (y > eps_f) lo = d;
        else hi = d;
        /* Newton on psi = y^{-1/2} - eps_f^{-1/2} (nearly linear in delta) */
        flatmpc_real next = d - (FLATMPC_R(1.0) / flatmpc_sqrt(y) - FLATMPC_R(1.0) / flatmpc_sqrt(eps_f)) / (-FLATMPC_R(0.5) * dy / (y * flatmpc_sqrt(y)));
        if (!(next > lo && next < hi)) next = isinf(hi) ? FLATMPC_R(2.0) * flatmpc_max(FLATMPC_R(0.0), d) + FLATMPC_R(1.0) / lam_max : FLATMPC_R(0.5) * (lo + hi);
        if (flatmpc_fabs(next - d) <= SECULAR_STEP_TOL * flatmpc_fabs(d)) break;
        d = next;
    }
    *delta = d;
    return 0;
}

/* Move the QP solution at mu0 along its active set to the mu where ||L z||^2 = eps_f (or to
 * mu = 0); returns that mu in *mu_next, or -1 if no such mu exists on this active set. */
static int parametric_step(flatmpc_workspace *ws, flatmpc_real eps_f, flatmpc_real mu0, flatmpc_real *mu_next) {
    flatmpc_qp *qp = &ws->qp;
    flatmpc_real S[NX][NX], V[NX][NX], lam[NX], c[NX], a[NX], w[NX], delta;
    flatmpc_qp_sensitivity(qp, flatmpc_L, NX, ws->M, ws->Mu, &S[0][0]);
    eig_sym(S, V, lam);
    for (int i = 0; i < NX; ++i) {
        c[i] = FLATMPC_R(0.0);
        for (int k = 0; k < NX; ++k) c[i] += V[k][i] * ws->Lz[k];
        a[i] = c[i] * c[i];
    }
    if (secular_root(a, lam, eps_f, mu0, &delta) != 0) return -1;
    for (int k = 0; k < NX; ++k) { /* w = (I + delta S)^{-1} L z */
        w[k] = FLATMPC_R(0.0);
        for (int i = 0; i < NX; ++i) w[k] += V[k][i] * c[i] / (FLATMPC_R(1.0) + delta * lam[i]);
    }
    for (int k = 0; k < NX; ++k) { /* z -= delta M w, u -= delta Mu w (M, Mu by columns) */
        const flatmpc_real c = delta * w[k];
        for (int i = 0; i < NZ; ++i) qp->z[i] -= c * ws->M[k * NZ + i];
        for (int i = 0; i < qp->q; ++i) qp->u[i] -= c * ws->Mu[k * NZ + i];
    }
    *mu_next = delta == -mu0 ? FLATMPC_R(0.0) : mu0 + delta;
    return 0;
}

#ifdef FLATMPC_LOWRANK
/* y(mu) = ||w||^2, w = (I + mu S)^{-1} c, and dy/dmu = -2 w' (I + mu S)^{-1} S w, by a Cholesky
 * factor of I + mu S (6 x 6, symmetric positive definite for mu >= 0) */
static flatmpc_real secular_chol(const flatmpc_real S[NX][NX], const flatmpc_real c[NX], flatmpc_real mu,
                                 flatmpc_real *dy) {
    flatmpc_real K[NX][NX], w[NX], t[NX];
    for (int i = 0; i < NX; ++i)
        for (int j = 0; j <= i; ++j) {
            flatmpc_real v = (i == j ? FLATMPC_R(1.0) : FLATMPC_R(0.0)) + mu * S[i][j];
            for (int k = 0; k < j; ++k) v -= K[i][k] * K[j][k];
            K[i][j] = i == j ? flatmpc_sqrt(flatmpc_max(v, FLATMPC_R(0.0))) : v / K[j][j];
        }
    for (int pass = 0; pass < 2; ++pass) { /* w = K^{-1} c, then t = K^{-1} S w */
        flatmpc_real *x = pass == 0 ? w : t;
        for (int i = 0; i < NX; ++i) {
            x[i] = pass == 0 ? c[i] : flatmpc_dot(S[i], w, NX);
            for (int k = 0; k < i; ++k) x[i] -= K[i][k] * x[k];
            x[i] /= K[i][i];
        }
        for (int i = NX - 1; i >= 0; --i) {
            for (int k = i + 1; k < NX; ++k) x[i] -= K[k][i] * x[k];
            x[i] /= K[i][i];
        }
    }
    *dy = -FLATMPC_R(2.0) * flatmpc_dot(w, t, NX);
    return flatmpc_dot(w, w, NX);
}

/* parametric_step in low-rank mode: on the active set in ws->qp (its factor one of H), the mu
 * where ||L z(mu)||^2 = eps_f, L z(mu) = (I + mu S)^{-1} c (flatmpc_qp_secular_terms), or mu = 0
 * if y(0) <= eps_f; moves z, u there (no drops). y is non-increasing in mu: the root is
 * bracketed in [0, mu_max] (Newton on y^{-1/2}, bisection as the safeguard, as secular_root),
 * and -1 is returned if y(mu_max) > eps_f (the search then goes to mu_max). */
static int lowrank_step(flatmpc_workspace *ws, flatmpc_real eps_f, flatmpc_real *mu_next) {
    flatmpc_qp *qp = &ws->qp;
    flatmpc_real S[NX][NX], c[NX], dy;
    flatmpc_qp_secular_terms(qp, &ELLIPSOID, ws->b, &S[0][0], c);
    const flatmpc_real mu_max = MU_MAX_FACTOR * FLATMPC_MU_SCALE;
    /* Newton from the QP's own mu (after the first QP of a search usually near the root): there
     * y(mu) > eps_f makes lo = mu (y(0) is larger still), else y(0) decides whether mu = 0 */
    flatmpc_real mu = qp->mu < mu_max ? qp->mu : mu_max, y = secular_chol(S, c, mu, &dy);
    flatmpc_real lo = FLATMPC_R(0.0), hi = mu_max; /* y(lo) > eps_f >= y(hi) once hi_known */
    int hi_known = 0;
    if (y <= eps_f && mu > FLATMPC_R(0.0)) {
        hi = mu;
        hi_known = 1;
        flatmpc_real dy0;
        if (secular_chol(S, c, FLATMPC_R(0.0), &dy0) <= eps_f) mu = FLATMPC_R(0.0); /* inactive here */
    }
    if (y > eps_f || mu > FLATMPC_R(0.0)) {
        for (int it = 0; it < SECULAR_MAX_ITER; ++it) {
            if (flatmpc_fabs(y - eps_f) <= SECULAR_TOL * eps_f) break;
            if (y > eps_f) lo = mu;
            else hi = mu;
            flatmpc_real next = mu - (FLATMPC_R(1.0) / flatmpc_sqrt(y) - FLATMPC_R(1.0) / flatmpc_sqrt(eps_f)) /
                                         (-FLATMPC_R(0.5) * dy / (y * flatmpc_sqrt(y)));
            if (!(next > lo && next < hi)) {
                if (!hi_known) { /* the root lies at or below mu_max only if y(mu_max) <= eps_f */
                    if (secular_chol(S, c, mu_max, &dy) > eps_f) return -1;
                    hi_known = 1;
                }
                next = FLATMPC_R(0.5) * (lo + hi);
            }
            if (flatmpc_fabs(next - mu) <= SECULAR_STEP_TOL * flatmpc_fabs(mu)) break;
            mu = next;
            y = secular_chol(S, c, mu, &dy);
        }
        if (!hi_known && y > eps_f && secular_chol(S, c, mu_max, &dy) > eps_f) return -1;
    }
    flatmpc_qp_set_mu(qp, &ELLIPSOID, mu);
    flatmpc_qp_equality(qp, ws->b);
    *mu_next = mu;
    return 0;
}
#endif

static int status_of_qp(flatmpc_qp_status st) {
    switch (st) {
        case FLATMPC_QP_OPTIMAL: return FLATMPC_OPTIMAL;
        case FLATMPC_QP_ITERATION_LIMIT: return FLATMPC_ITERATION_LIMIT;
        case FLATMPC_QP_INFEASIBLE: return FLATMPC_INFEASIBLE;
        case FLATMPC_QP_CUTOFF: return FLATMPC_INFEASIBLE; /* the certificate of solve_at */
        default: return FLATMPC_NUMERICAL_FAILURE;
    }
}

/* Warm prediction: put the warm active set on the mu = 0 factor (no active-set iterations, no
 * factorisation) and move it exactly to the mu where it meets the ellipsoid (or keep mu = 0).
 * If that point satisfies the KKT conditions it is the optimum: returns 1. Otherwise the
 * factor and active set stay in ws->qp for search_mu to resume from at mu = 0. */
static int predict(flatmpc_workspace *ws, flatmpc_real eps_f, flatmpc_solution *sol) {
    flatmpc_qp *qp = &ws->qp;
    flatmpc_real mu = FLATMPC_R(0.0);
    use_offline_factor(qp); /* even without warm rows: qp->J may hold a factor of H + mu L'L */
    flatmpc_qp_start(qp, &A_ROWS, ws->b, ws->search_active, ws->n_search_active, 0);
    ellipsoid_terms(ws, qp->z);
#ifdef FLATMPC_LOWRANK
    if (flatmpc_dot(ws->Lz, ws->Lz, NX) > eps_f && lowrank_step(ws, eps_f, &mu) != 0) return 0;
#else
    if (flatmpc_dot(ws->Lz, ws->Lz, NX) > eps_f && parametric_step(ws, eps_f, FLATMPC_R(0.0), &mu) != 0) return 0;
#endif
    if (!flatmpc_qp_is_optimal(qp, &A_ROWS, ws->b)) return 0;
    sol->mu = mu;
    return 1;
}

/* The search on mu (see the file comment). Leaves the optimal point in ws->qp, mu in sol.
 * Low-rank mode (flatmpc_qp.h; not with legacy): after its first QP the search keeps one active
 * set and its factor of H, each next QP resuming from the last at the new mu; a QP that fails
 * there (FLATMPC_QP_LOWRANK_FAILED) is solved again on a factor of H + mu L'L, as is the rest of
 * the search (legacy). */
static int search_mu(flatmpc_workspace *ws, flatmpc_real eps_f, flatmpc_real mu, int resume, int legacy,
                     flatmpc_solution *sol) {
#if !defined(FLATMPC_LOWRANK) || defined(FLATMPC_LEGACY_SEARCH)
    legacy = 1; /* -DFLATMPC_LEGACY_SEARCH: every search as the fallback's (a test of that path) */
#endif
    const flatmpc_real mu_max = MU_MAX_FACTOR * FLATMPC_MU_SCALE;
    flatmpc_real lo = FLATMPC_R(0.0), hi = INFINITY; /* y(lo) > eps_f once lo_known; y(hi) < eps_f */
    int lo_known = 0, estimates = FLATMPC_ESTIMATE_QPS; /* QPs left that may stop early (solve_at) */
    for (sol->qp_solves = 0; sol->qp_solves < FLATMPC_MU_MAX_EVALS;) {
        flatmpc_real y = FLATMPC_R(0.0);
        const int first = sol->qp_solves == 0;
        flatmpc_qp_status st = solve_at(ws, mu, eps_f, first ? resume : !legacy, !legacy && estimates > 0, &y);
        sol->qp_solves += 1;
        sol->iterations += ws->qp.iterations;
        if (st == FLATMPC_QP_LOWRANK_FAILED) { /* again on a factor of H + mu L'L */
            legacy = 1;
            st = solve_at(ws, mu, eps_f, 0, 0, &y);
            sol->qp_solves += 1;
            sol->iterations += ws->qp.iterations;
        }
        if (st != FLATMPC_QP_OPTIMAL) return status_of_qp(st);
        sol->mu = mu;
        /* only the optimum of a QP ends the search or moves the bracket; an estimate only
         * places the next mu (its y may be off by several per cent) */
        const int exact = ws->qp.pending < 0;
        estimates -= !exact;
        if (exact) {
            if (mu == FLATMPC_R(0.0) && y <= eps_f) return FLATMPC_OPTIMAL;
            if (mu > FLATMPC_R(0.0) && flatmpc_fabs(y - eps_f) <= ELLIPSOID_TOL * eps_f) return FLATMPC_OPTIMAL;
            if (y > eps_f) {
                lo = mu;
                lo_known = 1;
                if (mu >= mu_max) return FLATMPC_INFEASIBLE;
            } else {
                hi = mu;
            }
        }
        flatmpc_real next = NAN;
#ifdef FLATMPC_LOWRANK
        const int moved = legacy ? parametric_step(ws, eps_f, mu, &next) : lowrank_step(ws, eps_f, &next);
#else
        const int moved = parametric_step(ws, eps_f, mu, &next);
#endif
        if (moved == 0 && flatmpc_qp_is_optimal(&ws->qp, &A_ROWS, ws->b)) {
            sol->mu = next; /* KKT of the QP at next on the same active set: the optimum */
            return FLATMPC_OPTIMAL;
        }
        const int next_ok = (next > lo && next < hi) || (next == FLATMPC_R(0.0) && !lo_known);
        if (!exact && !(moved == 0 && next_ok && next != mu)) {
            estimates = 0; /* an estimate that cannot place the next mu: this mu again, exactly */
            continue;
        }
        if (!next_ok) next = isinf(hi) ? mu_max : FLATMPC_R(0.5) * (lo + hi);
        if (isinf(hi) && next > mu_max) next = mu_max;
        if (next == mu) return FLATMPC_OPTIMAL; /* bracket collapsed at a kink; verified later */
        mu = next;
    }
    return FLATMPC_ITERATION_LIMIT;
}

/* Independent check of the returned point against the original data; fills the residuals
 * and returns FLATMPC_OPTIMAL only if primal feasibility (with the ellipsoid), stationarity,
 * dual feasibility and complementarity all hold. */
static int verify(flatmpc_workspace *ws, flatmpc_real eps_f, flatmpc_solution *sol) {
    const flatmpc_qp *qp = &ws->qp;
    const flatmpc_real *z = qp->z;
    flatmpc_real primal = flatmpc_max_violation(&A_ROWS, ws->b, z), complementarity;
    ellipsoid_terms(ws, z);
    const flatmpc_real y = flatmpc_dot(ws->Lz, ws->Lz, NX);
    primal = flatmpc_max(primal, flatmpc_sqrt(y) - flatmpc_sqrt(eps_f));
    /* the ellipsoid's complementarity as its relative gap, weighted by mu / (mu + scale) (at
     * most 1): mu |y - eps_f| / eps_f itself grows with mu, and a float y carries only ~1e-6 */
    complementarity = sol->mu / (sol->mu + FLATMPC_MU_SCALE) * flatmpc_fabs(y - eps_f) / eps_f;

    /* stationarity: H z + A_W' u + mu L'L z, relative to the largest of its terms */
    flatmpc_real grad[NZ], scale = FLATMPC_R(1.0), dual = FLATMPC_R(0.0);
    sol->objective = FLATMPC_R(0.0);
    for (int i = 0; i < NZ; ++i) {
        const flatmpc_real hz = flatmpc_dot(flatmpc_H + i * NZ, z, NZ);
        sol->objective += FLATMPC_R(0.5) * z[i] * hz;
        grad[i] = hz + sol->mu * ws->g[i];
        scale = flatmpc_max(scale, flatmpc_fabs(grad[i]));
    }
    for (int k = 0; k < qp->q; ++k) {
        const int idx = qp->active[k];
        if (qp->u[k] < FLATMPC_R(0.0)) dual = flatmpc_max(dual, -qp->u[k]);
        const flatmpc_real s = flatmpc_row_dot(&A_ROWS, idx, z) - ws->b[idx];
        complementarity = flatmpc_max(complementarity, flatmpc_fabs(s) * qp->u[k] / scale);
    }
    add_active_normals(qp, grad);
    for (int i = 0; i < NZ; ++i) dual = flatmpc_max(dual, flatmpc_fabs(grad[i]) / scale);

    sol->primal_residual = primal;
    sol->dual_residual = dual;
    const flatmpc_real primal_tol = FLATMPC_R(FLATMPC_CHECK_PRIMAL_TOL);
    const flatmpc_real dual_tol = FLATMPC_R(FLATMPC_CHECK_DUAL_TOL);
    const int ok = primal <= primal_tol && dual <= dual_tol && complementarity <= dual_tol && isfinite(sol->objective);
    return ok ? FLATMPC_OPTIMAL : FLATMPC_NUMERICAL_FAILURE;
}

/* The fast exit: z = 0 is the exact optimum iff b >= 0 on every row, i.e. x~ in Z (eq. 23b, the
 * Z rows alone: b_i = Z_b_i + a_i . x~ with the unit rows a_i of A, which touch x*_0 only) and
 * 0 in V* and in the state box (vstar_rhs >= 0, eq. 23c and flatmpc.mpc: b = vstar_rhs there); the ellipsoid holds at 0 and the KKT conditions hold with
 * every multiplier 0 (H z = 0). Along closed-loop trajectories this is the common step. */
static int origin_is_optimal(const flatmpc_real *x_tilde, const flatmpc_real *vstar_rhs) {
    for (int i = 0; i < FLATMPC_NV_ROWS; ++i)
        if (!(vstar_rhs[i] >= FLATMPC_R(0.0))) return 0;
    /* group by group (flatmpc_rows layout, as flatmpc_row_dot); the columns of a Z row are < NX,
     * so x~ padded with zeros stands in for z (a group may also hold rows on later columns) */
    flatmpc_real z[NZ] = {FLATMPC_R(0.0)};
    memcpy(z, x_tilde, sizeof(flatmpc_real) * NX);
    for (int g = 0; flatmpc_A_start[g] < FLATMPC_Z_ROWS; ++g) {
        const int r0 = flatmpc_A_start[g], rows = flatmpc_A_start[g + 1] - r0;
        const int *col = flatmpc_A_col + g * FLATMPC_ROW_NNZ;
        for (int r = 0; r < rows && r0 + r < FLATMPC_Z_ROWS; ++r) {
            const flatmpc_real *val = flatmpc_A_val + FLATMPC_ROW_NNZ * r0 + r;
            flatmpc_real s = flatmpc_Z_b[r0 + r];
            for (int k = 0; k < FLATMPC_ROW_NNZ; ++k) s += val[k * rows] * z[col[k]];
            if (s < FLATMPC_R(0.0)) return 0;
        }
    }
    return 1;
}

/* the exact answer at z = 0: everything zero. Its active set is empty, so the next warm start
 * is a cold one (and must not reuse ws->qp, whose factor may belong to an earlier mu). */
static void origin_solution(flatmpc_workspace *ws, flatmpc_solution *sol) {
    ws->has_warm = 0;
    sol->status = FLATMPC_OPTIMAL; /* memset by flatmpc_solve: z, plan, objective, mu are 0 */
}

#ifdef COLD_GUESS
/* The active-set guess of a cold start. With the Z rows alone (eq. 23b) the QP reduces to
 * x*_0: min 0.5 x' P0 x s.t. a_i' x <= b_i, and in y = C' x (P0 = C C') to the projection of 0
 * onto {g_i' y <= b_i}. Z is a product of one polygon per axis and P0 is block diagonal in the
 * same axes (the cost of eq. 22 is the same per axis), so this is one projection per row group
 * onto the polygon C' x~ + Q of its two coordinates of y (codegen.z_polygons): the nearest point
 * of Q to p = -C' x~ lies on an edge that p sees (n . p > h), inside it (its row active) or at
 * one of its ends (both rows of that vertex). One pass over the edges, a few flops each, where
 * the full QP would walk the same facets of Z on its (n, n) factor. Writes the active rows into
 * active and returns their number: only a start, the full QP decides. */
static int z_guess(const flatmpc_real *x_tilde, int *active) {
    flatmpc_real t[NX];
    for (int i = 0; i < NX; ++i) t[i] = flatmpc_dot(flatmpc_Z_CT + i * NX, x_tilde, NX);
    int q = 0;
    for (int g = 0; flatmpc_A_start[g] < FLATMPC_Z_ROWS; ++g) {
        const int r0 = flatmpc_A_start[g]; /* its Z rows: a group may also hold later rows */
        const int m = (flatmpc_A_start[g + 1] < FLATMPC_Z_ROWS ? flatmpc_A_start[g + 1] : FLATMPC_Z_ROWS) - r0;
        const flatmpc_real px = -t[flatmpc_Z_ycol[2 * g]], py = -t[flatmpc_Z_ycol[2 * g + 1]];
        const flatmpc_real *edge = flatmpc_Z_edge + 5 * r0; /* n_x, n_y, h, q_x, q_y, edge by edge */
        flatmpc_real best = INFINITY;
        int row = -1, end = 0;
        for (int j = 0; j < m; ++j) {
            const flatmpc_real *e = edge + 5 * j, *a = edge + 5 * (j == 0 ? m - 1 : j - 1) + 3;
            if (e[0] * px + e[1] * py - e[2] <= Z_GUESS_TOL) continue; /* p on Q's side of edge j */
            const flatmpc_real dx = e[3] - a[0], dy = e[4] - a[1];
            flatmpc_real s = ((px - a[0]) * dx + (py - a[1]) * dy) / (dx * dx + dy * dy);
            const int at = s <= FLATMPC_R(0.0) ? -1 : s >= FLATMPC_R(1.0) ? 1 : 0;
            s = flatmpc_max(FLATMPC_R(0.0), s < FLATMPC_R(1.0) ? s : FLATMPC_R(1.0));
            const flatmpc_real ex = px - a[0] - s * dx, ey = py - a[1] - s * dy, d2 = ex * ex + ey * ey;
            if (d2 < best) best = d2, row = j, end = at;
        }
        if (row < 0) continue; /* p in Q: no row of this group is active */
        active[q++] = flatmpc_Z_order[r0 + row];
        if (end != 0) active[q++] = flatmpc_Z_order[r0 + (row + end + m) % m]; /* the vertex's other edge */
    }
    return q;
}
#endif

void flatmpc_solve_checked(flatmpc_workspace *ws, const flatmpc_real *x_tilde,
                           const flatmpc_real *vstar_rhs, flatmpc_real eps_f, int warm,
                           flatmpc_solution *sol) {
    if (origin_is_optimal(x_tilde, vstar_rhs)) {
        origin_solution(ws, sol);
        return;
    }

#ifdef FLATMPC_CERTIFICATE
    const flatmpc_real z_norm2 = z_norm2_bound(x_tilde, vstar_rhs);
#ifdef FLATMPC_PRECHECK
    if (!(warm && ws->has_warm) && precheck_infeasible(ws, x_tilde, vstar_rhs, eps_f, z_norm2)) {
        ws->has_warm = 0;
        sol->status = FLATMPC_INFEASIBLE;
        return;
    }
#endif
#endif
    /* b = b0 + Bp [x_tilde; vstar_rhs], exported by CasADi */
    const flatmpc_real *arg[2] = {x_tilde, vstar_rhs};
    flatmpc_real *res[1] = {ws->b};
    if (flatmpc_problem_rhs(arg, res, ws->casadi_iw, ws->casadi_w, 0) != 0) return;
    flatmpc_qp_prepare(&ws->qp, &A_ROWS, ws->b);
#ifdef FLATMPC_CERTIFICATE
    ws->objective_bound = FLATMPC_R(0.5) * FLATMPC_H_EIG_MAX * z_norm2;
#endif

    /* Warm only after a solve with the ellipsoid inactive: when it was active, mu and the active
     * set moved between steps so much (measured along closed-loop runs) that the cold search,
     * which starts on the free mu = 0 factor, was faster at the tail. */
    const int use_warm = warm && ws->has_warm && ws->warm_mu == FLATMPC_R(0.0);
    ws->spent = use_warm ? FLATMPC_QP_SOLVE_COST : 0; /* the prediction costs about one QP */
#ifdef COLD_GUESS
    /* the Z rows of a warm start, too, come from the guess at this x~ (the shifted Z rows of the
     * last step were worse: the full QP walked Z's facets from them, e.g. 33 steps where the
     * guess needs none); the warm start adds the shifted V* (and state-box) rows */
    ws->n_search_active = z_guess(x_tilde, ws->search_active);
#else
    ws->n_search_active = 0; /* cold: the full QP walks Z's facets from the empty set */
#endif
    for (int k = 0; use_warm && k < ws->n_warm_active; ++k) {
        const int row = warm == FLATMPC_WARM_SHIFTED ? flatmpc_shift[ws->warm_active[k]]
                                                     : ws->warm_active[k];
#ifdef COLD_GUESS
        if (row >= FLATMPC_Z_ROWS) ws->search_active[ws->n_search_active++] = row;
#else
        if (row >= 0) ws->search_active[ws->n_search_active++] = row;
#endif
    }
    /* warm: first the prediction on the warm active set; if it fails, the search resumes from
     * its state at mu = 0 */
    if (use_warm && predict(ws, eps_f, sol)) sol->status = FLATMPC_OPTIMAL;
    else sol->status = search_mu(ws, eps_f, FLATMPC_R(0.0), use_warm, 0, sol);
    if (sol->status == FLATMPC_OPTIMAL) sol->status = verify(ws, eps_f, sol);
    if (sol->status == FLATMPC_NUMERICAL_FAILURE && sol->mu > FLATMPC_R(0.0)) {
        /* refinement: a point moved far by the rank-6 update loses digits (near the feasibility
         * boundary mu is large); search again from that mu and active set on a fresh factor */
        const int solves = sol->qp_solves; /* search_mu restarts this count */
        memcpy(ws->search_active, ws->qp.active, sizeof(int) * (size_t)ws->qp.q);
        ws->n_search_active = ws->qp.q;
        sol->status = search_mu(ws, eps_f, sol->mu, 0, 1, sol);
        sol->qp_solves += solves;
        if (sol->status == FLATMPC_OPTIMAL) sol->status = verify(ws, eps_f, sol);
    }

    ws->has_warm = sol->status == FLATMPC_OPTIMAL;
    if (!ws->has_warm) return;
    memcpy(ws->warm_active, ws->qp.active, sizeof(int) * (size_t)ws->qp.q);
    ws->n_warm_active = ws->qp.q;
    ws->warm_mu = sol->mu;
    memcpy(sol->z, ws->qp.z, sizeof(sol->z));
    memcpy(sol->x0, ws->qp.z, sizeof(sol->x0));
    memcpy(sol->v0, ws->qp.z + NX, sizeof(sol->v0));
    const flatmpc_real *parg[1] = {sol->z};
    flatmpc_real *pres[1] = {sol->plan};
    if (flatmpc_problem_plan(parg, pres, ws->casadi_iw, ws->casadi_w, 0) != 0)
        sol->status = FLATMPC_NUMERICAL_FAILURE;
}
