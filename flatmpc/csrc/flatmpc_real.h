/*
 * flatmpc_real.h -- the one real-number type of the generated solver: the problem data
 * (flatmpc_data.h), the CasADi evaluations (flatmpc_casadi.c, casadi_real = flatmpc_real) and
 * the core all use flatmpc_real.
 *
 *     default            double  (host builds, bit-identical to the reference tests)
 *     -DFLATMPC_SINGLE   float   (single-precision FPUs, e.g. the Cortex-M4F of the Crazyflie;
 *                                 built with -Wdouble-promotion -Werror so that no double
 *                                 operation slips in)
 *
 * Literals in expressions go through FLATMPC_R() so that the float build never promotes.
 */
#ifndef FLATMPC_REAL_H
#define FLATMPC_REAL_H

#include <math.h>

#ifdef FLATMPC_SINGLE
typedef float flatmpc_real;
#define flatmpc_sqrt sqrtf
#define flatmpc_fabs fabsf
#define flatmpc_asin asinf
#define flatmpc_atan atanf
#define flatmpc_sin sinf
#define flatmpc_cos cosf
#else
typedef double flatmpc_real;
#define flatmpc_sqrt sqrt
#define flatmpc_fabs fabs
#define flatmpc_asin asin
#define flatmpc_atan atan
#define flatmpc_sin sin
#define flatmpc_cos cos
#endif

/* a literal (or constant expression) in flatmpc_real */
#define FLATMPC_R(x) ((flatmpc_real)(x))

/* max(acc, x) ignoring a NaN x like fmax, without fmax's library call on the Cortex-M4 */
static inline flatmpc_real flatmpc_max(flatmpc_real acc, flatmpc_real x) { return x > acc ? x : acc; }

#endif /* FLATMPC_REAL_H */
