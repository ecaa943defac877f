/*
 * main.c - control loop around the generated controller module.
 *
 * control_tick() = read state (and reference) (HAL) -> <name>_step() -> write
 * u (HAL).
 *
 * A module with a TP observer (CTRL_NY > 0, ctrl.h) reads no state: its tick
 * (observer_tick) reads the raw sensor words y_k (encoder count, ADC code),
 * writes the command u_k computed at the previous tick (one computation
 * delay) with the estimate x_hat_k it was computed from, then runs
 * x_hat_{k+1} = <name>_observe(x_hat_k, u_k, y_k) and u_{k+1} =
 * <name>_step(x_hat_{k+1}) for the next tick: the order of SIL
 * (tpgen/verify/observer_loop.py).  The first tick of a session starts from
 * x_hat_0 = the measured states' words of y_0 (integer scaling of the glue's
 * CTRL_Y_*_INIT), 0 in the estimated ones, and u_0 = <name>_step(x_hat_0).
 *
 * Clocking (hal_clock_source()):
 *  - HAL_CLOCK_SYSTICK: SysTick fires every CTRL_SAMPLE_PERIOD_NS and its
 *    handler runs control_tick(); main() sleeps in WFI.  This is the build
 *    for a real drive (hal_skeleton.c).
 *  - HAL_CLOCK_HOST (PIL/HIL, hal_pil_uart.c): the host is the clock.  Every
 *    STEP frame received on the UART triggers exactly one control_tick(), so
 *    a run is bit-exact and independent of emulator speed.  SysTick is not
 *    started.  A HELLO frame starts a session (HAL_EV_START: the controller
 *    is initialised again).  With semihosting, a STOP frame ends the run and
 *    main() returns the HAL's exit status, which startup.c reports; without,
 *    the HAL answers STOP and waits for the next session.
 *
 * control_tick() also measures <name>_step with the DWT cycle counter
 * (fw_step_cycles), where it runs (fw_cycle_counter, checked at boot); with an
 * observer, <name>_observe and <name>_step together, after the command is
 * written (so the reply of tick k carries the cycles of tick k - 1's; tick 0's
 * those of the first step).
 *
 * The fallback clock: a board whose clock did not come up runs on its fallback
 * (board_clock_hz() != BOARD_SYSCLK_HZ; the STM32F4's 16 MHz HSI).  When tpgen
 * found the tick over its budget there (CTRL_FALLBACK_TICK_OK 0 in tpgen_glue.h,
 * tpgen.target.firmware.fallback_timing), the SysTick-clocked loop does not
 * start: the actuator stays in its safe state and fw_exit() reports
 * FW_EXIT_FALLBACK_CLOCK.  A host-clocked (PIL/HIL) image is not affected.
 *
 * The names of the module (<name>_state_t, <name>_init, <name>_step,
 * <NAME>_NX) come from the generated tpgen_glue.h as CTRL_* macros.  A module
 * with integral action also takes a reference r (CTRL_NR words, read with
 * hal_read_reference()); ctrl.h makes CTRL_STEP_CALL(st, x, r) the call for
 * both kinds (a regulation module: CTRL_NR 0, r not read and not passed).
 */
#include <stdint.h>
#include "ctrl.h"
#include "board_if.h"
#include "fault.h"
#include "fw.h"
#include "hal.h"

/* SysTick periods of the sample time at the board's clock and at its fallback
 * clock, integer arithmetic; both must fit the 24-bit reload.  The check is done
 * by the preprocessor (its arithmetic is uintmax_t, 64 bits) with the same rule. */
#define SYSTICK_TICKS_AT(hz) \
    ((uint32_t)((((uint64_t)(hz) * CTRL_SAMPLE_PERIOD_NS) + 500000000u) / 1000000000u))
#define SYSTICK_TICKS          SYSTICK_TICKS_AT(BOARD_SYSCLK_HZ)
#define SYSTICK_TICKS_FALLBACK SYSTICK_TICKS_AT(BOARD_FALLBACK_HZ)
#define SYSTICK_TICKS_PP(hz) ((((hz) * CTRL_SAMPLE_PERIOD_NS) + 500000000u) / 1000000000u)
#if (SYSTICK_TICKS_PP(BOARD_SYSCLK_HZ) < 2u) || \
    ((SYSTICK_TICKS_PP(BOARD_SYSCLK_HZ) - 1u) > SYST_MAX_RELOAD)
#error "systick_reload_fits_24_bits: the sample time is not 2 .. 2^24 SysTick periods"
#endif
#ifndef CTRL_FALLBACK_TICK_OK
#error "tpgen_glue.h: no CTRL_FALLBACK_TICK_OK (a glue header of an older tpgen): rebuild"
#endif
#ifndef FW_EXIT_FALLBACK_CLOCK
/* Until fw.h lists it: the tick does not fit the fallback clock (see above). */
#define FW_EXIT_FALLBACK_CLOCK 9
#endif
#if (SYSTICK_TICKS_PP(BOARD_FALLBACK_HZ) < 2u) || \
    ((SYSTICK_TICKS_PP(BOARD_FALLBACK_HZ) - 1u) > SYST_MAX_RELOAD)
#error "systick_fallback_reload_fits_24_bits: the sample time is not 2 .. 2^24 periods of the fallback clock"
#endif

static uint32_t systick_ticks; /* periods per sample at the clock in use */

static CTRL_STATE_T ctrl_state;
static int32_t ctrl_x[CTRL_NX];
#if CTRL_NY == 0
static int32_t ctrl_r[CTRL_R_WORDS]; /* the reference; unused when CTRL_NR is 0 */
#elif CTRL_NR > 0
#error "observer_without_integral_action: the observer tick does not take a reference"
#endif

volatile uint32_t fw_tick_count;      /* ticks run so far (fw.h)           */
volatile uint32_t fw_step_cycles;     /* DWT cycles of the last step (fw.h) */
uint32_t fw_cycle_counter;            /* 1: the DWT cycle counter runs      */

#if CTRL_NY > 0
static int32_t ctrl_y[CTRL_NY];  /* the raw sensor words of this sample          */
static int32_t ctrl_u_next;      /* u_{k+1}: computed at tick k, applied at k + 1 */
static uint32_t ctrl_primed;     /* 0: no sample since the session started       */

/* The controller's word of the state sensor word j measures:
 * floor((d * scale + 2^(shift-1)) / 2^shift), d = clamp(raw) - offset, saturated
 * to int32.  |d * scale| + 2^(shift-1) < 2^62 (tpgen.target.firmware
 * .sensor_scaling), so the sum with the bias 2^62 lies in (0, 2^63): computed
 * modulo 2^64 in unsigned arithmetic, it is exact, and the shift is of an
 * unsigned value. */
static int32_t sensor_word(uint32_t j, int32_t raw)
{
    static const int32_t raw_min[CTRL_NY] = CTRL_Y_RAW_MIN_INIT;
    static const int32_t raw_max[CTRL_NY] = CTRL_Y_RAW_MAX_INIT;
    static const int32_t offset[CTRL_NY] = CTRL_Y_OFFSET_INIT;
    static const int64_t scale[CTRL_NY] = CTRL_Y_SCALE_INIT;
    static const uint8_t shift[CTRL_NY] = CTRL_Y_SHIFT_INIT;
    const int32_t c = (raw < raw_min[j]) ? raw_min[j] : ((raw > raw_max[j]) ? raw_max[j] : raw);
    const int64_t d = (int64_t)c - (int64_t)offset[j];
    const int64_t p = d * scale[j];
    const uint64_t b = (uint64_t)p + ((uint64_t)1u << (shift[j] - 1u)) + ((uint64_t)1u << 62u);
    const uint64_t q = b >> shift[j];                  /* < 2^(63 - shift): an int64 */
    const uint64_t unbias = (uint64_t)1u << (62u - shift[j]);
    const int64_t v = (int64_t)q - (int64_t)unbias;
    return (v < INT32_MIN) ? INT32_MIN : ((v > INT32_MAX) ? INT32_MAX : (int32_t)v);
}

/* The first estimate of a session: the measured states' words of y, 0 in the
 * estimated ones (ctrl_start cleared ctrl_x); u_0 from it. */
static void observer_prime(void)
{
    static const uint8_t state[CTRL_NY] = CTRL_Y_STATE_INIT;
    uint32_t j;
    uint32_t c0;
    for (j = 0u; j < (uint32_t)CTRL_NY; j++) {
        ctrl_x[state[j]] = sensor_word(j, ctrl_y[j]);
    }
    c0 = DWT_CYCCNT;
    ctrl_u_next = CTRL_STEP(&ctrl_state, ctrl_x);
    fw_step_cycles = DWT_CYCCNT - c0;
    ctrl_primed = 1u;
}

/* The tick of a module with a TP observer (see the top of this file). */
static void observer_tick(void)
{
    int32_t u;
    uint32_t c0;
    hal_read_sensors(ctrl_y, (uint32_t)CTRL_NY);
    if (ctrl_primed == 0u) {
        observer_prime();
    }
    u = ctrl_u_next;
    hal_write_estimate(ctrl_x, (uint32_t)CTRL_NX);
    hal_write_command(u);
    c0 = DWT_CYCCNT;
    CTRL_OBSERVE(ctrl_x, u, ctrl_y);
    ctrl_u_next = CTRL_STEP(&ctrl_state, ctrl_x);
    fw_step_cycles = DWT_CYCCNT - c0; /* observe and step, the calls included */
    fw_tick_count++;
}
#endif

void control_tick(void)
{
#if CTRL_NY > 0
    observer_tick();
#else
    int32_t u;
    uint32_t c0;
    hal_read_state(ctrl_x, (uint32_t)CTRL_NX);
    if (CTRL_NR > 0) {
        hal_read_reference(ctrl_r, (uint32_t)CTRL_NR);
    }
    c0 = DWT_CYCCNT;
    u = CTRL_STEP_CALL(&ctrl_state, ctrl_x, ctrl_r);
    fw_step_cycles = DWT_CYCCNT - c0; /* the call and its return included */
    hal_write_command(u);
    fw_tick_count++;
#endif
}

/* A controller that starts (at boot, and at each HELLO of a PIL session): its
 * state initialised and no input left over from before. */
static void ctrl_start(void)
{
    uint32_t i;
    CTRL_INIT(&ctrl_state);
    for (i = 0u; i < (uint32_t)CTRL_NX; i++) {
        ctrl_x[i] = 0;
    }
#if CTRL_NY > 0
    ctrl_primed = 0u;  /* the next tick starts the estimate from its readings */
    ctrl_u_next = 0;
#endif
#if CTRL_NY == 0
    if (CTRL_NR > 0) {
        for (i = 0u; i < (uint32_t)CTRL_R_WORDS; i++) {
            ctrl_r[i] = 0;
        }
    }
#endif
}

/* Start the DWT cycle counter and check that it counts: 1 if it does.  An
 * emulator without one (qemu reads it as 0) or a part without it gives 0. */
static uint32_t cycle_counter_start(void)
{
    uint32_t c0;
    CM_DEMCR |= CM_DEMCR_TRCENA;
    DWT_CYCCNT = 0u;
    DWT_CTRL |= DWT_CTRL_CYCCNTENA;
    c0 = DWT_CYCCNT;
    cpu_nop4();
    return (DWT_CYCCNT != c0) ? 1u : 0u;
}

void SysTick_Handler(void)
{
    /* the worst tick duration [core cycles], for a debugger */
    static volatile uint32_t fw_tick_max_cycles;
    uint32_t t0 = SYST_CVR;
    uint32_t t1;
    uint32_t dt;
    control_tick();
    t1 = SYST_CVR;
    /* SysTick counts down; a wrap means the tick overran its period. */
    if (t0 >= t1) {
        dt = t0 - t1;
    } else {
        dt = (t0 + systick_ticks) - t1;
    }
    if (dt > fw_tick_max_cycles) {
        fw_tick_max_cycles = dt;
    }
#ifdef TPGEN_TICK_LIMIT
    /* Self-test builds: stop after a fixed number of periods. */
    if (fw_tick_count >= (uint32_t)(TPGEN_TICK_LIMIT)) {
        fw_exit(FW_EXIT_OK);
    }
#endif
}

static void systick_start(void)
{
    SYST_CSR = 0u;
    systick_ticks = (board_clock_hz() == BOARD_SYSCLK_HZ) ? SYSTICK_TICKS
                                                          : SYSTICK_TICKS_FALLBACK;
    SYST_RVR = systick_ticks - 1u;
    SYST_CVR = 0u;
    SCB_SHPR3 = (SCB_SHPR3 & 0x00FFFFFFu); /* SysTick: highest priority (0) */
    SYST_CSR = SYST_CSR_CLKSOURCE | SYST_CSR_TICKINT | SYST_CSR_ENABLE;
}

/* 1: the controller may run on the clock board_init() brought up: the board's
 * clock, or its fallback when the tick fits the budget there too
 * (CTRL_FALLBACK_TICK_OK). */
static uint32_t tick_fits_clock(void)
{
    uint32_t fits = 1u;
    if (board_clock_hz() != BOARD_SYSCLK_HZ) {
        fits = (uint32_t)CTRL_FALLBACK_TICK_OK;
    }
    return fits;
}

/* The host-clocked loop (PIL): a tick per sample until STOP; the HAL's status. */
static int host_clocked_loop(void)
{
    hal_event_t ev = hal_wait_sample();
    while (ev != HAL_EV_STOP) {
        if (ev == HAL_EV_START) {
            ctrl_start();
        } else {
            control_tick();
        }
        ev = hal_wait_sample();
    }
    return hal_exit_status();
}

int main(void)
{
    int status = FW_EXIT_OK;
    board_init(); /* clocks: bounded waits, falls back rather than hangs */
    (void)fault_boot_check(); /* the last run's fault record to fw_last_fault */
    fw_cycle_counter = cycle_counter_start();
    ctrl_start();
    hal_init();

    if (hal_clock_source() == HAL_CLOCK_HOST) {
        status = host_clocked_loop();
    } else if (tick_fits_clock() == 0u) {
        /* on the fallback clock the tick would overrun: no controller, the
         * actuator stays safe (fw_exit: hal_safe_state), the reason reported */
        fw_exit(FW_EXIT_FALLBACK_CLOCK);
    } else {
        if (hal_clock_source() == HAL_CLOCK_SYSTICK) {
            systick_start();
        }                 /* HAL_CLOCK_DRIVE: the HAL's own interrupts tick */
        for (;;) {
            hal_idle();   /* the HAL's background work, then sleep to the next interrupt */
            cpu_wfi();
        }
    }
    return status;
}
