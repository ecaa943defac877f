/*
 * hal_skeleton.c - where a real servo drive's drivers go.
 *
 * This file compiles and runs (SysTick clock, all inputs read as 0, the
 * command goes nowhere) so the firmware can be built and its timing tried
 * before the drivers exist.  Replace each TODO with the board's driver.
 *
 * Timing contract: hal_read_state(), hal_read_reference() (a module with
 * integral action) and hal_write_command() run inside the SysTick handler, once per sample time, at the highest priority.  Keep
 * them short and non-blocking: start conversions in the previous period
 * (or let the ADC be triggered by the PWM timer) and only fetch results
 * here.  main.c records the worst tick duration in fw_tick_max_cycles (a
 * static of SysTick_Handler: `print SysTick_Handler::fw_tick_max_cycles` in gdb).
 *
 * Fixed-point contract: every x[j] must be in the controller's Q format,
 * x[j] = value_j * 2^CTRL_Xj_FRAC_BITS, computed with integers only (the
 * image must not link any floating-point helper).  Precompute scale
 * factors offline as integer multipliers and shifts.
 *
 * A module with a TP observer (CTRL_NY > 0, a config with [sensors]) needs no
 * scaling and no speed estimate: hal_read_sensors() hands the tick the raw
 * encoder count and ADC code, <name>_observe() estimates the state from them
 * (main.c), and hal_read_state() is not called.
 */
#include <stdint.h>
#include "ctrl.h"
#include "board_if.h"
#include "fw.h"
#include "hal.h"
#include "pil_frame.h"
#include "pwm.h"

/* Last command applied; a debugger can watch it on the bench. */
static volatile int32_t hal_last_command;

/* ---- sensor drivers (TODO) ---------------------------------------------- */

#if CTRL_NY == 0
/*
 * Example: an incremental encoder in a timer's quadrature mode gives a
 * count; a position in rad in Q(f) is
 *     x = (int32_t)(((int64_t)count * POS_SCALE) >> POS_SHIFT)
 * with POS_SCALE / 2^POS_SHIFT = 2*pi / counts_per_rev * 2^f chosen offline.
 * A phase current from a 12-bit ADC code is
 *     x = (int32_t)(((int64_t)(code - ADC_ZERO) * CUR_SCALE) >> CUR_SHIFT).
 */
static int32_t read_sensor(uint32_t j)
{
    /* Fractional bits of each state input, in x order (from the manifest). */
    static const int8_t x_frac_bits[CTRL_NX] = CTRL_X_FRAC_BITS_INIT;
    /* TODO: return the latest sample of state j (encoder count, speed
     * estimate, ADC result) scaled to Q(x_frac_bits[j]). */
    (void)x_frac_bits[j];
    return 0;
}
#endif

#if CTRL_NY > 0
/* ---- raw sensor words of a module with a TP observer (TODO) --------------- */

/* The last estimate the command was computed from; a debugger can watch it. */
static volatile int32_t hal_last_estimate[CTRL_NX];

/*
 * The encoder's count: a timer in quadrature mode, homed at theta = 0 (the
 * count the observer's manifest "sensors" table describes: encoder_cpr
 * counts per motor revolution, gear_ratio), as a signed 32-bit word.  A
 * 16-bit timer is extended in software: add the signed difference of two
 * readings to a 32-bit count each tick.
 */
static int32_t read_encoder_count(void)
{
    /* TODO: read the quadrature timer's counter and extend it to 32 bits. */
    return 0;
}

/*
 * The current ADC's code, 0 .. 2^adc_bits - 1 with zero current at mid-scale
 * (`mid`, the observer's offset): the result of the conversion the PWM timer
 * triggered in this period.
 */
static int32_t read_adc_code(int32_t mid)
{
    /* TODO: read the ADC's data register (the injected channel of the phase
     * current shunt). */
    return mid;
}
#endif

/* ---- set-point source (TODO; integral action only) ---------------------- */

/*
 * The reference of a module with integral action (CTRL_NR words; r[0] =
 * theta_ref in Q(CTRL_R0_FRAC_BITS) rad).  Here it is a variable that the
 * application (a command interface, a trajectory generator running in the
 * main loop) or a debugger on the bench writes, already in Q format; it is
 * 0 after reset, so the drive holds theta = 0.  A 32-bit aligned store is
 * atomic on the Cortex-M4, so a writer at lower priority than SysTick never
 * hands the tick a torn word.  Typical sources and their integer scaling:
 *   - a position command from CAN/UART in encoder counts:
 *       r = (int32_t)(((int64_t)counts * POS_SCALE) >> POS_SHIFT)
 *     with the encoder's POS_SCALE / POS_SHIFT above;
 *   - a potentiometer on a 12-bit ADC spanning +-REF_SPAN rad:
 *       r = (int32_t)(((int64_t)(code - 2048) * REF_SCALE) >> REF_SHIFT)
 *     with REF_SCALE / 2^REF_SHIFT = REF_SPAN / 2048 * 2^CTRL_R0_FRAC_BITS.
 * Keep a step in the set-point within the range the module was generated for
 * (the manifest's "references"); a profile (ramp) avoids saturating u.
 * A debugger writes it on the bench (`set var hal_set_point[0] = ...`).
 */
#if CTRL_NY == 0
static volatile int32_t hal_set_point[CTRL_R_WORDS];
#endif

/* ---- actuator driver (TODO) --------------------------------------------- */

/*
 * Example: a voltage command u in Q(CTRL_U_FRAC_BITS) volts on an H bridge
 * with PWM period ARR counts and bus voltage VBUS (pwm.h, saturated to [0, ARR]):
 *     compare = pwm_compare(u, CTRL_U_FRAC_BITS, ARR, ARR_HALF_OVER_VBUS)
 *             = ARR/2 + (((int64_t)u * ARR_HALF_OVER_VBUS) >> CTRL_U_FRAC_BITS)
 * written to the timer's compare registers (centre-aligned PWM).
 */
static void pwm_apply(int32_t u)
{
    /* TODO: write the PWM compare registers / DAC. */
    hal_last_command = u;
}

/* ---- HAL interface ------------------------------------------------------ */
void hal_init(void)
{
    /* TODO: clocks and pins; encoder timer in quadrature mode; ADC
     * triggered by the PWM timer; PWM timer centre-aligned, outputs
     * disabled until the first command; watchdog. */
    uint32_t j;
#if defined(TPGEN_TICK_LIMIT) && (TPGEN_SEMIHOSTING == 0)
    /* A self-test build reports its end (fw_exit's EXIT frame) on the UART: it is
     * brought up here, at boot, the HAL's choice -- fw_exit() never initialises
     * it after the safe state.  A drive's own HAL decides what its pins are. */
    pil_uart_init();
#endif
    hal_last_command = 0;
#if CTRL_NY == 0
    for (j = 0u; j < (uint32_t)CTRL_R_WORDS; j++) {
        hal_set_point[j] = 0; /* hold theta = 0 until the set-point source writes */
    }
#endif
#if CTRL_NY > 0
    for (j = 0u; j < (uint32_t)CTRL_NX; j++) {
        hal_last_estimate[j] = 0;
    }
#endif
}

hal_clock_t hal_clock_source(void) { return HAL_CLOCK_SYSTICK; }

hal_event_t hal_wait_sample(void) { return HAL_EV_STOP; }

#if CTRL_NY == 0 /* an observer module reads the sensors instead */
void hal_read_state(int32_t *x, uint32_t nx)
{
    uint32_t j;
    for (j = 0u; (j < nx) && (j < (uint32_t)CTRL_NX); j++) {
        x[j] = read_sensor(j);
    }
}

void hal_read_reference(int32_t *r, uint32_t nr)
{
    /* TODO: replace hal_set_point by the board's set-point source (above). */
    uint32_t j;
    for (j = 0u; (j < nr) && (j < (uint32_t)CTRL_R_WORDS); j++) {
        r[j] = hal_set_point[j];
    }
}
#endif

#if CTRL_NY > 0
void hal_read_sensors(int32_t *y, uint32_t ny)
{
    /* y in the manifest's "measured" order: the state each word measures
     * (0: theta, the encoder; otherwise the current, the ADC). */
    static const uint8_t state[CTRL_NY] = CTRL_Y_STATE_INIT;
    static const int32_t offset[CTRL_NY] = CTRL_Y_OFFSET_INIT;
    uint32_t j;
    for (j = 0u; (j < ny) && (j < (uint32_t)CTRL_NY); j++) {
        y[j] = (state[j] == 0u) ? read_encoder_count() : read_adc_code(offset[j]);
    }
}

void hal_write_estimate(const int32_t *xhat, uint32_t nx)
{
    uint32_t j;
    for (j = 0u; (j < nx) && (j < (uint32_t)CTRL_NX); j++) {
        hal_last_estimate[j] = xhat[j];
    }
}
#endif

void hal_write_command(int32_t u)
{
    /* The controller saturates u already; clamp again to the manifest's
     * output range so a wrong module can never exceed the actuator limit. */
    int32_t v = u;
    if (v > CTRL_U_MAX_Q) {
        v = CTRL_U_MAX_Q;
    }
    if (v < CTRL_U_MIN_Q) {
        v = CTRL_U_MIN_Q;
    }
    pwm_apply(v);
}

void hal_safe_state(void)
{
    /* TODO: disable the PWM outputs / gate drivers (also called from the
     * fault handlers, so it must not rely on interrupts). */
    hal_last_command = 0;
}

int hal_exit_status(void) { return FW_EXIT_OK; }

void hal_idle(void)
{
    /* TODO: background work of the board's drivers (below every interrupt) */
}
