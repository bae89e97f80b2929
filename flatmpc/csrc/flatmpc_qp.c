/*
 * flatmpc_qp.c -- dense dual active-set QP (Goldfarb-Idnani) for the inner problem of the
 * nominal tube MPC (eqs. 22-23), see flatmpc_qp.h for the notation. C99, libm only.
 *
 * One iteration: pick the most violated constraint p (rows have unit norm); move along the
 * primal direction dz = -J2 J2' a_p and the dual direction du = -R^{-1} J1' a_p until either
 * a_p becomes active (full step: add p) or an active multiplier reaches zero (partial step:
 * drop it and try p again). If neither can happen the polytope is empty.
 */
#include "flatmpc_qp.h"

#include <math.h>
#include <string.h>

#define NZ FLATMPC_NZ
#define NC FLATMPC_NC

/* Tolerances (violations are distances: the rows of A have unit norm), per precision
 * (eps = 2.2e-16 double, 1.2e-7 float). A z - b rounds to ~1e-7 in float for the |z| ~ 1-3 of
 * feasible states; the violation tolerance is 1e-6, a few of those roundings: at 1e-5 the
 * float solution stopped with constraints the double one makes active and v*_0 moved by up to
 * 3e-3 m/s^2 (1e-6: 4e-4, measured on 2000 random states against the double build). The
 * dependence test compares squared norms (1e-7 ~ eps, i.e. directions 3e-4 apart), the
 * blocking test ~10 eps. */
#define QP_VIOLATION_TOL FLATMPC_QP_TOL   /* optimal when every violation (m) is below this (flatmpc_qp.h) */
#ifdef FLATMPC_SINGLE
#define QP_DEPENDENT_TOL FLATMPC_R(1e-7)  /* ||J2'a||^2 <= tol ||J'a||^2: a in span of actives */
#define QP_BLOCKING_TOL FLATMPC_R(1e-6)   /* only multipliers decreasing faster than this block */
#else
#define QP_DEPENDENT_TOL FLATMPC_R(1e-12)
#define QP_BLOCKING_TOL FLATMPC_R(1e-14)
#endif

/* column j of the column-major (n, n) matrix M */
#define COL(M, j) ((M) + (size_t)(j) * NZ)

#ifdef FLATMPC_LOWRANK
#define NX FLATMPC_NX
#ifndef FLATMPC_LOWRANK_REFRESH
#define FLATMPC_LOWRANK_REFRESH 24
#endif
/* K <- the Cholesky factor of I / mu + S (lower, row-major) */
static void lowrank_refresh(flatmpc_qp *qp) {
    flatmpc_real *K = qp->K;
    memcpy(K, qp->S, sizeof(qp->K));
    for (int a = 0; a < NX; ++a) K[a * NX + a] += FLATMPC_R(1.0) / qp->mu;
    qp->k_stale = 0;
    for (int i = 0; i < NX; ++i)
        for (int j = 0; j <= i; ++j) {
            flatmpc_real v = K[i * NX + j];
            for (int k = 0; k < j; ++k) v -= K[i * NX + k] * K[j * NX + k];
            K[i * NX + j] = i == j ? flatmpc_sqrt(flatmpc_max(v, FLATMPC_R(0.0))) : v / K[j * NX + j];
        }
}

/* x <- K^{-1} x (6,), K refreshed first if an add or drop changed S */
static void lowrank_solve(flatmpc_qp *qp, flatmpc_real *x) {
    if (qp->k_stale) lowrank_refresh(qp);
    const flatmpc_real *K = qp->K;
    for (int i = 0; i < NX; ++i) {
        for (int k = 0; k < i; ++k) x[i] -= K[i * NX + k] * x[k];
        x[i] /= K[i * NX + i];
    }
    for (int i = NX - 1; i >= 0; --i) {
        for (int k = i + 1; k < NX; ++k) x[i] -= K[k * NX + i] * x[k];
        x[i] /= K[i * NX + i];
    }
}

/* S += sign e e', M += sign J_j e' for e = E[j]: row j joins (+1) or leaves (-1) the null space */
static void lowrank_rank1(flatmpc_qp *qp, int j, flatmpc_real sign) {
    const flatmpc_real *e = qp->E + j * NX, *Jj = COL(qp->J, j);
    for (int a = 0; a < NX; ++a) {
        const flatmpc_real se = sign * e[a];
        for (int c = 0; c < NX; ++c) qp->S[a * NX + c] += se * e[c];
        flatmpc_real *Ma = qp->M + a * NZ;
        for (int i = 0; i < NZ; ++i) Ma[i] += se * Jj[i];
    }
    qp->k_stale = 1; /* K at its next use: drops often come in a row */
    qp->sm_updates += 1;
}

/* S, M from scratch on the current active set (K not refreshed): M = J2 E2 = M0 - J1 E1 and
 * S = E2' E2 = S0 - E1' E1 (J J' = H^{-1}, flatmpc_ellipsoid) */
static void lowrank_sm(flatmpc_qp *qp) {
    const flatmpc_ellipsoid *ell = qp->ell;
    for (int a = 0; a < NX; ++a) { /* M[:, a], summed in a local (registers) */
        flatmpc_real m[NZ];
        memcpy(m, ell->M0 + a * NZ, sizeof(m));
        for (int j = 0; j < qp->q; ++j) {
            const flatmpc_real *Jj = COL(qp->J, j), e = qp->E[j * NX + a];
            for (int i = 0; i < NZ; ++i) m[i] -= e * Jj[i];
        }
        memcpy(qp->M + a * NZ, m, sizeof(m));
        for (int c = a; c < NX; ++c) { /* symmetric */
            flatmpc_real v = ell->S0[a * NX + c];
            for (int j = 0; j < qp->q; ++j) v -= qp->E[j * NX + a] * qp->E[j * NX + c];
            qp->S[a * NX + c] = v;
            qp->S[c * NX + a] = v;
        }
    }
    qp->sm_updates = 0;
}

/* S, M are recomputed after FLATMPC_LOWRANK_REFRESH rank-1 terms (the downdates lose digits as
 * they accumulate), or when none has been computed since the last start */
static int lowrank_sm_stale(const flatmpc_qp *qp) {
    return qp->sm_updates < 0 || qp->sm_updates > FLATMPC_LOWRANK_REFRESH;
}

/* E[j] <- L J_j (row j of E = J' L') */
static void lowrank_e_row(flatmpc_qp *qp, int j) {
    for (int k = 0; k < NX; ++k) qp->E[j * NX + k] = flatmpc_dot(qp->ell->L + k * NZ, COL(qp->J, j), NZ);
}

/* E1 = J1' L', the rows of E that are kept (add_constraint and drop_constraint then keep them) */
static void lowrank_ensure_e(flatmpc_qp *qp, const flatmpc_ellipsoid *ell) {
    if (qp->e_valid) return;
    qp->ell = ell;
    for (int j = 0; j < qp->q; ++j) lowrank_e_row(qp, j);
    qp->e_valid = 1;
}
#endif

flatmpc_real flatmpc_dot(const flatmpc_real *x, const flatmpc_real *y, int len) {
    flatmpc_real s0 = FLATMPC_R(0.0), s1 = FLATMPC_R(0.0), s2 = FLATMPC_R(0.0), s3 = FLATMPC_R(0.0);
    int i = 0;
    for (; i + 4 <= len; i += 4) {
        s0 += x[i] * y[i];
        s1 += x[i + 1] * y[i + 1];
        s2 += x[i + 2] * y[i + 2];
        s3 += x[i + 3] * y[i + 3];
    }
    /* the 0-3 left over, in order, without a loop: a tail loop here made gcc -O3 (arm-none-eabi
     * 12) fail with -Werror=aggressive-loop-optimizations after constant propagation */
    const int rest = len - i;
    if (rest > 0) s0 += x[i] * y[i];
    if (rest > 1) s0 += x[i + 1] * y[i + 1];
    if (rest > 2) s0 += x[i + 2] * y[i + 2];
    return (s0 + s1) + (s2 + s3);
}

/* Rotate columns x, y of J by (c, s): x <- c x + s y, y <- -s x + c y. */
static void rotate_columns(flatmpc_real *x, flatmpc_real *y, flatmpc_real c, flatmpc_real s) {
    for (int i = 0; i < NZ; ++i) {
        const flatmpc_real xi = x[i], yi = y[i];
        x[i] = c * xi + s * yi;
        y[i] = -s * xi + c * yi;
    }
}

#define W FLATMPC_ROW_NNZ

flatmpc_real flatmpc_row_dot(const flatmpc_rows *A, int i, const flatmpc_real *z) {
    const int g = A->group[i], r0 = A->start[g], rows = A->start[g + 1] - r0;
    const flatmpc_real *val = A->val + (size_t)W * r0 + (i - r0);
    flatmpc_real s = FLATMPC_R(0.0);
    for (int k = 0; k < W; ++k) s += val[k * rows] * z[A->col[g * W + k]];
    return s;
}

flatmpc_real flatmpc_max_violation(const flatmpc_rows *A, const flatmpc_real *b, const flatmpc_real *z) {
    flatmpc_real worst = FLATMPC_R(0.0);
    for (int g = 0; g < FLATMPC_ROW_GROUPS; ++g) { /* group by group: short dense products */
        const int r0 = A->start[g], rows = A->start[g + 1] - r0;
        const flatmpc_real *val = A->val + (size_t)W * r0;
        flatmpc_real zg[W];
        for (int k = 0; k < W; ++k) zg[k] = z[A->col[g * W + k]];
        for (int r = 0; r < rows; ++r) {
            flatmpc_real s = -b[r0 + r];
            for (int k = 0; k < W; ++k) s += val[k * rows + r] * zg[k];
            worst = flatmpc_max(worst, s);
        }
    }
    return worst;
}

/* d <- J' a_i (n,), a_i sparse: its W entries read once, then one short product per column;
 * qp->tail = ||J2' a_i||^2 and qp->full = ||J' a_i||^2. Range-space mode: d[0:q] = J1' a_i only,
 * full = a_i' H^{-1} a_i and tail = full - ||d[0:q]||^2 (the row is kept for primal_direction) */
static void project(flatmpc_qp *qp, const flatmpc_rows *A, int i) {
    const int g = A->group[i], r0 = A->start[g], rows = A->start[g + 1] - r0;
    const flatmpc_real *val = A->val + (size_t)W * r0 + (i - r0);
    flatmpc_real a[W];
    int col[W];
    for (int k = 0; k < W; ++k) {
        a[k] = val[k * rows];
        col[k] = A->col[g * W + k];
    }
#ifdef FLATMPC_LOWRANK
    if (qp->Hinv) {
        const int q = qp->q;
        flatmpc_real full = FLATMPC_R(0.0), head = FLATMPC_R(0.0);
        for (int k = 0; k < W; ++k) {
            qp->a_val[k] = a[k];
            qp->a_col[k] = col[k];
            for (int l = 0; l < W; ++l) full += a[k] * a[l] * qp->Hinv[col[k] * NZ + col[l]];
        }
        for (int j = 0; j < q; ++j) {
            const flatmpc_real *Jj = COL(qp->J, j);
            flatmpc_real s = FLATMPC_R(0.0);
            for (int k = 0; k < W; ++k) s += a[k] * Jj[col[k]];
            qp->d[j] = s;
            head += s * s;
        }
        qp->full = full;
        qp->tail = full - head;
        return;
    }
#endif
    for (int j = 0; j < NZ; ++j) {
        const flatmpc_real *Jj = COL(qp->J, j);
        flatmpc_real s = FLATMPC_R(0.0);
        for (int k = 0; k < W; ++k) s += a[k] * Jj[col[k]];
        qp->d[j] = s;
    }
    qp->tail = flatmpc_dot(qp->d + qp->q, qp->d + qp->q, NZ - qp->q);
    qp->full = flatmpc_dot(qp->d, qp->d, NZ);
}

#ifdef FLATMPC_LOWRANK
/* out[k] = a_i' M[:, k] (NX,) for the columns of M (n, NX), column k at k n */
static void row_times_columns(const flatmpc_rows *A, int i, const flatmpc_real *M, flatmpc_real *out) {
    const int g = A->group[i], r0 = A->start[g], rows = A->start[g + 1] - r0;
    const flatmpc_real *val = A->val + (size_t)W * r0 + (i - r0);
    for (int k = 0; k < NX; ++k) {
        flatmpc_real s = FLATMPC_R(0.0);
        for (int e = 0; e < W; ++e) s += val[e * rows] * M[k * NZ + A->col[g * W + e]];
        out[k] = s;
    }
}
#endif

#define SCAN_BLOCK FLATMPC_SCAN_BLOCK

void flatmpc_qp_prepare(flatmpc_qp *qp, const flatmpc_rows *A, const flatmpc_real *b) {
    int blk = 0;
    for (int g = 0; g < FLATMPC_ROW_GROUPS; ++g) {
        flatmpc_real group_lo = INFINITY;
        for (int r0 = A->start[g]; r0 < A->start[g + 1]; r0 += SCAN_BLOCK, ++blk) {
            const int r1 = r0 + SCAN_BLOCK < A->start[g + 1] ? r0 + SCAN_BLOCK : A->start[g + 1];
            flatmpc_real lo = b[r0];
            for (int r = r0 + 1; r < r1; ++r) lo = b[r] < lo ? b[r] : lo;
            qp->block_min_b[blk] = lo;
            group_lo = lo < group_lo ? lo : group_lo;
        }
        qp->group_min_b[g] = group_lo;
    }
}

/* Index of the inactive constraint with the largest violation a_i'z - b_i (a distance: rows
 * have unit norm), or -1 if none exceeds QP_VIOLATION_TOL; ties go to the lowest index.
 * The rows of a group touch the same <= W entries z_g of z, so by Cauchy-Schwarz no row of a
 * block violates by more than ||z_g|| - min_block b: a block whose bound is below the current
 * worst (less the tolerance, which covers the rounding of the bound) cannot hold the answer and
 * is skipped unread, and a group whose bound with its smallest b is below it, block by block in
 * one test. Exact; it leaves most V* stages unread (their inputs are well inside V*). */
static int most_violated(flatmpc_qp *qp, const flatmpc_rows *A, const flatmpc_real *b) {
    int p = -1, blk = 0;
    flatmpc_real worst = QP_VIOLATION_TOL;
    for (int g = 0; g < FLATMPC_ROW_GROUPS; ++g) {
        const int r0 = A->start[g], rows = A->start[g + 1] - r0;
        const flatmpc_real *restrict val = A->val + (size_t)W * r0;
        flatmpc_real zg[W], norm2 = FLATMPC_R(0.0);
        for (int k = 0; k < W; ++k) {
            zg[k] = qp->z[A->col[g * W + k]];
            norm2 += zg[k] * zg[k];
        }
        const flatmpc_real norm = flatmpc_sqrt(norm2);
        if (norm - qp->group_min_b[g] < worst - QP_VIOLATION_TOL) { /* the group's blocks at once */
            blk += (rows + SCAN_BLOCK - 1) / SCAN_BLOCK;
            continue;
        }
        for (int c0 = 0; c0 < rows; c0 += SCAN_BLOCK, ++blk) {
            if (norm - qp->block_min_b[blk] < worst - QP_VIOLATION_TOL) continue;
            const int c1 = c0 + SCAN_BLOCK < rows ? c0 + SCAN_BLOCK : rows;
#ifdef FLATMPC_COMPACT_SCAN /* row by row: less code for a flash-limited target, the same row */
            for (int r = c0; r < c1; ++r) {
                flatmpc_real s = -b[r0 + r];
                for (int k = 0; k < W; ++k) s += val[k * rows + r] * zg[k];
                if (s > worst && !qp->is_active[r0 + r]) {
                    worst = s;
                    p = r0 + r;
                }
            }
#else
            /* the block's violations first (a branch-free loop that vectorises), then, only if
             * one beats the current worst, the search for it among the inactive rows */
            flatmpc_real sv[SCAN_BLOCK];
            int beats = 0; /* an OR of the comparisons with the current worst (vectorises) */
            if (c1 - c0 == SCAN_BLOCK) { /* a full block: a fixed trip count, no remainder */
                for (int r = 0; r < SCAN_BLOCK; ++r) {
                    flatmpc_real s = -b[r0 + c0 + r];
                    for (int k = 0; k < W; ++k) s += val[k * rows + c0 + r] * zg[k];
                    sv[r] = s;
                    beats |= s > worst;
                }
            } else {
                for (int r = c0; r < c1; ++r) {
                    flatmpc_real s = -b[r0 + r];
                    for (int k = 0; k < W; ++k) s += val[k * rows + r] * zg[k];
                    sv[r - c0] = s;
                    beats |= s > worst;
                }
            }
            if (!beats) continue;
            for (int r = c0; r < c1; ++r) {
                if (sv[r - c0] > worst && !qp->is_active[r0 + r]) {
                    worst = sv[r - c0];
                    p = r0 + r;
                }
            }
#endif
        }
    }
    return p;
}

/* h <- J2 d[q:n] = J2 J2' a (n,): minus the primal direction of the constraint in d (range-space
 * mode: H^{-1} a - J1 d[0:q]) */
static void primal_direction(flatmpc_qp *qp) {
    flatmpc_real h[NZ] = {FLATMPC_R(0.0)}; /* local: no aliasing with J, kept in registers */
#ifdef FLATMPC_LOWRANK
    if (qp->Hinv) {
        for (int k = 0; k < W; ++k) {
            const flatmpc_real *Hk = qp->Hinv + (size_t)qp->a_col[k] * NZ, c = qp->a_val[k];
            for (int i = 0; i < NZ; ++i) h[i] += c * Hk[i];
        }
        for (int j = 0; j < qp->q; ++j) {
            const flatmpc_real *Jj = COL(qp->J, j);
            const flatmpc_real c = qp->d[j];
            for (int i = 0; i < NZ; ++i) h[i] -= c * Jj[i];
        }
    } else
#endif
        for (int j = qp->q; j < NZ; ++j) {
            const flatmpc_real *Jj = COL(qp->J, j);
            const flatmpc_real c = qp->d[j];
            for (int i = 0; i < NZ; ++i) h[i] += c * Jj[i];
        }
    memcpy(qp->h, h, sizeof(h));
#ifdef FLATMPC_LOWRANK
    if (qp->mu > FLATMPC_R(0.0)) { /* ht = h + M dw = J2 d~2 */
        for (int k = 0; k < NX; ++k) {
            const flatmpc_real *Mk = qp->M + k * NZ, c = qp->dw[k];
            for (int i = 0; i < NZ; ++i) h[i] += c * Mk[i];
        }
        memcpy(qp->ht, h, sizeof(h));
    }
#endif
}

/* The new column q of J and of R for the row in d, with h = J2 d[q:n] already computed: one
 * Householder reflection of J[:, q:n] maps d[q:n] to (alpha, 0, ..., 0), then R[:, q] = d[0:q+1]
 * (R[q, q] > 0). With v = d[q:n] - alpha e_0 the reflection needs J[:, q:n] v = h - alpha J[:, q],
 * so the iteration's primal direction (h) saves its one (n, n - q) product. Range-space mode: the
 * reflection's first column, J_q = h / ||J2' a||, R[q, q] = ||J2' a|| (J2 is not kept). */
static void new_column(flatmpc_qp *qp) {
    flatmpc_real *d = qp->d;
    const int q = qp->q;
#ifdef FLATMPC_LOWRANK
    if (qp->Hinv) {
        const flatmpc_real norm = flatmpc_sqrt(qp->tail), inv = FLATMPC_R(1.0) / norm;
        flatmpc_real *Jq = COL(qp->J, q);
        for (int i = 0; i < NZ; ++i) Jq[i] = inv * qp->h[i];
        d[q] = norm;
        return;
    }
#endif
    flatmpc_real tail2 = FLATMPC_R(0.0);
    for (int j = q + 1; j < NZ; ++j) tail2 += d[j] * d[j];
    if (tail2 > FLATMPC_R(0.0)) {
        const flatmpc_real norm = flatmpc_sqrt(d[q] * d[q] + tail2);
        const flatmpc_real alpha = d[q] > FLATMPC_R(0.0) ? -norm : norm;
        const flatmpc_real beta = FLATMPC_R(1.0) / (alpha * (alpha - d[q])); /* 2 / v'v */
        flatmpc_real v[NZ], w[NZ];                                 /* v = d[q:n] - alpha e_0 */
        for (int j = q; j < NZ; ++j) v[j] = d[j];
        v[q] -= alpha;
        const flatmpc_real *Jq = COL(qp->J, q);
        for (int i = 0; i < NZ; ++i) w[i] = qp->h[i] - alpha * Jq[i]; /* w = J[:, q:n] v */
        for (int j = q; j < NZ; ++j) { /* J[:, q:n] <- J[:, q:n] (I - beta v v') */
            flatmpc_real *Jj = COL(qp->J, j);
            const flatmpc_real c = beta * v[j];
            for (int i = 0; i < NZ; ++i) Jj[i] -= c * w[i];
        }
        d[q] = alpha;
        for (int j = q + 1; j < NZ; ++j) d[j] = FLATMPC_R(0.0);
    }
    if (d[q] < FLATMPC_R(0.0)) { /* keep R's diagonal positive: flip column q of J with it */
        flatmpc_real *Jq = COL(qp->J, q);
        for (int i = 0; i < NZ; ++i) Jq[i] = -Jq[i];
        d[q] = -d[q];
    }
}

/* Append constraint `index` (its row in d, h = J2 d[q:n] computed) with its multiplier */
static void add_constraint(flatmpc_qp *qp, int index, flatmpc_real multiplier) {
    const int q = qp->q;
    new_column(qp);
    memcpy(COL(qp->R, q), qp->d, sizeof(flatmpc_real) * (size_t)(q + 1));
    qp->active[q] = index;
    qp->u[q] = multiplier;
    qp->is_active[index] = 1;
    qp->q = q + 1;
#ifdef FLATMPC_LOWRANK
    if (qp->e_valid) lowrank_e_row(qp, q); /* the row joining E1 */
    if (qp->sm_updates >= 0) lowrank_rank1(qp, q, -FLATMPC_R(1.0));
#endif
}

/* Remove the k-th active constraint: delete column k of R and restore the triangle with row
 * rotations, applying the same rotations to the columns of J1. */
static void drop_constraint(flatmpc_qp *qp, int k) {
    const int q = qp->q;
    qp->is_active[qp->active[k]] = 0;
    for (int j = k; j < q - 1; ++j) {
        memcpy(COL(qp->R, j), COL(qp->R, j + 1), sizeof(flatmpc_real) * (size_t)(j + 2));
        qp->active[j] = qp->active[j + 1];
        qp->u[j] = qp->u[j + 1];
    }
    for (int j = k; j < q - 1; ++j) {
        flatmpc_real *Rj = COL(qp->R, j);
        const flatmpc_real h = flatmpc_sqrt(Rj[j] * Rj[j] + Rj[j + 1] * Rj[j + 1]);
        if (h == FLATMPC_R(0.0)) continue;
        const flatmpc_real c = Rj[j] / h, s = Rj[j + 1] / h;
        for (int col = j; col < q - 1; ++col) {
            flatmpc_real *Rc = COL(qp->R, col);
            const flatmpc_real x = Rc[j], y = Rc[j + 1];
            Rc[j] = c * x + s * y;
            Rc[j + 1] = -s * x + c * y;
        }
        rotate_columns(COL(qp->J, j), COL(qp->J, j + 1), c, s);
#ifdef FLATMPC_LOWRANK
        for (int k = 0; k < NX; ++k) {
            flatmpc_real *e = qp->E + j * NX;
            const flatmpc_real x = e[k], y = e[NX + k];
            e[k] = c * x + s * y;
            e[NX + k] = -s * x + c * y;
        }
#endif
    }
    qp->q = q - 1;
#ifdef FLATMPC_LOWRANK
    if (qp->sm_updates >= 0) lowrank_rank1(qp, q - 1, FLATMPC_R(1.0));
#endif
}

/* r <- R^{-1} src[0:q]  (upper triangular back substitution) */
static void solve_r(flatmpc_qp *qp, const flatmpc_real *src) {
    flatmpc_real *restrict r = qp->r;
    memcpy(r, src, sizeof(flatmpc_real) * (size_t)qp->q);
    for (int i = qp->q - 1; i >= 0; --i) { /* column-oriented: contiguous axpys on R[:, i] */
        const flatmpc_real *restrict Ri = COL(qp->R, i);
        const flatmpc_real ri = r[i] / Ri[i];
        r[i] = ri;
        for (int k = 0; k < i; ++k) r[k] -= ri * Ri[k];
    }
}

/* z, u of the equality-constrained problem on the current active set,
 *   w = R^{-T} b_W,  z = J1 w,  u = -R^{-1} w;
 * with drop_negative, the most negative multiplier is dropped until all are >= 0 (a valid
 * dual-feasible start for the active-set iteration). */
static void equality_point(flatmpc_qp *qp, const flatmpc_real *b, int drop_negative) {
    for (;;) {
        const int q = qp->q;
        flatmpc_real *w = qp->d;
        for (int i = 0; i < q; ++i) {
            const flatmpc_real *Ri = COL(qp->R, i);
            w[i] = (b[qp->active[i]] - flatmpc_dot(Ri, w, i)) / Ri[i];
        }
#ifdef FLATMPC_LOWRANK
        if (qp->mu > FLATMPC_R(0.0)) { /* z = J1 wb - J2 E2 w6, u = -R^{-1} (wb + E1 w6) */
            flatmpc_real w6[NX] = {FLATMPC_R(0.0)}, coef[NZ];
            for (int j = 0; j < q; ++j)
                for (int k = 0; k < NX; ++k) w6[k] += qp->E[j * NX + k] * w[j];
            lowrank_solve(qp, w6);
            for (int j = 0; j < q; ++j) {
                const flatmpc_real *e = qp->E + j * NX;
                flatmpc_real v = w[j];
                for (int k = 0; k < NX; ++k) v += e[k] * w6[k];
                coef[j] = v;
            }
            memset(qp->z, 0, sizeof(qp->z));
            for (int j = 0; j < q; ++j) {
                const flatmpc_real *Jj = COL(qp->J, j);
                for (int i = 0; i < NZ; ++i) qp->z[i] += w[j] * Jj[i];
            }
            for (int k = 0; k < NX; ++k) {
                const flatmpc_real *Mk = qp->M + k * NZ;
                for (int i = 0; i < NZ; ++i) qp->z[i] -= w6[k] * Mk[i];
            }
            solve_r(qp, coef);
            qp->objective = FLATMPC_R(0.0); /* 0.5 z' Hmu z = -0.5 u' b_W */
            for (int i = 0; i < q; ++i) qp->objective += FLATMPC_R(0.5) * qp->r[i] * b[qp->active[i]];
        } else
#endif
        {
            qp->objective = FLATMPC_R(0.5) * flatmpc_dot(w, w, q); /* z = J1 w, J1' Hmu J1 = I */
            memset(qp->z, 0, sizeof(qp->z));
            for (int j = 0; j < q; ++j) {
                const flatmpc_real *Jj = COL(qp->J, j);
                for (int i = 0; i < NZ; ++i) qp->z[i] += w[j] * Jj[i];
            }
            solve_r(qp, qp->d);
        }
        int worst = -1;
        flatmpc_real most_negative = FLATMPC_R(0.0);
        for (int i = 0; i < q; ++i) {
            qp->u[i] = -qp->r[i];
            if (qp->u[i] < most_negative) {
                most_negative = qp->u[i];
                worst = i;
            }
        }
        if (worst < 0 || !drop_negative) return;
        drop_constraint(qp, worst);
    }
}

void flatmpc_qp_start(flatmpc_qp *qp, const flatmpc_rows *A, const flatmpc_real *b, const int *warm,
                      int n_warm, int drop_negative) {
    qp->q = 0;
    qp->iterations = 0;
    qp->pending = -1;
    qp->objective = FLATMPC_R(0.0);
#ifdef FLATMPC_LOWRANK
    qp->mu = FLATMPC_R(0.0);
    qp->e_valid = 0; /* E = J' L' when first needed (set_mu, secular_terms), then kept */
    qp->sm_updates = -1; /* S, M from the first set_mu on, then kept */
#endif
    memset(qp->z, 0, sizeof(qp->z));
    memset(qp->is_active, 0, sizeof(qp->is_active));
    for (int k = 0; k < n_warm && qp->q < NZ; ++k) {
        project(qp, A, warm[k]);
        if (qp->tail > QP_DEPENDENT_TOL * qp->full) {
            primal_direction(qp);
            add_constraint(qp, warm[k], FLATMPC_R(0.0));
        }
    }
    if (qp->q > 0) equality_point(qp, b, drop_negative);
}

/* The dual active-set iteration from a dual-feasible state (see the file comment). A step t
 * along dz = -h raises the objective by t tail (up + t / 2) (z' Hmu dz = up tail by
 * stationarity, dz' Hmu dz = tail), up the multiplier of p before the step. */
static flatmpc_qp_status iterate(flatmpc_qp *qp, const flatmpc_rows *A, const flatmpc_real *b, int max_iter,
                                 flatmpc_real cutoff, flatmpc_real tol) {
    for (;;) {
        int p = qp->pending;
        qp->pending = -1;
        if (p < 0) p = most_violated(qp, A, b);
        if (p < 0) return FLATMPC_QP_OPTIMAL;

        flatmpc_real slack = flatmpc_row_dot(A, p, qp->z) - b[p]; /* > 0: violation of a_p' z <= b_p */
        if (slack <= tol) { /* an estimate (tol > QP_VIOLATION_TOL) ends here */
            qp->pending = p;
            return FLATMPC_QP_OPTIMAL;
        }
        flatmpc_real up = FLATMPC_R(0.0);                         /* multiplier accumulated for p      */
        for (;;) {
            if (++qp->iterations > max_iter) return FLATMPC_QP_ITERATION_LIMIT;
            project(qp, A, p);
            const int q = qp->q;
            const flatmpc_real tail0 = qp->tail; /* ||J2' a_p||^2 */
            const int has_primal = tail0 > QP_DEPENDENT_TOL * qp->full;
            flatmpc_real tail = tail0;
#ifdef FLATMPC_LOWRANK
            if (qp->mu > FLATMPC_R(0.0)) { /* the low-rank step (flatmpc_qp.h) */
                flatmpc_real lh[NX], *dw = qp->dw; /* E2' d2 = M0' a_p - E1' d1 */
                row_times_columns(A, p, qp->ell->M0, lh);
                for (int j = 0; j < q; ++j)
                    for (int k = 0; k < NX; ++k) lh[k] -= qp->E[j * NX + k] * qp->d[j];
                memcpy(dw, lh, sizeof(lh));
                lowrank_solve(qp, dw);
                for (int k = 0; k < NX; ++k) dw[k] = -dw[k];
                for (int k = 0; k < NX; ++k) tail += lh[k] * dw[k];
                for (int j = 0; j < q; ++j) {
                    const flatmpc_real *e = qp->E + j * NX;
                    flatmpc_real v = qp->d[j];
                    for (int k = 0; k < NX; ++k) v += e[k] * dw[k];
                    qp->dt[j] = v;
                }
                if (has_primal && !(tail > FLATMPC_R(0.0))) return FLATMPC_QP_LOWRANK_FAILED;
                solve_r(qp, qp->dt);
            } else
#endif
                solve_r(qp, qp->d);
            const flatmpc_real t_full = has_primal ? slack / tail : INFINITY;
            flatmpc_real t_part = INFINITY;
            int blocking = -1;
            for (int k = 0; k < q; ++k) {
                if (qp->r[k] > QP_BLOCKING_TOL && qp->u[k] / qp->r[k] < t_part) {
                    t_part = qp->u[k] / qp->r[k];
                    blocking = k;
                }
            }
            if (!has_primal && blocking < 0) {
#ifdef FLATMPC_LOWRANK
                if (qp->mu > FLATMPC_R(0.0)) return FLATMPC_QP_LOWRANK_FAILED; /* found at mu = 0 first */
#endif
                return FLATMPC_QP_INFEASIBLE;
            }
            const flatmpc_real t = t_full < t_part ? t_full : t_part;
            for (int k = 0; k < q; ++k) qp->u[k] -= t * qp->r[k];
            if (has_primal) { /* z += t dz with dz = -J2 d2 = -h */
                primal_direction(qp);
#ifdef FLATMPC_LOWRANK
                const flatmpc_real *dz = qp->mu > FLATMPC_R(0.0) ? qp->ht : qp->h;
#else
                const flatmpc_real *dz = qp->h;
#endif
                for (int i = 0; i < NZ; ++i) qp->z[i] -= t * dz[i];
                slack -= t * tail;
                qp->objective += t * tail * (up + FLATMPC_R(0.5) * t);
            }
            up += t;
            if (t_full <= t_part) {
                add_constraint(qp, p, up);
                if (qp->objective > cutoff) return FLATMPC_QP_CUTOFF;
                break;
            }
            drop_constraint(qp, blocking);
        }
    }
}

void flatmpc_qp_sensitivity(const flatmpc_qp *qp, const flatmpc_real *U, int k, flatmpc_real *M, flatmpc_real *Mu,
                            flatmpc_real *S) {
    const int q = qp->q;
    flatmpc_real E[FLATMPC_NX][FLATMPC_NZ]; /* E[r] = J' u_r for the rows u_r of U */
#ifdef FLATMPC_LOWRANK
    if (qp->Hinv) { /* range-space mode: E[r][0:q] = J1' u_r, M[r] = H^{-1} u_r - J1 E[r][0:q] */
        for (int r = 0; r < k; ++r) {
            const flatmpc_real *ur = U + (size_t)r * NZ;
            flatmpc_real *Mr = M + (size_t)r * NZ;
            for (int i = 0; i < NZ; ++i) Mr[i] = flatmpc_dot(qp->Hinv + (size_t)i * NZ, ur, NZ);
            for (int j = 0; j < q; ++j) {
                const flatmpc_real *Jj = COL(qp->J, j);
                E[r][j] = flatmpc_dot(Jj, ur, NZ);
                for (int i = 0; i < NZ; ++i) Mr[i] -= E[r][j] * Jj[i];
            }
        }
    } else
#endif
    {
        memset(M, 0, sizeof(flatmpc_real) * (size_t)(NZ * k));
        for (int j = 0; j < NZ; ++j) { /* column j of J read once for all k rows */
            const flatmpc_real *Jj = COL(qp->J, j);
            for (int r = 0; r < k; ++r) E[r][j] = flatmpc_dot(Jj, U + (size_t)r * NZ, NZ);
            if (j < q) continue;
            for (int r = 0; r < k; ++r) { /* M[r] = J2 (J2' u_r): contiguous axpys */
                flatmpc_real *Mr = M + (size_t)r * NZ;
                for (int i = 0; i < NZ; ++i) Mr[i] += E[r][j] * Jj[i];
            }
        }
    }
    for (int r = 0; r < k; ++r) { /* Mu[r] = R^{-1} (J1' u_r), column-oriented as solve_r */
        flatmpc_real *x = Mu + (size_t)r * NZ;
        memcpy(x, E[r], sizeof(flatmpc_real) * (size_t)q);
        for (int i = q - 1; i >= 0; --i) {
            const flatmpc_real *Ri = COL(qp->R, i);
            x[i] /= Ri[i];
            for (int l = 0; l < i; ++l) x[l] -= x[i] * Ri[l];
        }
        for (int c = 0; c < k; ++c) S[r * k + c] = flatmpc_dot(U + (size_t)r * NZ, M + (size_t)c * NZ, NZ);
    }
}

int flatmpc_qp_is_optimal(flatmpc_qp *qp, const flatmpc_rows *A, const flatmpc_real *b) {
    for (int k = 0; k < qp->q; ++k)
        if (qp->u[k] < FLATMPC_R(0.0)) return 0;
    return most_violated(qp, A, b) < 0;
}

flatmpc_qp_status flatmpc_qp_solve(flatmpc_qp *qp, const flatmpc_rows *A, const flatmpc_real *b,
                                   const int *warm, int n_warm, int max_iter, flatmpc_real cutoff,
                                   flatmpc_real tol) {
    flatmpc_qp_start(qp, A, b, warm, n_warm, 1);
    return iterate(qp, A, b, max_iter, cutoff, tol);
}

flatmpc_qp_status flatmpc_qp_resume(flatmpc_qp *qp, const flatmpc_rows *A, const flatmpc_real *b,
                                    int max_iter, flatmpc_real cutoff, flatmpc_real tol) {
    qp->iterations = 0;
    qp->pending = -1;
    if (qp->q > 0) equality_point(qp, b, 1);
    return iterate(qp, A, b, max_iter, cutoff, tol);
}

flatmpc_qp_status flatmpc_qp_continue(flatmpc_qp *qp, const flatmpc_rows *A, const flatmpc_real *b,
                                      int max_iter, flatmpc_real cutoff, flatmpc_real tol) {
    return iterate(qp, A, b, max_iter, cutoff, tol);
}

#ifdef FLATMPC_LOWRANK
void flatmpc_qp_set_mu(flatmpc_qp *qp, const flatmpc_ellipsoid *ell, flatmpc_real mu) {
    if (mu > FLATMPC_R(0.0)) lowrank_ensure_e(qp, ell);
    qp->mu = mu;
    if (mu <= FLATMPC_R(0.0)) return;
    /* S and M do not depend on mu: kept by rank-1 terms since the last full computation */
    if (lowrank_sm_stale(qp)) lowrank_sm(qp);
    lowrank_refresh(qp);
}

void flatmpc_qp_secular_terms(flatmpc_qp *qp, const flatmpc_ellipsoid *ell, const flatmpc_real *b, flatmpc_real *S,
                              flatmpc_real *c) {
    lowrank_ensure_e(qp, ell);
    const int q = qp->q;
    flatmpc_real wb[NZ];
    for (int i = 0; i < q; ++i) {
        const flatmpc_real *Ri = COL(qp->R, i);
        wb[i] = (b[qp->active[i]] - flatmpc_dot(Ri, wb, i)) / Ri[i];
    }
    for (int k = 0; k < NX; ++k) c[k] = FLATMPC_R(0.0);
    for (int j = 0; j < q; ++j) {
        const flatmpc_real *e = qp->E + j * NX;
        for (int k = 0; k < NX; ++k) c[k] += e[k] * wb[j];
    }
    /* S = E2' E2 is the one the next set_mu uses (kept by rank-1 terms, or computed here with
     * M, which set_mu then does not compute again) */
    if (lowrank_sm_stale(qp)) lowrank_sm(qp);
    memcpy(S, qp->S, sizeof(qp->S));
}

void flatmpc_qp_equality(flatmpc_qp *qp, const flatmpc_real *b) { equality_point(qp, b, 0); }
#endif
