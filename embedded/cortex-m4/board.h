/* board.h -- what startup.c offers the images: instruction ticks, stack use, semihosting. */
#ifndef FLATMPC_BOARD_H
#define FLATMPC_BOARD_H

#include <stdint.h>

void ticks_start(void);          /* SysTick free-running on the processor clock          */
uint64_t ticks_now(void);        /* SysTick ticks since ticks_start (wraps counted)       */
uint32_t stack_used_bytes(void); /* high-water mark of the main stack (painted at reset)  */
void semihost_write(const char *text);
void semihost_exit(int code);

#endif /* FLATMPC_BOARD_H */
