/*
 * hal.h - hardware abstraction between the control loop and the plant.
 *
 * The control loop (main.c) only knows these functions.  Values cross the
 * interface already in the controller's fixed-point formats, as listed in
 * the module's manifest.json and in the generated tpgen_glue.h:
 *   x[j] = state_j * 2^CTRL_Xj_FRAC_BITS   (int32)
 *   r[j] = reference_j * 2^CTRL_Rj_FRAC_BITS (int32; integral action only)
 *   u    = command * 2^CTRL_U_FRAC_BITS    (int32)
 * So scaling from sensor counts / ADC codes to Q format, and from u to a
 * PWM compare value, is the HAL's job, not the controller's.
 *
 * A module with a TP observer (CTRL_NY > 0, ctrl.h) takes the sensors' raw
 * words instead (hal_read_sensors: the encoder count and the ADC code, no
 * scaling); its <name>_observe estimates the state, and main.c reports the
 * estimate with hal_write_estimate before the command.
 *
 * Implementations:
 *   hal_pil_uart.c  processor-in-the-loop: the host sends x (and r), or the
 *                   sensor words y, over the board's UART and receives u
 *                   (and x_hat) back; each frame is one sample (host clock).
 *   hal_skeleton.c  where a real encoder / ADC / PWM driver goes (SysTick
 *                   clock); compiles, does nothing useful yet.
 *   hal_drive.c     the STM32F4 drive: TIM1 PWM, an encoder timer, ADC1's
 *                   injected current, watchdog and trips (tpgen_drive.h).
 */
#ifndef TPGEN_HAL_H
#define TPGEN_HAL_H

#include <stdint.h>

/* Who triggers control_tick(). */
typedef enum {
    HAL_CLOCK_SYSTICK = 0, /* periodic SysTick interrupt at the sample time */
    HAL_CLOCK_HOST    = 1, /* one tick per host frame (PIL); no SysTick     */
    HAL_CLOCK_DRIVE   = 2  /* the HAL's interrupts call control_tick() (hal_drive.c:
                              the PWM timer's ADC trigger, decimated); no SysTick */
} hal_clock_t;

typedef enum {
    HAL_EV_SAMPLE = 0,     /* a new state sample is ready: run one tick */
    HAL_EV_STOP   = 1,     /* stop the firmware (fw_exit(hal_exit_status())) */
    HAL_EV_START  = 2      /* a new session: re-initialise the controller */
} hal_event_t;

/* Bring up the peripherals; called once from main() before any tick. */
void hal_init(void);

/* How this HAL clocks the control loop. */
hal_clock_t hal_clock_source(void);

/*
 * HAL_CLOCK_HOST only: block until the next sample, a new session
 * (HAL_EV_START: the host said HELLO) or a stop request arrives.  Protocol
 * errors are handled inside (reported to the host) and do not return.  A
 * SysTick HAL returns HAL_EV_STOP.
 */
hal_event_t hal_wait_sample(void);

/* Fill x[0..nx-1] with the current state in the controller's Q formats
 * (not defined for a module with a TP observer, which reads the sensors). */
void hal_read_state(int32_t *x, uint32_t nx);

/*
 * Fill r[0..nr-1] with the current reference (set-point) in the Q formats of
 * the reference inputs: for a module with integral action, r[0] = theta_ref
 * in theta's format (CTRL_R0_FRAC_BITS).  main.c calls it only when the
 * module takes a reference (CTRL_NR > 0, see ctrl.h), right after
 * hal_read_state(), with nr = CTRL_NR.
 */
void hal_read_reference(int32_t *r, uint32_t nr);

/*
 * A module with a TP observer only (CTRL_NY > 0): fill y[0..ny-1] with the raw
 * sensor words of this sample in the manifest's "measured" order: the
 * encoder's count (homed at theta = 0) and the current ADC's code (zero current
 * at mid-scale), int32 each.  Called instead of hal_read_state().
 */
void hal_read_sensors(int32_t *y, uint32_t ny);

/*
 * A module with a TP observer only: the estimate x_hat[0..nx-1] (Q formats of
 * x) that the command about to be written was computed from; called right
 * before hal_write_command() (the PIL HAL sends both in one reply).
 */
void hal_write_estimate(const int32_t *xhat, uint32_t nx);

/* Apply the actuator command u (Q format of the controller output). */
void hal_write_command(int32_t u);

/* Put the actuator in its safe state (PWM off); may be called from faults. */
void hal_safe_state(void);

/* Exit status to report when the loop stops (see fw.h FW_EXIT_*). */
int hal_exit_status(void);

/* The interrupt-clocked loops' background work, called by main() between its
 * WFIs in thread mode (below every interrupt): the drive's bench mode parses
 * set-points and sends telemetry there (bench.h); the other HALs do nothing. */
void hal_idle(void);

#endif /* TPGEN_HAL_H */
