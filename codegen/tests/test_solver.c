/*
 * test_solver.c -- C harness for the generated flatmpc solver (links libflatmpc_solver.a).
 *
 *   test_solver INPUT OUTPUT [REPEATS]
 *
 * INPUT: one solve per line, "warm eps_f x_tilde[6] vstar_rhs[FLATMPC_NV_ROWS]" (whitespace
 * separated), solved in order with one workspace, so a closed-loop trajectory recorded with warm
 * starts replays the same warm-start sequence. OUTPUT: one line per solve,
 * "status iterations qp_solves objective mu primal_residual dual_residual ns v0[3] x0[6]",
 * where ns is the best of REPEATS (default 1) timed calls of flatmpc_solve (CLOCK_MONOTONIC);
 * each repeat restores the workspace first, so every repeat starts from the same warm state.
 *
 * No heap allocation in the solve path: malloc/calloc/realloc/free are interposed (forwarded
 * to glibc's __libc_* entry points); any call while a solve runs aborts with exit code 3.
 * Compiled with -DFLATMPC_HARNESS_SELF_TEST it allocates inside that window on purpose, to
 * show the check is live. With -DFLATMPC_HARNESS_COUNT_HEAP (for CasADi's generated solver,
 * whose QP solver DAQP allocates) heap calls are counted instead and printed as "heap_calls N".
 * The harness also prints sizeof(flatmpc_workspace) on stderr.
 */
#define _POSIX_C_SOURCE 199309L
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <time.h>
#include <unistd.h>

#include "flatmpc_solver.h"

extern void *__libc_malloc(size_t size);
extern void *__libc_calloc(size_t n, size_t size);
extern void *__libc_realloc(void *ptr, size_t size);
extern void __libc_free(void *ptr);

static volatile int in_solve = 0;
static volatile long heap_calls = 0; /* counted with -DFLATMPC_HARNESS_COUNT_HEAP */

static void forbidden(const char *what) {
#ifdef FLATMPC_HARNESS_COUNT_HEAP
    (void)what;
    heap_calls += 1;
    return;
#endif
    static const char msg[] = "test_solver: heap call during flatmpc_solve: ";
    (void)!write(2, msg, sizeof(msg) - 1);
    (void)!write(2, what, strlen(what));
    (void)!write(2, "\n", 1);
    _exit(3);
}

void *malloc(size_t size) {
    if (in_solve) forbidden("malloc");
    return __libc_malloc(size);
}
void *calloc(size_t n, size_t size) {
    if (in_solve) forbidden("calloc");
    return __libc_calloc(n, size);
}
void *realloc(void *ptr, size_t size) {
    if (in_solve) forbidden("realloc");
    return __libc_realloc(ptr, size);
}
void free(void *ptr) {
    if (in_solve) forbidden("free");
    __libc_free(ptr);
}

static flatmpc_workspace ws, ws_saved; /* static storage: the solver needs nothing else */

static long long now_ns(void) {
    struct timespec t;
    clock_gettime(CLOCK_MONOTONIC, &t);
    return (long long)t.tv_sec * 1000000000LL + t.tv_nsec;
}

int main(int argc, char **argv) {
    if (argc < 3) {
        fprintf(stderr, "usage: %s INPUT OUTPUT [REPEATS]\n", argv[0]);
        return 2;
    }
    const int repeats = argc > 3 ? atoi(argv[3]) : 1;
    FILE *in = fopen(argv[1], "r");
    FILE *out = fopen(argv[2], "w");
    if (!in || !out || repeats < 1) {
        fprintf(stderr, "test_solver: cannot open %s or %s\n", argv[1], argv[2]);
        return 2;
    }
    fprintf(stderr, "workspace_bytes %zu\n", flatmpc_workspace_bytes());
    flatmpc_init(&ws);

    double x[FLATMPC_NX], v[FLATMPC_NV_ROWS], eps_f;
    int warm;
    flatmpc_solution sol;
    while (fscanf(in, "%d %lf", &warm, &eps_f) == 2) {
        for (int i = 0; i < FLATMPC_NX; ++i)
            if (fscanf(in, "%lf", &x[i]) != 1) return 2;
        for (int i = 0; i < FLATMPC_NV_ROWS; ++i)
            if (fscanf(in, "%lf", &v[i]) != 1) return 2;
        long long best = -1;
        memcpy(&ws_saved, &ws, sizeof(ws));
        for (int r = 0; r < repeats; ++r) {
            if (r > 0) memcpy(&ws, &ws_saved, sizeof(ws));
            in_solve = 1;
            const long long t0 = now_ns();
            flatmpc_solve(&ws, x, v, eps_f, warm, &sol);
#ifdef FLATMPC_HARNESS_SELF_TEST
            void *volatile leak = malloc(16);
            free(leak);
#endif
            const long long t1 = now_ns();
            in_solve = 0;
            if (best < 0 || t1 - t0 < best) best = t1 - t0;
        }
        fprintf(out, "%d %d %d %.17g %.17g %.17g %.17g %lld", sol.status, sol.iterations,
                sol.qp_solves, sol.objective, sol.mu, sol.primal_residual, sol.dual_residual, best);
        for (int i = 0; i < FLATMPC_NU; ++i) fprintf(out, " %.17g", sol.v0[i]);
        for (int i = 0; i < FLATMPC_NX; ++i) fprintf(out, " %.17g", sol.x0[i]);
        fprintf(out, "\n");
    }
    fclose(in);
    fclose(out);
#ifdef FLATMPC_HARNESS_COUNT_HEAP
    fprintf(stderr, "heap_calls %ld\n", heap_calls);
#endif
    return 0;
}
