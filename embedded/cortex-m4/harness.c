/*
 * harness.c -- runs a fixed set of solves and controller steps on the Cortex-M4F (QEMU
 * -M netduinoplus2 -icount shift=0) and prints, over semihosting, one line per record:
 *
 *     R idx status iterations qp_solves ticks w0 .. w5
 *
 * ticks: SysTick ticks of the call (processor clock; with -icount shift=0 one instruction is
 * one ns of virtual time, so instructions = ticks * 1e9 / f_clock, calibrated by the line
 *     C loop_instructions ticks
 * of a loop of known length); w0..w5: the float bit patterns (hex) of v*_0 (3) and, for a
 * controller step, T, phi, theta. Records (embedded_states.h, written by flatmpc.embedded):
 * kind 0 = cold flatmpc_solve of x~ (first 6 values), 1 = flatmpc_controller_step of
 * (x, x_ref, v_ref, psi), 2 = the same after flatmpc_controller_init (a new trajectory).
 * Last line: "S stack_bytes workspace_bytes controller_bytes", then "E".
 */
#include <stdint.h>
#include <string.h>

#include "board.h"
#include "embedded_states.h"
#include "flatmpc_step.h"
#include "flatmpc_step_data.h" /* eps_f and the V* right-hand side of the cold solves */

static flatmpc_controller controller;

static char *put_u64(char *p, uint64_t v) {
    char tmp[24];
    int n = 0;
    do {
        tmp[n++] = (char)('0' + (int)(v % 10u));
        v /= 10u;
    } while (v != 0u);
    while (n > 0) *p++ = tmp[--n];
    *p++ = ' ';
    return p;
}

static char *put_int(char *p, int v) {
    if (v < 0) {
        *p++ = '-';
        v = -v;
    }
    return put_u64(p, (uint64_t)v);
}

static char *put_hex(char *p, float f) {
    uint32_t bits;
    memcpy(&bits, &f, sizeof(bits));
    for (int k = 7; k >= 0; --k) *p++ = "0123456789abcdef"[(bits >> (4 * k)) & 0xFu];
    *p++ = ' ';
    return p;
}

/* 2 * n + 2 instructions: subs + bne per turn, plus the mov and the last fall-through */
static uint64_t calibrate(uint32_t n) {
    const uint64_t t0 = ticks_now();
    __asm volatile(
        "mov r0, %0\n"
        "1: subs r0, r0, #1\n"
        "bne 1b\n"
        :
        : "r"(n)
        : "r0", "cc");
    return ticks_now() - t0;
}

int main(void) {
    char line[160];
    ticks_start();
    {
        const uint32_t turns = 1000000u;
        char *p = line;
        *p++ = 'C';
        *p++ = ' ';
        p = put_u64(p, 2u * turns + 2u);
        p = put_u64(p, calibrate(turns));
        *p++ = '\n';
        *p = '\0';
        semihost_write(line);
    }
    flatmpc_controller_init(&controller);
    for (int r = 0; r < HARNESS_RECORDS; ++r) {
        const float *d = harness_data + (size_t)r * HARNESS_WIDTH;
        const int kind = harness_kind[r];
        flatmpc_command cmd;
        int status, iterations, qp_solves;
        float out[6] = {0.0f, 0.0f, 0.0f, 0.0f, 0.0f, 0.0f};
        uint64_t t0, t1;
        if (kind == 0) {
            flatmpc_solution *sol = &controller.sol;
            t0 = ticks_now();
            status = flatmpc_solve(&controller.ws, d, flatmpc_step_vstar_rhs, FLATMPC_R(FLATMPC_STEP_EPS_F),
                                   FLATMPC_COLD, sol);
            t1 = ticks_now();
            memcpy(out, sol->v0, sizeof(sol->v0));
        } else {
            if (kind == 2) flatmpc_controller_init(&controller);
            t0 = ticks_now();
            status = flatmpc_controller_step(&controller, d, d + 6, d + 12, d[15], &cmd);
            t1 = ticks_now();
            memcpy(out, cmd.v_nominal, sizeof(cmd.v_nominal));
            out[3] = cmd.T;
            out[4] = cmd.phi;
            out[5] = cmd.theta;
        }
        iterations = controller.sol.iterations;
        qp_solves = controller.sol.qp_solves;
        char *p = line;
        *p++ = 'R';
        *p++ = ' ';
        p = put_int(p, r);
        p = put_int(p, status);
        p = put_int(p, iterations);
        p = put_int(p, qp_solves);
        p = put_u64(p, t1 - t0);
        for (int k = 0; k < 6; ++k) p = put_hex(p, out[k]);
        *p++ = '\n';
        *p = '\0';
        semihost_write(line);
    }
    char *p = line;
    *p++ = 'S';
    *p++ = ' ';
    p = put_u64(p, stack_used_bytes());
    p = put_u64(p, sizeof(flatmpc_workspace));
    p = put_u64(p, sizeof(flatmpc_controller));
    *p++ = '\n';
    *p++ = 'E';
    *p++ = '\n';
    *p = '\0';
    semihost_write(line);
    return 0;
}
