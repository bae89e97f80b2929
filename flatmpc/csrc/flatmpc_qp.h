/*
 * flatmpc_qp.h -- dense dual active-set QP (Goldfarb-Idnani), allocation-free.
 *
 *     min_z 0.5 z' Hmu z   s.t.   A z <= b          (n = FLATMPC_NZ, m = FLATMPC_NC)
 *
 * This is the inner problem of the nominal tube MPC (eqs. 22-23 of the paper) for a fixed
 * ellipsoid multiplier mu: Hmu = H + mu L'L. There is no linear cost term, so the unconstrained
 * minimiser is z = 0 and the dual method starts there (cold) or from a given active set (warm).
 *
 * Factors (Goldfarb & Idnani 1983): with Hmu = Lc Lc' and the active normals N = [a_i'] (n, q),
 * (the caller puts any J with J' Hmu J = I in qp->J, e.g. Lc^{-T}, before a solve, qp->Hinv
 * NULL in double builds; or it sets qp->Hinv: range-space mode, below),
 *     J = Lc^{-T} Q,   Lc^{-1} N = Q [R; 0],   so that  J' Hmu J = I  and  J1 R = Hmu^{-1} N.
 * J1 = J[:, 0:q] spans the active normals, J2 = J[:, q:n] their Hmu-orthogonal complement.
 * Range-space mode (double builds, Hmu = H): with qp->Hinv = H^{-1} set instead of a J, only J1
 * is formed, from J2 J2' = H^{-1} - J1 J1': for a row a with d1 = J1' a, ||J2' a||^2 =
 * a' H^{-1} a - ||d1||^2, the primal direction J2 J2' a = H^{-1} a - J1 d1 and the column an add
 * appends to J1 is that direction over ||J2' a|| (what the reflection of J2 would give), so a
 * step costs O(n q) instead of O(n^2) and J2 is never stored. Its accuracy falls with the condition
 * of H (about 250 for the paper's design; tests/test_codegen.py checks one of 5e6).
 * The constraint rows are sparse (each touches one stage: 2 or 3 entries), scaled to unit
 * norm, and stored by groups that share their columns (flatmpc_rows).
 * Sizes are fixed at generation time by flatmpc_dims.h; nothing is allocated.
 */
#ifndef FLATMPC_QP_H
#define FLATMPC_QP_H

#include "flatmpc_dims.h"
#include "flatmpc_real.h"

typedef enum {
    FLATMPC_QP_OPTIMAL = 0,
    FLATMPC_QP_ITERATION_LIMIT = 1,
    FLATMPC_QP_INFEASIBLE = 2,   /* the polytope A z <= b is empty (dual unbounded) */
    FLATMPC_QP_CUTOFF = 3,       /* the dual objective passed the cutoff (a lower bound on the optimum) */
    FLATMPC_QP_LOWRANK_FAILED = 4 /* low-rank mode (mu > 0): a curvature or an empty polytope came out
                                     of rounding; the caller solves this QP on a factor of Hmu */
} flatmpc_qp_status;

/* Low-rank mode (double builds; -DFLATMPC_NO_LOWRANK leaves it out): qp->J stays a factor of H
 * (J' H J = I) with its active set, and the QP is solved for Hmu = H + mu L'L, L (6, n), through
 * 6 x 6 systems: with E = J' L' (n, 6; E1 its first q rows, E2 the rest) and
 * K = I / mu + E2' E2, a step of the dual method for a_p (d = J' a_p) is
 *     dw = -K^{-1} E2' d2,  d~ = d + E dw,  dz = -J2 d~2,  r = R^{-1} d~1,  tail = ||d2||^2 + dw' E2' d2
 * and the equality point on the active set (wb = R^{-T} b_W)
 *     w = K^{-1} E1' wb,  z = J1 wb - J2 E2 w,  u = -R^{-1} (wb + E1 w),  L z = w / mu,
 * so a change of mu keeps the active set and its factor (no refactorisation, no re-adds).
 * S = E2' E2 and M = J2 E2 are computed at each change of mu and then follow each add or drop
 * by a rank-1 term (the row of E and column of J that leave or join the null space); E2 itself
 * is never formed (flatmpc_ellipsoid). */
#if !defined(FLATMPC_SINGLE) && !defined(FLATMPC_NO_LOWRANK)
#define FLATMPC_LOWRANK
#endif

#ifdef FLATMPC_LOWRANK
/* The ellipsoid's data for low-rank mode: L (6, n) row-major, M0 = H^{-1} L' (n, 6) by columns
 * (column k at k n) and S0 = L H^{-1} L' (6, 6) row-major. J J' = H^{-1} for every factor of H,
 * so only the rows E1 = J1' L' of E are kept: E2' E2 = S0 - E1' E1, J2 E2 = M0 - J1 E1 and
 * E2' J2' a = M0' a - E1' J1' a, q rows where E2 had n - q. */
typedef struct {
    const flatmpc_real *L, *M0, *S0;
} flatmpc_ellipsoid;
#endif

/* A (m, n) with unit-norm rows, in G = FLATMPC_ROW_GROUPS groups of consecutive rows that
 * share at most W columns (e.g. the V* rows of one stage): group g holds rows
 * [start[g], start[g+1]), columns col[g W + k] and, for row start[g] + r, the values
 * val[W start[g] + k rows_g + r], k < W = FLATMPC_ROW_NNZ (padding: value 0). Within a group
 * A z is then a short dense product, contiguous over the rows. */
typedef struct {
    const int *start;    /* (G + 1,) */
    const int *col;      /* (G, W)   */
    const flatmpc_real *val;   /* (W m,)   */
    const int *group;    /* (m,): the group of each row */
} flatmpc_rows;

/* rows per block of the pruned scan for the most violated row (block_min_b), within a group;
 * 16 spent about 2% fewer instructions than 8 or 32 along closed-loop and infeasible states */
#define FLATMPC_SCAN_BLOCK 16

typedef struct {
    flatmpc_real J[FLATMPC_NZ * FLATMPC_NZ];  /* (n, n) column-major, J' Hmu J = I               */
    flatmpc_real R[FLATMPC_NZ * FLATMPC_NZ];  /* (n, n) column-major, leading (q, q) upper triang. */
    flatmpc_real z[FLATMPC_NZ];               /* (n,)  current primal point                       */
    flatmpc_real u[FLATMPC_NZ];               /* (q,)  multipliers of the active constraints >= 0 */
    flatmpc_real d[FLATMPC_NZ];               /* (n,)  scratch: J' a_p                            */
    flatmpc_real h[FLATMPC_NZ];               /* (n,)  scratch: J2 J2' a_p                        */
    flatmpc_real r[FLATMPC_NZ];               /* (q,)  scratch: R^{-1} d[0:q]                     */
    int active[FLATMPC_NZ];             /* (q,)  indices of the active constraints          */
    flatmpc_real tail;                  /* ||J2' a||^2 of the row in d (project)            */
    flatmpc_real full;                  /* ||J' a||^2 = a' Hmu^{-1} a of that row           */
#ifdef FLATMPC_LOWRANK
    const flatmpc_real *Hinv;           /* range-space mode (above) when not NULL: H^{-1} (n, n) */
    flatmpc_real a_val[FLATMPC_ROW_NNZ];/* the row in d (range-space mode): its values, columns */
    int a_col[FLATMPC_ROW_NNZ];
#endif
    flatmpc_real block_min_b[FLATMPC_NC / FLATMPC_SCAN_BLOCK + FLATMPC_ROW_GROUPS]; /* min b per block */
    flatmpc_real group_min_b[FLATMPC_ROW_GROUPS]; /* min b per row group                  */
    unsigned char is_active[FLATMPC_NC];/* (m,)  membership flags of the active set         */
    flatmpc_real objective;             /* 0.5 z' Hmu z = 0.5 ||J1' Hmu z||^2 of the current point */
    int q;                              /* number of active constraints                     */
    int iterations;                     /* add/drop steps of the last solve                 */
    int pending;                        /* the most violated row a solve with a larger tol
                                           stopped at, its violation below tol (-1: none, the
                                           point is optimal); flatmpc_qp_continue starts there */
#ifdef FLATMPC_LOWRANK
    flatmpc_real mu;                    /* low-rank mode when > 0 (see above)               */
    int e_valid;                        /* E's first q rows belong to the current J         */
    const flatmpc_ellipsoid *ell;       /* the ellipsoid of E (set with it)                  */
    int k_stale;                        /* K below lags S (refreshed at its next use)       */
    int sm_updates;                     /* rank-1 terms in S, M since computed; -1: none yet */
    flatmpc_real E[FLATMPC_NZ * FLATMPC_NX]; /* (n, 6) row-major: J' L', rows 0:q kept (E1)   */
    flatmpc_real S[FLATMPC_NX * FLATMPC_NX]; /* E2' E2 (6, 6)                                 */
    flatmpc_real M[FLATMPC_NX * FLATMPC_NZ]; /* J2 E2 (n, 6) by columns (column k at k n)     */
    flatmpc_real K[FLATMPC_NX * FLATMPC_NX]; /* Cholesky factor (lower, row-major) of I/mu + S */
    flatmpc_real dw[FLATMPC_NX];        /* scratch: dw of the step                          */
    flatmpc_real dt[FLATMPC_NZ];        /* scratch: d~1                                     */
    flatmpc_real ht[FLATMPC_NZ];        /* scratch: h + M dw = J2 d~2 = -dz                 */
#endif
} flatmpc_qp;

/* Per-block minima of b for the pruned scan of the most violated row: call once whenever b
 * changes, before the functions below. */
void flatmpc_qp_prepare(flatmpc_qp *qp, const flatmpc_rows *A, const flatmpc_real *b);

/* x' y for vectors of length len (four partial sums: vectorises without -ffast-math) */
flatmpc_real flatmpc_dot(const flatmpc_real *x, const flatmpc_real *y, int len);

/* a_i' z for row i of A */
flatmpc_real flatmpc_row_dot(const flatmpc_rows *A, int i, const flatmpc_real *z);

/* max(0, max_i a_i' z - b_i): the largest violation of A z <= b (a distance: unit rows) */
flatmpc_real flatmpc_max_violation(const flatmpc_rows *A, const flatmpc_real *b, const flatmpc_real *z);

/* Make the constraints warm (n_warm,) active (skipping linearly dependent ones) on the factor
 * in qp->J and set z, u to the equality-constrained solution on them; with drop_negative,
 * drop constraints until every multiplier is >= 0. Low-rank mode: mu starts at 0. */
void flatmpc_qp_start(flatmpc_qp *qp, const flatmpc_rows *A, const flatmpc_real *b, const int *warm,
                      int n_warm, int drop_negative);

/* The violation (a distance: unit rows) below which a point is optimal */
#ifdef FLATMPC_SINGLE
#define FLATMPC_QP_TOL FLATMPC_R(1e-6)
#else
#define FLATMPC_QP_TOL FLATMPC_R(1e-11)
#endif

/* Solve from the factor in qp->J; b: (m,). warm: (n_warm,) constraint indices to start from
 * (may be NULL when n_warm == 0). Objective cutoff: the dual method's objective 0.5 z' Hmu z
 * after each added constraint is the dual value at dual-feasible multipliers, a lower bound
 * on the optimum that never decreases; once it exceeds cutoff (INFINITY: never) the solve
 * stops with FLATMPC_QP_CUTOFF, z and u at that point (every active row tight, u >= 0).
 * tol: the largest violation left at FLATMPC_QP_OPTIMAL, FLATMPC_QP_TOL for the optimum; a
 * larger one stops early at a dual-feasible point whose violations are all below it (an
 * estimate: qp->pending its most violated row, which flatmpc_qp_continue with FLATMPC_QP_TOL
 * adds first). */
flatmpc_qp_status flatmpc_qp_solve(flatmpc_qp *qp, const flatmpc_rows *A, const flatmpc_real *b,
                                   const int *warm, int n_warm, int max_iter, flatmpc_real cutoff,
                                   flatmpc_real tol);

/* Solve again from the active set and factor already in qp (after flatmpc_qp_start with
 * drop_negative = 0, or after z, u were moved): restores a dual-feasible start first. */
flatmpc_qp_status flatmpc_qp_resume(flatmpc_qp *qp, const flatmpc_rows *A, const flatmpc_real *b,
                                    int max_iter, flatmpc_real cutoff, flatmpc_real tol);

/* Go on from the point a solve or resume left (dual feasible: its z, u and active set), e.g.
 * with a smaller tol; qp->iterations keeps counting (max_iter: of the whole solve). */
flatmpc_qp_status flatmpc_qp_continue(flatmpc_qp *qp, const flatmpc_rows *A, const flatmpc_real *b,
                                      int max_iter, flatmpc_real cutoff, flatmpc_real tol);

/* Sensitivity of the solution on the current active set to a low-rank change of the Hessian,
 * Hmu -> Hmu + delta U'U with U (k, n) row-major, k <= FLATMPC_NX: with M = J2 J2' U' (n, k),
 * Mu = R^{-1} J1' U' (q, k) and S = U M (k, k), the equality-constrained solution moves to
 *     z(delta) = z - delta M w,  u(delta) = u - delta Mu w,  w = (I + delta S)^{-1} U z.
 * (Woodbury on the KKT matrix.) Fills M and Mu by columns (column r of M at M + r n, of Mu at
 * Mu + r n: (k, n) row-major, contiguous for the updates) and S (k, k) row-major. */
void flatmpc_qp_sensitivity(const flatmpc_qp *qp, const flatmpc_real *U, int k, flatmpc_real *M, flatmpc_real *Mu,
                            flatmpc_real *S);

#ifdef FLATMPC_LOWRANK
/* Switch to Hmu = H + mu L'L on the current active set (qp->J a factor of H; E computed
 * on first use after flatmpc_qp_start) and leave z, u as they are; mu = 0 leaves low-rank mode. */
void flatmpc_qp_set_mu(flatmpc_qp *qp, const flatmpc_ellipsoid *ell, flatmpc_real mu);

/* The terms of the secular equation on the active set: S = E2' E2 (6, 6) row-major and
 * c = E1' R^{-T} b_W = L z at mu = 0, so that L z(mu) = (I + mu S)^{-1} c. */
void flatmpc_qp_secular_terms(flatmpc_qp *qp, const flatmpc_ellipsoid *ell, const flatmpc_real *b, flatmpc_real *S,
                              flatmpc_real *c);

/* The equality-constrained point on the active set at the current mu (no drops). */
void flatmpc_qp_equality(flatmpc_qp *qp, const flatmpc_real *b);
#endif

/* 1 if qp->z, qp->u solve the QP on their active set: no violation above FLATMPC_QP_TOL
 * outside it and all multipliers >= 0; else 0. */
int flatmpc_qp_is_optimal(flatmpc_qp *qp, const flatmpc_rows *A, const flatmpc_real *b);

#endif /* FLATMPC_QP_H */
