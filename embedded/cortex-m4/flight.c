/*
 * flight.c -- the smallest image that holds the solver and the controller step as an
 * application would: one static controller, one step per call. Its size (flash: .text,
 * .rodata, .data; RAM: .data, .bss) is the "solver plus step" of the embedded report; the
 * inputs are volatile so that nothing is optimised away.
 */
#include "board.h"
#include "flatmpc_step.h"

static flatmpc_controller controller;
volatile float flight_input[16];
volatile float flight_output[3];

int main(void) {
    float in[16];
    flatmpc_command cmd;
    for (int i = 0; i < 16; ++i) in[i] = flight_input[i];
    flatmpc_controller_init(&controller);
    flatmpc_controller_step(&controller, in, in + 6, in + 12, in[15], &cmd);
    flight_output[0] = cmd.T;
    flight_output[1] = cmd.phi;
    flight_output[2] = cmd.theta;
    return 0;
}
