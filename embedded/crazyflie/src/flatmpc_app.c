/*
 * flatmpc_app.c -- the tube MPC of flatmpc (Algorithm 1, flatmpc_controller_step) onboard a
 * Crazyflie 2.x, as a firmware app with an out-of-tree controller (CONFIG_CONTROLLER_OOT).
 *
 * Two parts, so that the 1 kHz stabilizer loop never waits for a solve:
 *  - appMain, a low-priority task, runs one step every ts (the design's sampling time,
 *    0.2 s) from the onboard state estimate and the reference baked into gen/ (make gen):
 *        x = [x, vx, y, vy, z, vz] (m, m/s, world frame), psi = estimated yaw (rad)
 *        (T, phi, theta) = flatmpc_controller_step(x, x_ref[k], v_ref[k], psi)
 *    and stores the command: roll and pitch in degrees in the firmware's legacy convention
 *    (pitch inverted, as the radio's setpoints: see firmware_bridge/wire.py for the sign
 *    chain) and the thrust field F / newton_per_unit with F = mass T (firmware_bridge's
 *    ThrustMap, same defaults, parameters below).
 *  - controllerOutOfTree, called by the stabilizer at its rate, passes the latest command to
 *    the firmware's PID attitude loop (x, y, z modes disabled: attitude and thrust taken from
 *    the setpoint, yaw held at 0 absolute). While flatmpc.run is 0, or when the command is
 *    older than two periods (a stalled task), it is the plain PID controller with the
 *    commander's setpoint, so take-off, hover and landing use the usual commander.
 *
 * Parameters: flatmpc.run (0/1; 1 starts the reference at k = 0 from wherever the drone is:
 * hover at the reference's start first), flatmpc.mass (kg), flatmpc.nPerUnit (N per thrust
 * unit). Logs: flatmpc.k, flatmpc.status, flatmpc.fallback, flatmpc.solveUs, flatmpc.T.
 * Not flown: nothing here has been tried on a drone (README, "Onboard").
 */
#include <math.h>
#include <stdbool.h>
#include <stdint.h>
#include <string.h>

#include "FreeRTOS.h"
#include "app.h"
#include "controller.h"
#include "controller_pid.h"
#include "log.h"
#include "param.h"
#include "task.h"
#include "usec_time.h"

#define DEBUG_MODULE "FLATMPC"
#include "debug.h"

#include "flatmpc_reference.h"
#include "flatmpc_step.h"

#define MAX_THRUST_FIELD 60000.0f /* the firmware caps the thrust field here */
#define RAD_TO_DEG 57.29577951308232f

static flatmpc_controller mpc; /* solver workspace and last solution (static, ~19 KB) */

static state_t latest_state;   /* written by the stabilizer, read by the MPC task */
static struct {
    float thrust, roll_deg, pitch_deg;
    TickType_t tick;
    bool valid;
} command;

static uint8_t run;
static float mass_kg = 0.029f;                 /* firmware CF_MASS; weigh the drone */
static float newton_per_unit = 4 * 0.12f / 65535.0f; /* firmware >= 2025.09 (wire.py) */
static uint16_t log_k;
static uint8_t log_status, log_fallback;
static uint32_t log_solve_us;
static float log_T;

/* reference sample k; past the end the final state with v_ref = 0 (as TubeController) */
static void reference_at(int k, const float **x_ref, float v_ref[3]) {
    if (k < FLATMPC_REF_STEPS) {
        *x_ref = flatmpc_ref_x + 6 * k;
        memcpy(v_ref, flatmpc_ref_v + 3 * k, 3 * sizeof(float));
    } else {
        *x_ref = flatmpc_ref_x + 6 * FLATMPC_REF_STEPS;
        v_ref[0] = v_ref[1] = v_ref[2] = 0.0f;
    }
}

void appMain(void) {
    const TickType_t period = M2T((uint32_t)(1000.0 * flatmpc_step_ts() + 0.5));
    TickType_t wake = xTaskGetTickCount();
    bool started = false;
    int k = 0;
    DEBUG_PRINT("tube MPC ready, ts = %u ms, controller %u bytes\n", (unsigned)T2M(period),
                (unsigned)sizeof(mpc));
    for (;;) {
        vTaskDelayUntil(&wake, period);
        if (!run) {
            started = false;
            command.valid = false;
            continue;
        }
        if (!started) {
            flatmpc_controller_init(&mpc); /* cold start, compiled-in budget */
            k = 0;
            started = true;
        }
        state_t s;
        taskENTER_CRITICAL();
        s = latest_state;
        taskEXIT_CRITICAL();
        const float x[6] = {s.position.x, s.velocity.x, s.position.y,
                            s.velocity.y, s.position.z, s.velocity.z};
        const float psi = s.attitude.yaw / RAD_TO_DEG;
        const float *x_ref;
        float v_ref[3];
        reference_at(k, &x_ref, v_ref);
        flatmpc_command cmd;
        const uint64_t t0 = usecTimestamp();
        const int rc = flatmpc_controller_step(&mpc, x, x_ref, v_ref, psi, &cmd);
        log_solve_us = (uint32_t)(usecTimestamp() - t0);
        float thrust = rc < 0 ? 0.0f : mass_kg * cmd.T / newton_per_unit;
        thrust = thrust > MAX_THRUST_FIELD ? MAX_THRUST_FIELD : thrust < 0.0f ? 0.0f : thrust;
        taskENTER_CRITICAL();
        command.thrust = thrust;
        command.roll_deg = RAD_TO_DEG * cmd.phi;
        command.pitch_deg = -RAD_TO_DEG * cmd.theta; /* legacy (inverted) pitch of the firmware */
        command.tick = xTaskGetTickCount();
        command.valid = true;
        taskEXIT_CRITICAL();
        log_k = (uint16_t)k;
        log_status = (uint8_t)cmd.status;
        log_fallback = (uint8_t)cmd.fallback;
        log_T = cmd.T;
        if (k < FLATMPC_REF_STEPS) ++k;
    }
}

void controllerOutOfTreeInit(void) { controllerPidInit(); }

bool controllerOutOfTreeTest(void) { return controllerPidTest(); }

void controllerOutOfTree(control_t *control, const setpoint_t *setpoint, const sensorData_t *sensors,
                         const state_t *state, const stabilizerStep_t stabilizerStep) {
    taskENTER_CRITICAL();
    latest_state = *state;
    const bool fresh = run && command.valid &&
                       (xTaskGetTickCount() - command.tick) <= 2 * M2T((uint32_t)(1000.0 * flatmpc_step_ts()));
    setpoint_t sp = *setpoint;
    if (fresh) {
        sp.mode.x = sp.mode.y = sp.mode.z = modeDisable;
        sp.mode.roll = sp.mode.pitch = sp.mode.yaw = modeAbs;
        sp.mode.quat = modeDisable;
        sp.attitude.roll = command.roll_deg;
        sp.attitude.pitch = command.pitch_deg;
        sp.attitude.yaw = 0.0f;
        sp.thrust = command.thrust;
    }
    taskEXIT_CRITICAL();
    controllerPid(control, fresh ? &sp : setpoint, sensors, state, stabilizerStep);
}

PARAM_GROUP_START(flatmpc)
PARAM_ADD(PARAM_UINT8, run, &run)
PARAM_ADD(PARAM_FLOAT, mass, &mass_kg)
PARAM_ADD(PARAM_FLOAT, nPerUnit, &newton_per_unit)
PARAM_GROUP_STOP(flatmpc)

LOG_GROUP_START(flatmpc)
LOG_ADD(LOG_UINT16, k, &log_k)
LOG_ADD(LOG_UINT8, status, &log_status)
LOG_ADD(LOG_UINT8, fallback, &log_fallback)
LOG_ADD(LOG_UINT32, solveUs, &log_solve_us)
LOG_ADD(LOG_FLOAT, T, &log_T)
LOG_GROUP_STOP(flatmpc)
